"""The bundle's self-check references: a few inputs, the float model's outputs, each verified engine's figure.

The runtime runs them at load on the CPU and engine at hand (:mod:`plop_runtime.selfcheck`, which
also declares the file format and the figure) and refuses the bundle when an output leaves the
tolerance derived here from what the export measured on the engines whose verification passed.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from plop_runtime import selfcheck
from plop_runtime.cpu import cpu_model, engine_isa
from plop_runtime.errors import ExportError, PlopError
from plop_runtime.selfcheck import FILE_KEY, FILE_NAME, SELF_CHECK_KEY  # noqa: F401  (the pipeline's names)

from .torch_runner import TorchRunner

REFERENCE_SAMPLES = 3
log = logging.getLogger("plop_export")


def reference_feeds(feeds: list[dict[str, np.ndarray]], max_neighbours: int,
                    count: int = REFERENCE_SAMPLES) -> list[dict[str, np.ndarray]]:
    """The first ``count`` feeds every engine takes as they are: batch 1 and 1..max_neighbours rows
    (the parity feeds put the real held-out samples first, then the shape cases)."""
    chosen = []
    for feed in feeds:
        batch = next(iter(feed.values())).shape[0]
        rows = feed["nbr_past"].shape[1] if "nbr_past" in feed else 1
        if batch == 1 and 1 <= rows <= max_neighbours:
            chosen.append(feed)
        if len(chosen) == count:
            break
    return chosen


def build_references(pruned, bundle, feeds: list[dict[str, np.ndarray]], engines: tuple[str, ...], out: Path, *,
                     threads: int = 2, margin: float = selfcheck.DEFAULT_MARGIN,
                     floor: float = selfcheck.DEFAULT_FLOOR) -> dict[str, Any]:
    """Write ``out`` (reference.bin) for the graph of ``bundle`` and return plop.json's ``self_check``.

    feeds: candidates (:func:`reference_feeds` picks); engines: those whose verification passed, each
    measured here on this CPU (an engine that cannot run here is left out of the figures and said so).
    """
    from plop_runtime.engines import create_runner

    feeds = [{n: f[n] for n in pruned.inputs} for f in reference_feeds(feeds, pruned.config.max_neighbours)]
    if not feeds:
        raise ExportError("no batch-1 feed to make self-check references from (the parity feeds hold none): "
                          "export with --eval-data DATA")
    with TorchRunner(pruned, mode="eager", threads=max(1, torch.get_num_threads()), name="torch") as ref:
        float_out = [{k: np.array(v) for k, v in ref.infer(f).items()} for f in feeds]
    verified: dict[str, dict[str, Any]] = {}
    skipped = {}
    for engine in engines:
        try:
            with create_runner(engine, bundle, threads=threads, self_check="off", verified_only=False) as runner:
                got = [runner.infer(f) for f in feeds]
        except PlopError as exc:
            skipped[engine] = str(exc)[:300]
            continue
        isa = engine_isa(engine)
        entry = verified.setdefault(isa, {"cpu": cpu_model()})
        entry[engine] = {k: round(v, 8) for k, v in selfcheck.output_figures(float_out, got, feeds).items()}
    if not verified:
        raise ExportError("no engine could run the graph to measure its self-check figure ("
                          + "; ".join(f"{e}: {why}" for e, why in skipped.items())
                          + "): a bundle whose tolerance was never measured would be refused on every load")
    worst = max(v for isa in verified.values() for e, f in isa.items() if e != "cpu" for v in f.values())
    if not np.isfinite(worst) or worst * margin > 1e6:
        raise ExportError(f"the graph's self-check figure is {worst} (relative L2 error against the float model): it "
                          f"does not compute the model; re-export it")
    tensors = selfcheck.write_reference(out, list(zip(feeds, float_out)))
    entry = {"version": selfcheck.VERSION, "file": selfcheck.FILE_KEY, "samples": len(feeds), "tensors": tensors,
             "metric": selfcheck.METRIC, "margin": margin, "floor": floor, "verified": verified,
             "tolerance": selfcheck.tolerances(verified, margin, floor)}
    if skipped:
        entry["not_measured"] = skipped
    log.info("self-check references: %d samples (%.1f kB), tolerance %s", len(feeds), out.stat().st_size / 1e3,
             ", ".join(f"{k} {v:.3g}" for k, v in entry["tolerance"].items()))
    return entry
