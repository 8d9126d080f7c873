"""Fleet-scale replay: drives (or bags) mapped over a Dask cluster, ``plop-predict ... --workers N | --dask ADDR``.

A bundle that goes to a fleet is validated on thousands of hours of logs. :func:`replay_fleet`
submits one task per drive (a drive log of the dataset's split, or a bag) to a Dask cluster: a
local one of ``workers`` processes on loopback (127.0.0.1, no dashboard), or the scheduler at
``scheduler`` (whose workers must see the same paths: a shared file system). Each worker process
loads the bundle once and keeps its :class:`Predictor` for every drive it is given (a lock
serialises the drives of a worker with several threads: a Predictor is not thread-safe); each
drive is replayed from its first frame exactly as the serial ``plop-predict`` does it
(``predict_log`` / ``replay_bag``), so the results are the serial run's (tested, at the same
thread count). A drive that fails is reported by name with its error, the others complete; a
progress bar counts the drives done.

With ``data`` the entries of every drive that succeeded are gathered, in the drives' order, into the
one predictions JSON ``out`` (the serial document when none failed); with ``bags`` each worker
writes its bag's MCAP (``out`` for one bag, ``out/<name>.predictions.mcap`` for several).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import PlopError

FLEET_EXTRA = "pip install 'plop-runtime[fleet]' (or: pip install 'dask[distributed]')"


class FleetError(PlopError):
    """The Dask cluster cannot be started or reached, or the replay ran past its time limit."""


class FleetUnavailableError(FleetError, ImportError):
    """dask.distributed is not installed."""


@dataclass
class DriveResult:
    """One drive's outcome: name, ok, the worker it ran on, seconds, the bundle loads that worker had made
    when it finished (1 once warm), the entries (``data``) or the MCAP summary (``bags``), or the error."""

    name: str
    ok: bool
    worker: str = ""
    seconds: float = 0.0
    loads: int = 0
    rows: list[dict[str, Any]] = field(default_factory=list, repr=False)
    summary: dict[str, Any] = field(default_factory=dict)
    error: str = ""


@dataclass
class FleetResult:
    """Every drive's :class:`DriveResult` in the drives' order, the output written, the workers and the time."""

    drives: list[DriveResult]
    out: str
    workers: int
    seconds: float

    @property
    def failed(self) -> list[DriveResult]:
        return [d for d in self.drives if not d.ok]

    def summary(self) -> str:
        done = len(self.drives) - len(self.failed)
        lines = [f"replayed {done} of {len(self.drives)} drives on {self.workers} worker(s) in {self.seconds:.1f} s; "
                 f"wrote {self.out}"]
        lines += [f"FAILED {d.name}: {d.error}" for d in self.failed]
        return "\n".join(lines)


# -- on the workers ----------------------------------------------------------------------------
_PREDICTORS: dict[tuple, tuple[Any, threading.Lock]] = {}
_LOADS = 0
_GUARD = threading.Lock()


def _predictor(bundle: str, engine: str, threads: int) -> tuple[Any, threading.Lock]:
    """This worker's Predictor for the bundle, loaded on its first drive."""
    global _LOADS
    from ..predictor import Predictor

    key = (str(Path(bundle).resolve()), engine, int(threads))
    with _GUARD:
        if key not in _PREDICTORS:
            _PREDICTORS[key] = (Predictor.from_bundle(bundle, engine=engine, threads=threads), threading.Lock())
            _LOADS += 1
        return _PREDICTORS[key]


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):
        return f"pid {os.getpid()}"


def _run_drive(kind: str, name: str, bundle: str, engine: str, threads: int, job: dict[str, Any]) -> DriveResult:
    """Replay one drive on this worker (``kind`` "log" or "bag"); every failure becomes an error result."""
    started = time.perf_counter()
    result = DriveResult(name=name, ok=False, worker=_worker_name())
    try:
        predictor, lock = _predictor(bundle, engine, threads)
        with lock:
            if kind == "log":
                from ..logs import DriveLog
                from .predict_cli import predict_log

                frames = job["frames"]
                result.rows = predict_log(predictor, DriveLog.open(job["folder"]),
                                          None if frames is None else set(frames), job["stride"])
            else:
                from ..rosbag.replay import replay_bag
                from ..rosbag.topics import BagTopics

                result.summary = replay_bag(predictor, job["bag"], job["out"], BagTopics.from_dict(job["topics"]))
        result.ok = True
    except Exception as exc:  # reported by name; the other drives go on
        result.error = f"{type(exc).__name__}: {exc}"
    result.seconds = round(time.perf_counter() - started, 3)
    result.loads = _LOADS
    return result


