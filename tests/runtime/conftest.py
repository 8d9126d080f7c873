"""Shared by the runtime tests: this folder on sys.path, so test modules can import the bundle
factory in test_bundle.py (``import test_bundle as bundles``) under any pytest import mode."""

import sys
from pathlib import Path

HERE = str(Path(__file__).parent)
if HERE not in sys.path:
    sys.path.insert(0, HERE)


import os  # noqa: E402

import pytest  # noqa: E402


def _require_compiled() -> None:
    """Skip without a built tick extension, or fail where PLOP_REQUIRE_COMPILED=1 (CI sets it, so a
    build that silently lost the extension is caught)."""
    from plop_runtime import tick_loops

    if tick_loops.compiled is None:
        if os.environ.get("PLOP_REQUIRE_COMPILED") == "1":
            pytest.fail("plop_runtime._tick is not built (PLOP_REQUIRE_COMPILED=1): reinstall the runtime "
                        "with a C compiler (pip install -e ./runtime)")
        pytest.skip("plop_runtime._tick not built (no C compiler at install time)")


@pytest.fixture(params=["compiled", "numpy"])
def tick_form(request, monkeypatch):
    """Run a test with the compiled tick loops (plop_runtime/_tick.c) and with their NumPy forms, each
    checked against what the test itself expects. Without a built extension the "compiled" case is
    skipped (or fails: :func:`_require_compiled`)."""
    from plop_runtime import tick_loops

    if request.param == "numpy":
        monkeypatch.setattr(tick_loops, "compiled", None)
    else:
        _require_compiled()
    return request.param


@pytest.fixture
def compiled_and_numpy(monkeypatch):
    """For a test that compares the compiled tick loops with their NumPy forms: ``compiled_and_numpy(fn)``
    returns ``(fn() compiled, fn() in NumPy)``, the compiled form being the one under test and the
    NumPy form its reference. Each comparison runs once; without a built extension the test is
    skipped (or fails: :func:`_require_compiled`)."""
    from plop_runtime import tick_loops

    _require_compiled()

    def run(fn):
        got = fn()
        with monkeypatch.context() as m:
            m.setattr(tick_loops, "compiled", None)
            ref = fn()
        return got, ref
    return run


@pytest.fixture
def compiled_tick():
    """The compiled tick extension itself (plop_runtime._tick), for a test of its own argument checks;
    skipped (or failed: :func:`_require_compiled`) without a built extension."""
    from plop_runtime import tick_loops

    _require_compiled()
    return tick_loops.compiled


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
