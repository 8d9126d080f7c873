"""PLOP checkpoints: one ``torch.save`` file that is safe to load.

Layout (only tensors, dicts, lists, tuples, strings, numbers, booleans and None)::

    {"format": "plop-checkpoint", "format_version": 1,
     "config": PLOPConfig.to_dict(),
     "state_dict": {name: tensor},
     "optimizer": optimizer.state_dict() or None,
     "meta": {"step": int, "epoch": int, "metrics": {...}, "train": {...}, "torch": version, "created": iso time}}

Loading uses ``torch.load(weights_only=True)`` and nothing else: a file that needs any other
unpickling (a code-executing payload, an arbitrary object) is refused, never retried unsafely.
Writes go to a temporary file in the same folder, then an atomic rename, so an interrupted save
leaves the previous checkpoint intact.
"""

from __future__ import annotations

import datetime
import os
import pickle
import pickletools
import tempfile
import warnings
import zipfile
from pathlib import Path
from typing import Any, BinaryIO

import torch

from plop_runtime.config import PLOPConfig
from plop_runtime.errors import (CheckpointCorruptError, CheckpointError, CheckpointFileError, CheckpointFormatError,
                                 ConfigError, ConfigMismatchError, UnsafeCheckpointError)
from plop_runtime.files import open_regular

from .model import PLOP

FORMAT = "plop-checkpoint"
FORMAT_VERSION = 1

# Exact types: subclasses (numpy.float64, torch's TorchVersion str) pickle as globals weights_only refuses.
_PRIMITIVES = (str, int, float, bool, type(None))


def _check_plain(value: Any, where: str) -> None:
    """Refuse anything weights_only loading could not read back (custom objects, numpy arrays)."""
    if isinstance(value, dict):
        for key, item in value.items():
            if type(key) not in (str, int):
                raise CheckpointFormatError(f"{where}: key {key!r} is a {type(key).__name__}; use str or int keys")
            _check_plain(item, f"{where}[{key!r}]")
    elif isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            _check_plain(item, f"{where}[{i}]")
    elif type(value) not in _PRIMITIVES and not isinstance(value, torch.Tensor):
        raise CheckpointFormatError(f"{where} is a {type(value).__name__}; a checkpoint holds only tensors, "
                                    "containers and str/int/float/bool/None (convert it, e.g. .tolist())")


def save_checkpoint(path: str | Path, model: PLOP, *, step: int, epoch: int, metrics: dict[str, Any] | None = None,
                    train_meta: dict[str, Any] | None = None, optimizer: torch.optim.Optimizer | None = None) -> Path:
    """Write ``model`` (a PLOP, or a DDP wrapper around one) and its training state to ``path``.

    metrics: e.g. validation metrics; train_meta: what resuming needs (lr, seed, RNG states as
    tensors, history). Both must be plain containers. Returns the path written.
    """
    net = getattr(model, "module", model)
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": net.config.to_dict(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()},
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "meta": {"step": int(step), "epoch": int(epoch), "metrics": dict(metrics or {}),
                 "train": dict(train_meta or {}), "torch": str(torch.__version__),
                 "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")},
    }
    _check_plain(payload, "checkpoint")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _pickle_bytes(f: BinaryIO) -> bytes:
    f.seek(0)
    if zipfile.is_zipfile(f):
        f.seek(0)
        with zipfile.ZipFile(f) as z:
            names = [n for n in z.namelist() if n.endswith("data.pkl")]
            return z.read(names[0]) if names else b""
    f.seek(0)
    return f.read()


def _needs_code(f: BinaryIO) -> bool:
    """True when the file's pickle imports anything torch's weights-only loader does not allow.

    The pickle is only disassembled (pickletools), never executed. STACK_GLOBAL whose operands
    cannot be resolved from plain string pushes counts as unsafe.
    """
    from torch import _weights_only_unpickler as wou

    allowed = set(wou._get_allowed_globals()) | set(wou._get_user_allowed_globals())
    strings: list[str] = []
    try:
        for op, arg, _ in pickletools.genops(_pickle_bytes(f)):
            if op.name == "GLOBAL":
                if str(arg).replace(" ", ".", 1) not in allowed:
                    return True
            elif op.name == "STACK_GLOBAL":
                if len(strings) < 2 or f"{strings[-2]}.{strings[-1]}" not in allowed:
                    return True
            elif op.name in ("INST", "OBJ"):
                return True
            if isinstance(arg, str) and "UNICODE" in op.name:
                strings.append(arg)
    except Exception:  # a malformed pickle: not parseable, so corrupt rather than unsafe
        return False
    return False