# -- on the client -------------------------------------------------------------------------------
def _client(workers: int | None, scheduler: str | None, timeout_s: float) -> tuple[Any, Any]:
    """(client, local cluster or None)."""
    try:
        import logging

        from distributed import Client, LocalCluster
    except ImportError as exc:
        raise FleetUnavailableError(f"fleet replay needs dask.distributed ({exc}): {FLEET_EXTRA}") from None
    if scheduler is not None:
        if not isinstance(scheduler, str) or "://" not in scheduler:
            raise FleetError(f"--dask {scheduler!r}: give the scheduler's address, e.g. tcp://scheduler.example:8786")
        try:
            return Client(scheduler, timeout=timeout_s), None
        except Exception as exc:
            raise FleetError(f"cannot reach the Dask scheduler at {scheduler} ({type(exc).__name__}: {exc}); is it "
                             f"running, and can this machine reach it?") from None
    if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= 1024:
        raise FleetError(f"--workers must be a number of processes in 1..1024, got {workers!r}")
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=None, silence_logs=logging.WARNING)
    return Client(cluster, timeout=timeout_s), cluster


def _jobs(bundle: str, data: str | None, bags: list[str] | None, topics: Any, out: str, split: str | None,
          stride: int) -> tuple[str, list[tuple[str, dict[str, Any]]]]:
    """(kind, [(drive name, job)]) in the drives' order."""
    if (data is None) == (not bags):
        raise FleetError("give either data (a dataset folder) or bags, not both or neither")
    if data is not None:
        from ..bundle import load_bundle
        from .predict_cli import sample_frames, split_scenes

        logs, splits = split_scenes(Path(data), split)
        config = load_bundle(bundle).config
        wanted = sample_frames(Path(data), split, list(splits.get(split, [])), config) if split else None
        return "log", [(lg.scene, {"folder": str(lg.folder), "stride": int(stride),
                                   "frames": None if wanted is None else sorted(wanted.get(lg.scene, set()))})
                       for lg in logs]
    from ..rosbag.reader import bag_name
    from ..rosbag.replay import output_paths
    from ..rosbag.topics import BagTopics

    if isinstance(topics, (str, Path)):
        topics = BagTopics.load(topics)
    topics = (topics or BagTopics()).to_dict()
    paths = [Path(b) for b in bags]
    targets = output_paths(paths, out)
    if len(paths) > 1:
        Path(out).mkdir(parents=True, exist_ok=True)
    return "bag", [(bag_name(b), {"bag": str(b.resolve()), "out": str(t.resolve()), "topics": topics})
                   for b, t in zip(paths, targets)]


def replay_fleet(bundle: str | Path, *, out: str | Path, data: str | Path | None = None,
                 bags: list[str | Path] | None = None, topics: Any = None, split: str | None = "test",
                 stride: int = 5, engine: str = "onnxruntime", threads: int = 1, workers: int | None = None,
                 scheduler: str | None = None, progress: bool = True, timeout_s: float = 24 * 3600.0,
                 client: Any = None) -> FleetResult:
    """Replay the drives of ``data`` (a dataset's split) or the ``bags`` on a Dask cluster (module docstring).

    workers: start a local cluster of this many processes (1 thread each); scheduler: use this one
    instead; client: an existing ``distributed.Client`` (neither started nor closed here). threads:
    engine threads per worker. timeout_s: the whole replay's limit (FleetError past it). Returns a
    :class:`FleetResult` (``failed``: the drives that did not complete, by name, with their errors).
    """
    started = time.perf_counter()
    bundle, out = str(Path(bundle).resolve()), str(out)
    kind, jobs = _jobs(bundle, None if data is None else str(data), None if bags is None else [str(b) for b in bags],
                       topics, out, split, stride)
    cluster = None
    if client is None:
        client, cluster = _client(workers if scheduler is None else None, scheduler, min(timeout_s, 120.0))
    try:
        from distributed import as_completed

        futures = {client.submit(_run_drive, kind, name, bundle, engine, int(threads), job, pure=False): i
                   for i, (name, job) in enumerate(jobs)}
        results: list[DriveResult | None] = [None] * len(jobs)
        bar = _bar(len(jobs), progress)
        try:
            for future in as_completed(futures, timeout=timeout_s):
                i = futures[future]
                try:
                    results[i] = future.result()
                except Exception as exc:  # the task itself could not run (a worker died, ...)
                    results[i] = DriveResult(name=jobs[i][0], ok=False, error=f"{type(exc).__name__}: {exc}")
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(jobs[i][0])
        except TimeoutError:
            raise FleetError(f"the fleet replay ran past {timeout_s:.0f} s with "
                             f"{sum(r is None for r in results)} of {len(jobs)} drives unfinished") from None
        finally:
            if bar is not None:
                bar.close()
        n_workers = len(client.scheduler_info().get("workers", {}))
    finally:
        if cluster is not None:
            client.close()
            cluster.close()
    drives = [r for r in results if r is not None]
    if kind == "log":
        from ..bundle import load_bundle
        from .predict_cli import predictions_document, write_document

        document = predictions_document(load_bundle(bundle), engine, [row for d in drives if d.ok for row in d.rows])
        write_document(out, document)
    return FleetResult(drives=drives, out=out, workers=n_workers, seconds=round(time.perf_counter() - started, 3))


def _bar(total: int, enabled: bool) -> Any:
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, desc="fleet replay", unit="drive", file=sys.stderr)
