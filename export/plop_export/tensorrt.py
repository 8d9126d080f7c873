"""Stage 6 (optional): build a TensorRT engine from the bundle's ONNX through Polygraphy.

Runs only where the ``tensorrt`` package imports and an NVIDIA GPU is visible; anywhere else it
returns a skip result with the reason (a skip is not an error: the bundle stays valid and the
runtime falls back to ONNX Runtime / OpenVINO). The engine is written beside the bundle's model as
``model.<precision>.plan``; it is specific to the GPU and TensorRT version that built it, so it is
an add-on to the bundle, not part of its verified ``files``.
"""

from __future__ import annotations

import importlib.util
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

from plop_runtime.errors import ExportError


@dataclass(frozen=True)
class TensorRTResult:
    built: bool
    reason: str
    path: Path | None = None
    bytes: int = 0

    def to_dict(self) -> dict:
        return {"built": self.built, "reason": self.reason, "path": self.path.name if self.path else None,
                "bytes": self.bytes}


def availability() -> tuple[bool, str]:
    """(available, reason): TensorRT importable and an NVIDIA GPU present."""
    if importlib.util.find_spec("tensorrt") is None:
        return False, "the tensorrt package is not installed (pip install tensorrt on a machine with an NVIDIA GPU)"
    smi = shutil.which("nvidia-smi")
    if smi is None:
        return False, "no NVIDIA GPU found (nvidia-smi is not on PATH)"
    try:
        found = subprocess.run([smi, "-L"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return False, f"nvidia-smi failed ({exc})"
    if found.returncode != 0 or "GPU" not in found.stdout:
        return False, "no NVIDIA GPU found (nvidia-smi lists none)"
    return True, found.stdout.strip().splitlines()[0]


def build_engine(onnx_path: str | Path, out_path: str | Path, *, int8: bool = False, max_neighbours: int = 10,
                 max_batch: int = 1, input_shapes: dict[str, tuple[int, ...]] | None = None) -> TensorRTResult:
    """Build a serialized TensorRT engine, or return why it was skipped.

    input_shapes: each input's shape at batch 1 and N = max_neighbours (the optimisation profile
    spans batch 1..max_batch and N 1..max_neighbours; N = 0 is never fed).
    """
    ok, reason = availability()
    if not ok:
        return TensorRTResult(False, f"TensorRT skipped: {reason}")
    from polygraphy.backend.trt import CreateConfig, EngineFromNetwork, NetworkFromOnnxPath, Profile, SaveEngine

    profile = Profile()
    for name, shape in (input_shapes or {}).items():
        lo, hi = list(shape), list(shape)
        lo[0], hi[0] = 1, max_batch
        if name in ("nbr_past", "nbr_mask"):
            lo[1], hi[1] = 1, max_neighbours
        opt = list(hi)
        opt[0] = 1
        profile.add(name, min=lo, opt=opt, max=hi)
    # Static QDQ models carry their own scales: TensorRT reads them with int8 enabled, no calibrator.
    config = CreateConfig(int8=int8, fp16=not int8, profiles=[profile])
    try:
        engine = SaveEngine(EngineFromNetwork(NetworkFromOnnxPath(str(onnx_path)), config=config), str(out_path))()
    except Exception as exc:  # noqa: BLE001 - TensorRT raises many types
        raise ExportError(f"TensorRT could not build an engine from {Path(onnx_path).name}: {exc}") from exc
    del engine
    out_path = Path(out_path)
    return TensorRTResult(True, reason, out_path, out_path.stat().st_size)