def _read(path: Path) -> dict[str, Any]:
    if not path.exists() and not path.is_symlink():
        raise CheckpointError(f"checkpoint {path} not found; pass the .pt file plop-train wrote")
    # Opened without blocking and checked to be a regular file first (a FIFO would block torch.load).
    with open_regular(path, "checkpoint", CheckpointFileError, CheckpointError) as f:
        return _parse(path, f)


def _parse(path: Path, f: BinaryIO) -> dict[str, Any]:
    try:
        with warnings.catch_warnings():
            # torch's weights-only unpickler warns on a pickle protocol other than its own (2): a foreign
            # file, which the checks below refuse with a clearer message. Any other warning is the caller's.
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            data = torch.load(f, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "GLOBAL" in str(exc) or _needs_code(f):
            raise UnsafeCheckpointError(
                f"checkpoint {path} holds objects that need code execution to load; refused (only "
                f"tensors and plain containers are loaded). Detail: {str(exc).strip().splitlines()[-3:]}") from None
        raise CheckpointCorruptError(f"checkpoint {path} is not a readable checkpoint (corrupt pickle): "
                                     f"{str(exc).strip().splitlines()[-3:]}") from None
    except Exception as exc:  # truncated zip, garbage bytes, empty file: torch raises many types
        raise CheckpointCorruptError(f"checkpoint {path} is truncated or not a checkpoint "
                                     f"({type(exc).__name__}: {str(exc)[:160]}); re-copy or re-train it") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise CheckpointFormatError(f"{path} is not a plop checkpoint: expected format {FORMAT!r}, found {found!r}")
    version = data.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointFormatError(f"{path} has checkpoint format_version {version!r}; this plop-deploy reads "
                                    f"version {FORMAT_VERSION}. Use the plop-deploy that wrote it, or re-save it")
    for key in ("config", "state_dict", "meta"):
        if not isinstance(data.get(key), dict):
            raise CheckpointFormatError(f"{path}: field {key!r} is missing or not a dict")
    return data


def _check_weights(state: dict[str, torch.Tensor], model: PLOP, path: Path, config_name: str) -> None:
    expected = model.state_dict()
    for key, ref in expected.items():
        if key not in state:
            raise ConfigMismatchError(f"{path}: weight {key!r} (shape {tuple(ref.shape)}) expected by config "
                                      f"{config_name!r} is missing from the checkpoint")
        got = state[key]
        if not isinstance(got, torch.Tensor) or tuple(got.shape) != tuple(ref.shape):
            shape = tuple(got.shape) if isinstance(got, torch.Tensor) else type(got).__name__
            raise ConfigMismatchError(f"{path}: weight {key!r} has shape {shape} in the checkpoint but config "
                                      f"{config_name!r} needs {tuple(ref.shape)}; load it with the config it was "
                                      "trained with")
    extra = sorted(set(state) - set(expected))
    if extra:
        raise ConfigMismatchError(f"{path}: checkpoint has weight {extra[0]!r} that config {config_name!r} does "
                                  f"not have ({len(extra)} unexpected in all)")


def read_checkpoint_config(path: str | Path) -> PLOPConfig:
    """The PLOPConfig a checkpoint was trained with (loads the file safely)."""
    path = Path(path)
    try:
        return PLOPConfig.from_dict(_read(path)["config"])
    except ConfigError as exc:
        raise CheckpointFormatError(f"{path}: its config is invalid: {exc}") from None


def load_checkpoint(path: str | Path, config: PLOPConfig | None = None, *, with_optimizer: bool = False
                    ) -> tuple[PLOP, dict[str, Any]]:
    """Rebuild the model from a checkpoint; returns (model in eval mode, meta).

    config: check the weights against this config instead of the one stored (ConfigMismatchError
    names the first key that does not fit). meta holds step, epoch, metrics, train, torch,
    created, the stored config as ``config`` and, with ``with_optimizer``, the optimizer state
    dict as ``optimizer``.
    """
    path = Path(path)
    data = _read(path)
    try:
        stored = PLOPConfig.from_dict(data["config"])
    except ConfigError as exc:
        raise CheckpointFormatError(f"{path}: its config is invalid: {exc}") from None
    cfg = config or stored
    model = PLOP(cfg)
    _check_weights(data["state_dict"], model, path, cfg.name)
    model.load_state_dict(data["state_dict"], strict=True)
    model.eval()
    meta = dict(data["meta"])
    meta["config"] = stored
    if with_optimizer:
        meta["optimizer"] = data.get("optimizer")
    return model, meta
