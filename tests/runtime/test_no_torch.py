"""plop_runtime imports with torch (and the toolchain) made unimportable, module by module."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import plop_runtime

PACKAGE_DIR = Path(plop_runtime.__file__).parent
BLOCKED = ("torch", "plop_deploy", "plop_export")

# Both child interpreters start with this: a meta path finder refuses the blocked packages before
# anything else is imported.
_BLOCKER = r"""
import sys

BLOCKED = set(sys.argv[1].split(","))


class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{name} is blocked in this test", name=name)
        return None


sys.meta_path.insert(0, Block())
"""

# Then every runtime module is imported and the outcome reported as JSON.
_CHILD = _BLOCKER + r"""
import importlib, importlib.util, json, traceback

modules = sys.argv[2].split(",")
for name in list(sys.modules):
    if name.split(".")[0] in BLOCKED:
        del sys.modules[name]

report = {"blocker_works": False, "ok": [], "skipped": {}, "failed": {}}
try:
    import torch  # noqa: F401
except ImportError:
    report["blocker_works"] = True

for name in modules:
    try:
        importlib.import_module(name)
        report["ok"].append(name)
    except ImportError as exc:
        root = (exc.name or "").split(".")[0]
        optional_engine = ".engines." in name and root and root not in BLOCKED and root != "plop_runtime"
        if optional_engine and importlib.util.find_spec(root) is None:
            report["skipped"][name] = f"optional package {root!r} not installed"
        else:
            report["failed"][name] = traceback.format_exc(limit=3)
    except Exception:
        report["failed"][name] = traceback.format_exc(limit=3)
report["leaked"] = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
print(json.dumps(report))
"""


def _runtime_modules() -> list[str]:
    names = []
    for path in sorted(PACKAGE_DIR.rglob("*.py")):
        parts = path.relative_to(PACKAGE_DIR.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if "__pycache__" not in parts:
            names.append(".".join(parts))
    return names


def test_runtime_modules_are_discovered() -> None:
    names = _runtime_modules()
    assert names[0] == "plop_runtime" and "plop_runtime.poly" in names and "plop_runtime.metrics" in names
    assert len(names) >= 10


def test_runtime_imports_without_torch() -> None:
    modules = _runtime_modules()
    proc = subprocess.run([sys.executable, "-c", _CHILD, ",".join(BLOCKED), ",".join(modules)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["blocker_works"], "the import blocker did not block torch; the test would prove nothing"
    assert not report["failed"], "\n".join(f"{k}:\n{v}" for k, v in report["failed"].items())
    assert not report["leaked"], report["leaked"]
    assert set(report["ok"]) | set(report["skipped"]) == set(modules)
    assert not any(".engines." not in name for name in report["skipped"])


_PREDICT = _BLOCKER + r"""
import json
try:
    import torch  # noqa: F401
    blocked = False
except ImportError:
    blocked = True
import numpy as np
from plop_runtime import Predictor
from plop_runtime.tools.replay import procedural_drive

with Predictor.from_bundle(sys.argv[2], threads=1) as predictor:
    for frame in procedural_drive(22, points=2000, vehicles=4, image_size=(90, 160)):
        pred = predictor.step(frame)
means = pred.ego.means
print(json.dumps({"blocked": blocked, "finite": bool(np.isfinite(means).all()), "modes": int(means.shape[0]),
                  "neighbours": len(pred.neighbours), "target": list(map(float, pred.target_point(1.0))),
                  "leaked": sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)}))
"""


def test_runtime_predicts_without_torch(tmp_path: Path) -> None:
    """A prediction end to end (bundle check, engine, preprocessing, sampling) with torch unimportable."""
    sys.path.insert(0, str(Path(__file__).parent))
    import test_bundle as bundles  # the bundle is made here, where torch is available

    folder = bundles.make_bundle(tmp_path)
    proc = subprocess.run([sys.executable, "-c", _PREDICT, ",".join(BLOCKED), str(folder)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["blocked"], "the import blocker did not block torch; the test would prove nothing"
    assert report["finite"] and report["modes"] == 12 and report["neighbours"] == 4, report
    assert not report["leaked"], report["leaked"]
