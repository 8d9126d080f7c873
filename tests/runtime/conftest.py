"""Shared by the runtime tests: this folder on sys.path, so test modules can import the bundle
factory in test_bundle.py (``import test_bundle as bundles``) under any pytest import mode."""

import sys
from pathlib import Path

HERE = str(Path(__file__).parent)
if HERE not in sys.path:
    sys.path.insert(0, HERE)


import os  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(params=["compiled", "numpy"])
def tick_kernels(request, monkeypatch):
    """Run a test with the compiled tick loops (plop_runtime/_kernels.c) and with their NumPy forms.

    Without a built extension the "compiled" case is skipped, or fails where
    PLOP_REQUIRE_COMPILED=1 (CI sets it, so a build that silently lost the extension is caught).
    """
    from plop_runtime import native

    if request.param == "numpy":
        monkeypatch.setattr(native, "kernels", None)
    elif native.kernels is None:
        if os.environ.get("PLOP_REQUIRE_COMPILED") == "1":
            pytest.fail("plop_runtime._kernels is not built (PLOP_REQUIRE_COMPILED=1): reinstall the runtime "
                        "with a C compiler (pip install -e ./runtime)")
        pytest.skip("plop_runtime._kernels not built (no C compiler at install time)")
    return request.param


@pytest.fixture(scope="session")
def tiny_checkpoint_path(tmp_path_factory):
    """A seeded tiny PLOP checkpoint file written by plop_deploy (skipped without torch)."""
    torch = pytest.importorskip("torch")
    from plop_deploy.checkpoint import save_checkpoint
    from plop_deploy.model import PLOP
    from plop_runtime.config import PLOPConfig

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ck") / "tiny.pt"
    save_checkpoint(path, PLOP(PLOPConfig.preset("tiny")), step=1, epoch=0)
    return path
