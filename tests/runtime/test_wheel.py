"""The plop-runtime wheel alone, in a fresh venv without torch, runs a prediction.

Slow (builds a wheel, creates a venv and installs numpy, onnxruntime and OpenCV from PyPI into
it), so marked ``slow``: ``make test-slow`` or ``pytest -m slow tests/runtime/test_wheel.py``.
Prints the venv's site-packages size (the lean runtime's install footprint).
"""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]

SCRIPT = textwrap.dedent("""
    import json, sys
    try:
        import torch  # noqa: F401
    except ImportError:
        has_torch = False
    else:
        has_torch = True
    import numpy as np
    import plop_runtime
    from plop_runtime import Predictor, tick_loops
    from plop_runtime.tools.replay import procedural_drive

    frames = procedural_drive(22, points=3000, vehicles=4, image_size=(90, 160))
    with Predictor.from_bundle(sys.argv[1]) as p:
        for f in frames:
            pred = p.step(f)
    print(json.dumps({"has_torch": has_torch, "module": plop_runtime.__file__, "tick_kernels": tick_loops.FORM,
                      "target": pred.target_point().tolist(), "neighbours": len(pred.neighbours),
                      "finite": bool(np.isfinite(pred.ego.means).all()), "warm": "warmup" not in pred.health.degraded,
                      "heavy": sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'plop_deploy', 'plop_export', 'openvino'))}))
""")


def _load_bundle_factory():
    spec = importlib.util.spec_from_file_location("_plop_runtime_bundle_factory", Path(__file__).with_name("bundle_factory.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _run(cmd: list[str], cwd: Path | None = None, timeout: int = 900) -> str:
    done = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    if done.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    return done.stdout


def _size(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file() and not p.is_symlink())


def test_runtime_wheel_alone_without_torch(tmp_path):
    import json

    src = tmp_path / "src"
    shutil.copytree(REPO / "runtime", src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__", ".plop-cache", "*.so"))
    wheels = tmp_path / "wheels"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", str(src), "-w", str(wheels)])
    built = sorted(wheels.glob("plop_runtime-*.whl"))
    assert len(built) == 1, built

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", str(venv)])
    py = venv / "bin" / "python"
    # The wheel from the local folder; its dependencies (numpy, onnxruntime, OpenCV) from PyPI.
    _run([str(py), "-m", "pip", "install", "--quiet", "--disable-pip-version-check", "--find-links", str(wheels),
          "plop-runtime"])
    assert subprocess.run([str(py), "-c", "import torch"], capture_output=True).returncode != 0

    bundle = _load_bundle_factory().make_bundle(tmp_path)
    (tmp_path / "check.py").write_text(SCRIPT)
    result = json.loads(_run([str(py), str(tmp_path / "check.py"), str(bundle)], cwd=tmp_path).strip().splitlines()[-1])
    assert result["has_torch"] is False and result["heavy"] == []
    assert str(venv) in result["module"]  # the installed wheel, not the repository's source
    assert result["finite"] and result["warm"] and result["neighbours"] == 4 and len(result["target"]) == 2
    assert result["tick_kernels"] == "compiled"  # the wheel carries plop_runtime/_tick.c built

    site = next((venv / "lib").glob("python*/site-packages"))
    sizes = {p.name: _size(p) for p in site.iterdir() if p.is_dir()}
    total = _size(site)
    top = sorted(sizes.items(), key=lambda kv: -kv[1])[:5]
    print(f"\nruntime venv site-packages: {total / 2**20:.1f} MiB; largest: "
          + ", ".join(f"{k} {v / 2**20:.1f} MiB" for k, v in top))
    assert "torch" not in sizes
