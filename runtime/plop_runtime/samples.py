"""Sample shards on disk: what training and export calibration read, numpy only, memory-mappable.

Layout under a dataset directory::

    samples/<H>x<W>/config.json                 the PLOPConfig the samples were built with
    samples/<H>x<W>/<split>/shard_00000/<field>.npy
    samples/<H>x<W>/<split>/shard_00000/shard.json  {"count": S, "fields": [...], "dtypes": {...}, "shapes": {...}}

(``<H>x<W>-linear`` for a config with ``image_resize="linear"``: :func:`config_sample_key`.)

Fields per sample (S samples per shard, at most :data:`SHARD_SIZE`), see :func:`sample_fields`:
image uint8 (H, W, 3) RGB as :func:`plop_runtime.image.resize_image` returns it; bev float32
(5, F, X, Y); ego_past float32 (P, 2); command int64; nbr_past float32 (N, Pn, 2); nbr_mask
float32 (N,); ego_future float32 (T, 2) in the current ego frame; ego_future_mask float32 (T,);
nbr_future float32 (N, T, 2) relative to each neighbour's current position, current ego-frame
axes; nbr_future_mask float32 (N, T); nbr_track_id int64 (N,) the neighbours' track ids (-1 for
empty rows); seg uint8 (H, W) class ids (0 where none); has_seg bool; situation uint8 the evaluation
strata the sample belongs to, as bits (plop_deploy.data.situations; 128 = not tagged); light_state
int8 and light_gap float32 the first light on the ego's route within 80 m (0 none, 1 green, 2 yellow,
3 red; m from the front bumper; -1 and NaN where the source has no ground truth); lead float32 (3,) the
ego's leader on its route within 80 m: bumper gap m, speed m/s, acceleration m/s^2 (gap inf: none;
NaN: no ground truth);
scene int32 (index into the split's scene list in dataset.json); frame int32 (frame index in the
scene's drive log). N = config.max_neighbours, rows beyond the present neighbours are zero with
mask 0.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Iterator

import numpy as np

from .config import PLOPConfig
from .errors import ConfigError, DataError, DataFileError, SampleMismatchError
from .files import open_regular, read_regular
from .image import normalise_image
from .spec import INPUT_NAMES

SHARD_SIZE = 256
# Fields a writer may be given without: filled with this value (sample sets made without track ids).
# situation: the evaluation strata of plop_deploy.data.situations as bits; 128 = not tagged (a sample set
# written without them), which puts the sample in no situation stratum rather than in "free".
# light_state / light_gap: the first light on the ego's route (plop_deploy.data.situations; -1 / NaN where the
# source has no ground truth).
FIELD_DEFAULTS = {"nbr_track_id": -1, "situation": 128, "light_state": -1, "light_gap": np.nan, "lead": np.nan}
SPLITS = ("train", "val", "test")
BUILD_HINT = "run `plop-data build --data DIR --config X`"


# What samples bake in: a model config must agree on every field to train, calibrate, gate or score on them.
SAMPLE_GEOMETRY = ("horizon", "dt", "ego_past", "nbr_past", "max_neighbours", "commands", "seg_classes",
                   "bev_frames", "bev_x_range", "bev_y_range", "bev_cell", "bev_capture_margin", "lidar_ground_z",
                   "image_height", "image_width", "image_mean", "image_std", "image_resize", "gap_fill")


def check_sample_config(built: PLOPConfig, config: PLOPConfig, where: object) -> None:
    """SampleMismatchError naming every SAMPLE_GEOMETRY field where samples built with ``built`` differ
    from ``config`` (BEV grid, past and future lengths, neighbours, image size and normalisation, gap fill)."""
    diff = [f"{name}: samples {getattr(built, name)!r}, model {getattr(config, name)!r}" for name in SAMPLE_GEOMETRY
            if getattr(built, name) != getattr(config, name)]
    if diff:
        raise SampleMismatchError(f"{where}: samples were built with config {built.name!r}, which does not fit the "
                                  f"model's config {config.name!r} ({'; '.join(diff)}); rebuild them with "
                                  f"`plop-data build --config {config.name}` (or a config JSON with these fields)")


def sample_key(image_size: tuple[int, int] | str, image_resize: str = "area") -> str:
    """Folder name of a sample set: the image size as "HxW", with "-linear" for image_resize="linear".

    The resize setting is in the name so that models of one image size trained with either setting
    (the edge preset's "area", the paper preset's "linear") keep their samples side by side; "area"
    sets keep the plain "HxW" they always had.
    """
    if isinstance(image_size, str):
        return image_size
    h, w = image_size
    return f"{int(h)}x{int(w)}" + ("" if image_resize == "area" else f"-{image_resize}")


def config_sample_key(config: PLOPConfig) -> str:
    """The sample folder name for ``config`` (its image size and resize setting)."""
    return sample_key(config.image_size, config.image_resize)


def sample_fields(config: PLOPConfig) -> dict[str, tuple[str, tuple[int, ...]]]:
    """Field name -> (dtype, per-sample shape)."""
    h, w = config.image_size
    n, t = config.max_neighbours, config.horizon
    return {
        "image": ("uint8", (h, w, 3)),
        "bev": ("float32", config.bev_shape),
        "ego_past": ("float32", (config.ego_past, 2)),
        "command": ("int64", ()),
        "nbr_past": ("float32", (n, config.nbr_past, 2)),
        "nbr_mask": ("float32", (n,)),
        "ego_future": ("float32", (t, 2)),
        "ego_future_mask": ("float32", (t,)),
        "nbr_future": ("float32", (n, t, 2)),
        "nbr_future_mask": ("float32", (n, t)),
        "nbr_track_id": ("int64", (n,)),
        "seg": ("uint8", (h, w)),
        "has_seg": ("bool", ()),
        "situation": ("uint8", ()),
        "light_state": ("int8", ()),
        "light_gap": ("float32", ()),
        "lead": ("float32", (3,)),
        "scene": ("int32", ()),
        "frame": ("int32", ()),
    }


def check_names(names: list[str] | tuple[str, ...] | None, known, what: str) -> list[str]:
    """``names`` as a list (all of ``known`` when None); DataError naming any unknown one."""
    if names is None:
        return list(known)
    unknown = sorted(set(names) - set(known))
    if unknown:
        raise DataError(f"unknown {what} names {unknown}; known: {list(known)}")
    return list(names)


def samples_root(dataset: str | Path, image_size: tuple[int, int] | str) -> Path:
    return Path(dataset) / "samples" / sample_key(image_size)


class SampleWriter:
    """Writes one split of one sample set, shard by shard, straight into memory-mapped files.

    The split is written to ``<split>.partial`` and moved into place by :meth:`close`, so a
    crashed build never leaves a split that looks complete. Use as a context manager.
    """

    def __init__(self, dataset: str | Path, split: str, config: PLOPConfig, shard_size: int = SHARD_SIZE) -> None:
        if split not in SPLITS:
            raise DataError(f"unknown split {split!r}; expected one of {SPLITS}")
        if shard_size < 1:
            raise ConfigError(f"shard_size must be >= 1, got {shard_size}")
        self.root = samples_root(dataset, config_sample_key(config))
        self.final = self.root / split
        self.folder = self.root / f"{split}.partial"
        if self.folder.exists():
            shutil.rmtree(self.folder)
        self.folder.mkdir(parents=True)
        self.config = config
        self.fields = sample_fields(config)
        self.shard_size = shard_size
        self.count = 0
        self.nbytes = 0
        self._shard: dict[str, np.ndarray] | None = None
        self._in_shard = 0
        self._shards = 0

    def add(self, sample: dict[str, np.ndarray]) -> None:
        """Append one sample: every field of :func:`sample_fields`, per-sample shapes."""
        missing = sorted(set(self.fields) - set(sample) - set(FIELD_DEFAULTS))
        if missing:
            raise DataError(f"sample lacks fields {missing}")
        values = {}
        for name, (dtype, shape) in self.fields.items():
            value = np.asarray(sample[name]) if name in sample else np.full(shape, FIELD_DEFAULTS[name], dtype=dtype)
            if value.shape != shape:
                raise DataError(f"sample field {name!r} has shape {value.shape}, expected {shape}")
            if not np.can_cast(value.dtype, dtype, "same_kind"):
                raise DataError(f"sample field {name!r} has dtype {value.dtype}, expected {dtype}")
            values[name] = value
        if self._shard is None:
            self._open_shard()
        for name, value in values.items():
            self._shard[name][self._in_shard] = value
        self._in_shard += 1
        self.count += 1
        if self._in_shard == self.shard_size:
            self._close_shard()

    def _shard_dir(self, index: int) -> Path:
        return self.folder / f"shard_{index:05d}"

    def _open_shard(self) -> None:
        folder = self._shard_dir(self._shards)
        folder.mkdir()
        self._shard = {name: np.lib.format.open_memmap(folder / f"{name}.npy", mode="w+", dtype=dtype,
                                                       shape=(self.shard_size,) + shape)
                       for name, (dtype, shape) in self.fields.items()}
        self._in_shard = 0

    def _close_shard(self) -> None:
        folder = self._shard_dir(self._shards)
        count = self._in_shard
        for name in list(self._shard):
            arr = self._shard.pop(name)
            arr.flush()
            if count < self.shard_size:
                # The last shard is short: rewrite it at its true length (after unmapping it).
                data = np.array(arr[:count])
                del arr
                np.save(folder / f"{name}.npy", data)
        self._shard = None
        meta = {"count": count, "fields": list(self.fields),
                "dtypes": {name: dtype for name, (dtype, _) in self.fields.items()},
                "shapes": {name: [count, *shape] for name, (_, shape) in self.fields.items()}}
        (folder / "shard.json").write_text(json.dumps(meta, indent=1) + "\n")
        self.nbytes += sum(p.stat().st_size for p in folder.iterdir())
        self._shards += 1

    def close(self) -> Path:
        """Finish the last shard and move the split into place; returns the split folder."""
        if self._shard is not None:
            self._close_shard()
        if self.final.exists():
            shutil.rmtree(self.final)
        self.folder.rename(self.final)
        self.config.save(self.root / "config.json")
        return self.final

    def __enter__(self) -> "SampleWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self._shard = None
            shutil.rmtree(self.folder, ignore_errors=True)


def _available_keys(dataset: Path) -> list[str]:
    root = dataset / "samples"
    return sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []


MAX_JSON_BYTES = 64 * 1024 * 1024  # dataset.json, shard.json


def read_json(path: Path, what: str) -> object:
    """A dataset JSON file (dataset.json, shard.json), opened without blocking: DataError (DataFileError for a
    FIFO, device or folder) when it is missing, not a regular file or not JSON."""
    data = read_regular(path, what, DataFileError, DataError, limit=MAX_JSON_BYTES)
    try:
        return json.loads(data)
    except (ValueError, RecursionError) as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from None


def _recorded_count(dataset: Path, key: str, split: str) -> int | None:
    """The sample count dataset.json records for this set and split (None where it records none)."""
    path = dataset / "dataset.json"
    if not path.exists() and not path.is_symlink():
        return None
    meta = read_json(path, "dataset.json")
    try:
        return int(meta["samples"][key]["count"][split])
    except (ValueError, KeyError, TypeError):
        return None


def open_npy(path: Path, what: str = "sample field") -> np.ndarray:
    """A read-only memory map of the .npy file ``path``, opened through :func:`plop_runtime.files.open_regular`
    (np.load cannot memory-map an open file, so the header is read here). DataError when unreadable."""
    with open_regular(path, what, DataFileError, DataError) as f:
        try:
            version = np.lib.format.read_magic(f)
            header = (np.lib.format.read_array_header_1_0 if version == (1, 0) else
                      np.lib.format.read_array_header_2_0)
            shape, fortran, dtype = header(f)
            if dtype.hasobject:
                raise ValueError("object arrays cannot be memory-mapped (they need pickle)")
            return np.memmap(f, dtype=dtype, mode="r", shape=shape, order="F" if fortran else "C", offset=f.tell())
        except (ValueError, OSError) as exc:
            raise DataError(f"{path}: not a readable .npy ({exc}); {BUILD_HINT}") from None


class SampleReader:
    """Read access to one split of one sample set. Arrays are memory-mapped, opened lazily.

    image_size: (H, W) or "HxW" of the sample set; None takes the only one present. Indexing
    gives a dict of per-sample arrays (read-only memmap views); :meth:`model_inputs` the batched
    feeds a model or engine takes. Safe to hand to DataLoader workers: each reopens the files.
    """

    def __init__(self, dataset: str | Path, split: str, image_size: tuple[int, int] | str | None = None) -> None:
        self.dataset = Path(dataset)
        if split not in SPLITS:
            raise DataError(f"unknown split {split!r}; expected one of {SPLITS}")
        self.split = split
        keys = _available_keys(self.dataset)
        if image_size is None:
            if len(keys) != 1:
                found = f"found {keys}; pass image_size" if keys else "found none"
                raise DataError(f"{self.dataset}: need exactly one sample set under samples/, {found}; "
                                f"to build one, {BUILD_HINT}")
            key = keys[0]
        else:
            key = sample_key(image_size)
        self.key = key
        root = self.dataset / "samples" / key
        if not (root / "config.json").exists() and not (root / "config.json").is_symlink():
            raise DataError(f"{self.dataset}: no samples for image size {key} (have {keys or 'none'}); {BUILD_HINT}")
        self.config = PLOPConfig.load(root / "config.json")
        self.fields = sample_fields(self.config)
        self.folder = root / split
        if not self.folder.is_dir():
            raise DataError(f"{self.folder}: split {split!r} is missing (a build did not finish?); {BUILD_HINT}")
        self._shard_dirs = sorted(p for p in self.folder.iterdir() if p.is_dir() and p.name.startswith("shard_"))
        # The writer numbers shards 0, 1, 2, ...: a hole means a shard was lost (a partial copy),
        # which would otherwise silently shrink the split.
        names = [d.name for d in self._shard_dirs]
        expected = [f"shard_{i:05d}" for i in range(len(names))]
        if names != expected:
            lost = sorted(set(expected) - set(names)) or sorted(set(names) - set(expected))
            raise DataError(f"{self.folder}: shards are not numbered 0..{len(names) - 1} (missing or stray: {lost[:3]}); "
                            f"a shard was lost, re-copy the dataset or {BUILD_HINT}")
        # A sample set written before an optional field existed (FIELD_DEFAULTS: the strata, the ground
        # truth of the situation heads) is read without it; readers check for it (``fields``).
        self.fields = self._present_fields(self.fields)
        counts = [self._check_meta(d) for d in self._shard_dirs]
        self._offsets = np.concatenate([[0], np.cumsum(counts, dtype=np.int64)])
        recorded = _recorded_count(self.dataset, key, split)
        if recorded is not None and recorded != int(self._offsets[-1]):
            raise DataError(f"{self.folder}: dataset.json records {recorded} {split} samples, the shards hold "
                            f"{int(self._offsets[-1])}; a shard is missing, re-copy the dataset or {BUILD_HINT}")
        self._arrays: list[dict[str, np.ndarray]] | None = None

    def _present_fields(self, fields: dict[str, tuple[str, tuple[int, ...]]]) -> dict[str, tuple[str, tuple[int, ...]]]:
        """``fields`` less the optional ones (:data:`FIELD_DEFAULTS`) that the first shard does not hold."""
        if not self._shard_dirs:
            return fields
        meta_path = self._shard_dirs[0] / "shard.json"
        try:
            held = set(read_json(meta_path, "shard.json").get("dtypes", {}))
        except (DataError, AttributeError):
            return fields  # _check_meta reports the broken shard
        return {k: v for k, v in fields.items() if k in held or k not in FIELD_DEFAULTS}

    def _check_meta(self, folder: Path) -> int:
        meta_path = folder / "shard.json"
        if not meta_path.exists() and not meta_path.is_symlink():
            raise DataError(f"{folder}: shard.json is missing (partial shard); {BUILD_HINT}")
        try:
            meta = read_json(meta_path, "shard.json")
            count = int(meta["count"])
            dtypes, shapes = meta["dtypes"], meta["shapes"]
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"{meta_path}: malformed shard.json ({exc}); {BUILD_HINT}") from None
        problems = []
        for name, (dtype, shape) in self.fields.items():
            expected = [count, *shape]
            if name not in dtypes or name not in shapes:
                problems.append(f"field {name!r} missing")
            elif dtypes[name] != dtype or list(shapes[name]) != expected:
                problems.append(f"{name}: {dtypes[name]} {shapes[name]}, expected {dtype} {expected}")
        if problems:
            raise DataError(f"{meta_path} disagrees with the sample format of config {self.config.name!r}: "
                            f"{'; '.join(problems)}; {BUILD_HINT}")
        return count

    def _open(self) -> list[dict[str, np.ndarray]]:
        if self._arrays is None:
            arrays = []
            for folder, count in zip(self._shard_dirs, np.diff(self._offsets)):
                shard = {}
                for name, (dtype, shape) in self.fields.items():
                    path = folder / f"{name}.npy"
                    if not path.exists() and not path.is_symlink():
                        raise DataError(f"{path} is missing; {BUILD_HINT}")
                    arr = open_npy(path)
                    if arr.dtype != np.dtype(dtype) or arr.shape != (count, *shape):
                        raise DataError(f"{path}: {arr.dtype} {arr.shape} disagrees with shard.json "
                                        f"({dtype} {(int(count), *shape)}); {BUILD_HINT}")
                    shard[name] = arr
                arrays.append(shard)
            self._arrays = arrays
        return self._arrays

    def __getstate__(self) -> dict:
        # Memmaps would pickle as full copies; workers reopen the files instead.
        state = dict(self.__dict__)
        state["_arrays"] = None
        return state

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def _locate(self, i: int) -> tuple[int, int]:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"sample {i} out of range for {n} samples in {self.folder}")
        i %= n
        shard = int(np.searchsorted(self._offsets, i, side="right") - 1)
        return shard, i - int(self._offsets[shard])

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        shard, j = self._locate(int(i))
        return {name: arr[j] for name, arr in self._open()[shard].items()}

    def batch(self, start: int, stop: int, names: list[str] | tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """Samples start..stop-1 stacked per field (copies), for the given field names (default all)."""
        names = check_names(names, self.fields, "field")
        stop = min(stop, len(self))
        parts: dict[str, list[np.ndarray]] = {name: [] for name in names}
        shards = self._open()
        i = start
        while i < stop:
            shard, j = self._locate(i)
            take = min(stop - i, int(self._offsets[shard + 1]) - i)
            for name in names:
                parts[name].append(shards[shard][name][j: j + take])
            i += take
        return {name: np.concatenate(p) if p else np.zeros((0, *self.fields[name][1]), self.fields[name][0])
                for name, p in parts.items()}

    def iter_batches(self, batch_size: int, names: list[str] | tuple[str, ...] | None = None
                     ) -> Iterator[dict[str, np.ndarray]]:
        """Consecutive batches of stored fields (B, ...) in sample order; the last may be short."""
        if batch_size < 1:
            raise DataError(f"batch_size must be >= 1, got {batch_size}")
        for start in range(0, len(self), batch_size):
            yield self.batch(start, start + batch_size, names)

    def feeds(self, batch: dict[str, np.ndarray], names: list[str] | tuple[str, ...] | None = None
              ) -> dict[str, np.ndarray]:
        """Model feeds named as spec.INPUTS from a batch of stored fields (B, ...)."""
        names = check_names(names, INPUT_NAMES, "input")
        out = {}
        for name in names:
            if name == "image":
                images = batch["image"]  # (B, H, W, 3) uint8
                out["image"] = np.empty((len(images), 3) + self.config.image_size, np.float32)  # (B, 3, H, W)
                for b, img in enumerate(images):
                    normalise_image(img, self.config, out=out["image"][b])
            elif name == "command":
                out[name] = np.asarray(batch[name], np.int64)
            else:
                out[name] = np.asarray(batch[name], np.float32)
        return out

    def model_inputs(self, i: int, names: list[str] | tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """Batched (1, ...) feeds of sample i named as spec.INPUTS (image normalised)."""
        shard, j = self._locate(int(i))
        start = int(self._offsets[shard]) + j
        return self.feeds(self.batch(start, start + 1), names)

    def iter_feeds(self, batch_size: int, names: list[str] | tuple[str, ...] | None = None
                   ) -> Iterator[dict[str, np.ndarray]]:
        """Consecutive batches of model feeds (calibration data for quantisation)."""
        wanted = check_names(names, INPUT_NAMES, "input")
        for batch in self.iter_batches(batch_size, [n for n in wanted if n in self.fields]):
            yield self.feeds(batch, wanted)

