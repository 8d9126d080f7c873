"""Stage 4: check an exported graph against its float source; the one verifier of plop-export and plop-verify.

:func:`verify_graph` runs every check on each engine asked for (the runtime's own runners, with the
settings the car uses), in order, and reports every failure, not just the first:

- Parity: the torch graph and the exported graph on the same feeds (real samples, then the shape
  cases N = 1, N = max, batch 2), output names, then shapes, then values per output against the
  spec's tolerances (an element passes when ``|graph - torch| <= atol + rtol * |torch|``). FP32 must
  pass; INT8 reports its error distribution (max / mean / p99 absolute error per output).
- Accuracy: minADE_K, minFDE_K, miss rate (2 m) and confADE (the top mode, the one the car follows)
  of the graph against the torch model on a held-out split; the relative loss on ego and neighbour
  minADE and confADE is gated by ``max_accuracy_loss``, and the top-mode agreement (the share of
  agents that follow the same trajectory in both graphs: the same highest-pi mode, unless the float
  model was tied between the two or they mean the same path; :func:`top_mode_agreement`) by
  ``min_top_mode_agreement``.
- Branches: the codes the heads read (image, BEV, ego and neighbour tracks, seg logits where kept)
  against the float model's, read with forward hooks on the torch side and from a verification-only
  copy of the graph with the codes as extra outputs (:mod:`plop_export.probe`) on the engine side;
  relative error and cosine similarity per sample, tolerances from ``plop_runtime.spec.BRANCHES``.
  Output parity and accuracy alone cannot see a broken camera path in a model whose trajectories do
  not depend on the camera.
- Sensitivity: each ablation the graph's inputs allow (``spec.ABLATIONS``): where the float model's
  trajectories respond to the ablated input, the graph's must respond the same way.

``plop-export`` runs it on the graph it is about to ship (:class:`AccuracyGateError` or
:class:`VerificationError` refuse it, after the FP32 parity of each exported graph, checked at once
with :func:`check_parity`: :class:`ParityError`); ``plop-verify`` runs it on an existing bundle
against the checkpoint its manifest names (:func:`verify_bundle`), with ``--layers`` also the
per-layer INT8 error (:mod:`plop_export.layers`).

Feeds never carry a zero-size neighbour axis: ONNX Runtime aborts the process on N = 0.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Protocol

import numpy as np
import torch

from plop_runtime import poly, spec
from plop_runtime.bundle import Bundle
from plop_runtime.config import PLOPConfig
from plop_runtime.errors import AccuracyGateError, ExportError, ParityError, VerificationError
from plop_runtime.metrics import means_from_coef

from .probe import probe_bundle
from .prune import PrunedModel, _format_table
from .torch_runner import TorchRunner

GATED_METRICS = ("ego_minADE", "nbr_minADE", "ego_confADE", "nbr_confADE")
AGREEMENT_METRICS = ("ego_top_mode_agreement", "nbr_top_mode_agreement")
MIN_TOP_MODE_AGREEMENT = 0.97  # an INT8 graph may change the followed trajectory of at most 3 % of agents
# A top mode whose mean stays this close (ADE, metres) to the reference's top-mode mean is the same followed
# trajectory: near-tied modes that mean the same path swap under any perturbation of the weights.
FOLLOWED_TOLERANCE_M = 0.25
# A reference whose two modes' weights differ by at most this much had no preference between them: a graph that
# picks the other one changes nothing the float model decided (measured on the main job's INT8 bundle: every
# changed top mode had a margin under 0.0014; issue 25 note).
PI_TIE = 0.01
CHECKS = ("parity", "accuracy", "branches", "sensitivity")  # the verifier's checks, in the order they run
CPU_ENGINES = ("onnxruntime", "openvino")  # the engines a bundle may meet on a car's CPU, verified by default


def installed_engines() -> tuple[str, ...]:
    """The CPU engines installed here (:data:`CPU_ENGINES`): what the export verifies on by default, since
    ``engine="auto"`` may pick any of them at run time."""
    from plop_runtime.engines import available_engines

    have = available_engines()
    return tuple(e for e in CPU_ENGINES if have.get(e))
log = logging.getLogger("plop_export")


@dataclass(frozen=True)
class VerifyConfig:
    """How a graph is checked against its source: feeds for output parity (real samples, then the
    shape cases), held-out samples for accuracy (None: the whole split), the relative minADE /
    confADE loss allowed (0.02 = 2 %), the share of agents whose top mode must not change, the
    held-out samples the branch codes and the ablations are compared on, the calibration-like
    samples of the per-layer INT8 report (``plop-verify --layers``), the engines the export verifies
    on (default: every installed CPU engine), whether an engine that fails is recorded as not allowed
    for the bundle instead of failing the export (``exclude_failing_engines``), and the checks (of
    :data:`CHECKS`) the export only reports instead of refusing the graph."""

    parity_samples: int = 4
    eval_samples: int | None = 200
    max_accuracy_loss: float = 0.02
    min_top_mode_agreement: float = MIN_TOP_MODE_AGREEMENT
    branch_samples: int = 16
    layer_samples: int = 8
    engines: tuple[str, ...] = field(default_factory=installed_engines)
    report_only: tuple[str, ...] = ()
    exclude_failing_engines: bool = False

    def __post_init__(self) -> None:
        if self.max_accuracy_loss < 0:
            raise ExportError(f"max_accuracy_loss must be >= 0, got {self.max_accuracy_loss}")
        if not 0.0 <= self.min_top_mode_agreement <= 1.0:
            raise ExportError(f"min_top_mode_agreement is a share in [0, 1], got {self.min_top_mode_agreement}")
        if self.parity_samples < 0:
            raise ExportError(f"parity_samples must be >= 0, got {self.parity_samples}")
        for name in ("engines", "report_only"):
            if not isinstance(getattr(self, name), tuple):
                object.__setattr__(self, name, tuple(getattr(self, name)))
        unknown = [c for c in self.report_only if c not in CHECKS]
        if unknown:
            raise ExportError(f"report_only: unknown checks {unknown}; choose from {list(CHECKS)}")
        if not self.engines:
            raise ExportError("engines: name at least one engine to verify on (onnxruntime)")
        if self.branch_samples < 1 or self.layer_samples < 1:
            raise ExportError(f"branch_samples and layer_samples must be >= 1, got {self.branch_samples} and "
                              f"{self.layer_samples}")
        if self.eval_samples is not None and self.eval_samples < 1:
            raise ExportError(f"eval_samples must be >= 1 or None (the whole split), got {self.eval_samples}")


class SampleSource(Protocol):
    """What the verifier and the calibrator read (``plop_runtime.samples.SampleReader`` fits).

    ``model_inputs(i)`` gives batched (1, ...) feeds named as ``spec.INPUTS``; ``source[i]`` the
    raw fields: ego_future (T, 2), ego_future_mask (T,), nbr_future (N, T, 2),
    nbr_future_mask (N, T), nbr_mask (N,). ``config``: the config the samples were built for.
    """

    config: PLOPConfig

    def __len__(self) -> int: ...
    def model_inputs(self, i: int) -> dict[str, np.ndarray]: ...
    def __getitem__(self, i: int) -> dict[str, np.ndarray]: ...


# Runners -----------------------------------------------------------------------------------------

def _base_runner():
    from polygraphy.backend.base import BaseRunner

    return BaseRunner


def polygraphy_runner(runner, name: str | None = None):
    """A Polygraphy runner around a runtime Runner (the project's one :class:`TorchRunner`, or any engine).

    Polygraphy's PytRunner needs CUDA; this adapter gives Comparator the CPU torch reference through
    the same Runner interface the runtime and ``plop-bench`` use.
    """
    from polygraphy.common import TensorMetadata

    class _Adapter(_base_runner()):  # type: ignore[misc]
        def __init__(self) -> None:
            super().__init__(name=name or runner.name, prefix="plop-runner")

        def activate_impl(self) -> None:
            runner.activate()

        def get_input_metadata_impl(self):
            meta = TensorMetadata()
            for s in runner.input_specs:
                meta.add(s.name, dtype=np.dtype(s.dtype), shape=[None if isinstance(d, str) else d for d in s.shape])
            return meta

        def infer_impl(self, feed_dict):
            out = runner.infer({n: np.ascontiguousarray(feed_dict[n]) for n in runner.bundle.input_names}, check=False)
            self.inference_time = runner.last_inference_time()
            return OrderedDict((n, out[n]) for n in runner.bundle.output_names)

        def deactivate_impl(self) -> None:
            runner.deactivate()

    return _Adapter()


def torch_reference(pruned: PrunedModel):
    """The pruned graph in PyTorch eager FP32 as a Polygraphy runner (threads left as torch has them)."""
    return polygraphy_runner(TorchRunner(pruned, mode="eager", threads=max(1, torch.get_num_threads())), name="torch")


def onnx_runner(path: str | Path, threads: int = 2, name: str = "onnxruntime"):
    """Polygraphy ONNX Runtime runner on the CPU provider."""
    import onnxruntime as ort
    from polygraphy.backend.onnxrt import OnnxrtRunner

    from plop_runtime.engines.onnxruntime import session_options

    def session():
        return ort.InferenceSession(str(path), session_options(threads), providers=["CPUExecutionProvider"])

    return OnnxrtRunner(session, name=name)


def run_both(pruned: PrunedModel, onnx_path: str | Path, feeds: list[dict[str, np.ndarray]]) -> tuple[list[dict], list[dict]]:
    """Run the torch graph and the ONNX graph on the same feeds; (torch outputs, onnx outputs)."""
    from polygraphy.comparator import Comparator
    from polygraphy.logger import G_LOGGER

    feeds = [{n: f[n] for n in pruned.inputs} for f in feeds]
    for f in feeds:
        if "nbr_past" in f and f["nbr_past"].shape[1] == 0:
            raise ExportError("a feed has N = 0 neighbours; ONNX Runtime aborts on a zero-size axis: feed one masked row")
    with G_LOGGER.verbosity(G_LOGGER.ERROR):
        results = Comparator.run([torch_reference(pruned), onnx_runner(onnx_path)], data_loader=feeds)
    (_, torch_iters), (_, onnx_iters) = list(results.items())
    return [dict(it) for it in torch_iters], [dict(it) for it in onnx_iters]


# The bundle side: the runtime's own runners ------------------------------------------------------

# Runner options per engine for verification: the parity feeds include a batch of 2 (OpenVINO bounds
# the batch axis, to 1 by default).
ENGINE_OPTIONS: dict[str, dict] = {"openvino": {"max_batch": 2}}


def graph_bundle(model: str | Path | bytes, pruned: PrunedModel | None = None, *, precision: str = "fp32",
                 manifest: dict | None = None) -> Bundle:
    """An in-memory Bundle of a graph that is not bundled yet (the export verifies the graph it will
    ship): its inputs and outputs from ``manifest`` or else from ``pruned`` (the spec's declaration);
    no hash is checked, there is none yet."""
    from plop_runtime.bundle import _io_specs

    data = model if isinstance(model, bytes) else Path(model).read_bytes()
    if manifest is None:
        if pruned is None:
            raise ExportError("graph_bundle needs the pruned graph or a manifest to declare its inputs and outputs")
        manifest = {"variant": pruned.variant, "precision": precision, "config": pruned.config.to_dict(),
                    "inputs": spec.io_description(pruned.inputs, pruned.config, outputs=False),
                    "outputs": spec.io_description(pruned.outputs, pruned.config, outputs=True)}
    config = PLOPConfig.from_dict(manifest["config"])
    return Bundle(path=Path("<memory>") if isinstance(model, bytes) else Path(model).parent, manifest=manifest,
                  config=config, model_bytes=data, sha256="(not yet bundled)", variant=manifest["variant"],
                  precision=manifest["precision"], inputs=_io_specs(manifest, config, "inputs"),
                  outputs=_io_specs(manifest, config, "outputs"))


def open_runner(engine: str, bundle: Bundle, threads: int = 2):
    """An inactive runtime runner of ``engine`` for ``bundle`` (use it as a context manager)."""
    from plop_runtime.engines import create_runner

    return create_runner(engine, bundle, threads=threads, self_check="report", verified_only=False,
                         **ENGINE_OPTIONS.get(engine, {}))


def run_all(runner, feeds: list[dict[str, np.ndarray]], *, progress: bool = False, desc: str = "") -> list[dict]:
    """``runner.infer`` on each feed (only the inputs it declares), outputs as fresh arrays."""
    from tqdm import tqdm

    names = runner.bundle.input_names
    return [{k: np.array(v) for k, v in runner.infer({n: f[n] for n in names}).items()}
            for f in tqdm(feeds, desc=desc, disable=not progress, leave=False)]


# Parity ------------------------------------------------------------------------------------------

@dataclass
class OutputError:
    """Error distribution of one output over all compared feeds (absolute units of the output)."""

    name: str
    max_abs: float
    mean_abs: float
    p99_abs: float
    max_rel: float
    atol: float
    rtol: float
    within_tolerance: float  # fraction of elements that pass |a - b| <= atol + rtol |b|

    @property
    def passed(self) -> bool:
        return self.within_tolerance == 1.0


@dataclass
class ParityReport:
    """Names, shapes and values of the ONNX outputs against the torch graph's."""

    precision: str
    feeds: int
    cases: list[str]
    failures: list[str] = field(default_factory=list)
    outputs: list[OutputError] = field(default_factory=list)
    engine: str = "onnxruntime"

    @property
    def passed(self) -> bool:
        return not self.failures

    def to_dict(self) -> dict:
        return {"precision": self.precision, "feeds": self.feeds, "cases": self.cases, "passed": self.passed,
                "failures": self.failures,
                "outputs": {o.name: {"max_abs": o.max_abs, "mean_abs": o.mean_abs, "p99_abs": o.p99_abs,
                                     "max_rel": o.max_rel, "atol": o.atol, "rtol": o.rtol,
                                     "within_tolerance": o.within_tolerance} for o in self.outputs}}

    def table(self) -> str:
        rows = [("output", "max abs", "mean abs", "p99 abs", "max rel", "atol", "in tol", "gate")]
        for o in self.outputs:
            rows.append((o.name, f"{o.max_abs:.2e}", f"{o.mean_abs:.2e}", f"{o.p99_abs:.2e}", f"{o.max_rel:.2e}",
                         f"{o.atol:.0e}", f"{100 * o.within_tolerance:.2f} %",
                         ("yes" if o.passed else "NO") if self.precision == "fp32" else "n/a"))
        engine = {"onnxruntime": "ONNX Runtime", "openvino": "OpenVINO"}.get(self.engine, self.engine)
        head = f"parity ({self.precision}, {engine} vs torch, {self.feeds} feeds: {', '.join(self.cases)})"
        text = head + "\n" + _format_table(rows)
        if self.failures:
            text += "\nfailures:\n" + "\n".join(f"  - {f}" for f in self.failures)
        return text

    def raise_if_failed(self) -> None:
        if self.failures:
            raise ParityError(f"ONNX output disagrees with the torch graph ({len(self.failures)} failure(s)):\n"
                              + "\n".join(f"  - {f}" for f in self.failures)
                              + "\nre-export with the other exporter (exporter='dynamo') or another opset and report it")


def compare(reference: list[dict[str, np.ndarray]], candidate: list[dict[str, np.ndarray]],
            outputs: tuple[str, ...], *, precision: str = "fp32", cases: list[str] | None = None) -> ParityReport:
    """Check names, then shapes, then values of ``candidate`` against ``reference``, per feed.

    Every failure is collected. For "int8" the values are measured but out-of-tolerance elements
    are not failures (quantisation is judged by the accuracy gate).
    """
    report = ParityReport(precision=precision, feeds=len(reference), cases=cases or [])
    if len(reference) != len(candidate):
        report.failures.append(f"{len(candidate)} results for {len(reference)} feeds")
    pairs = list(zip(reference, candidate))
    for i, (ref, got) in enumerate(pairs):
        missing = [n for n in outputs if n not in got]
        extra = [n for n in got if n not in outputs]
        if missing or extra:
            report.failures.append(f"feed {i}: output names differ: missing {missing}, unexpected {extra}")
    shape_ok: dict[str, bool] = {n: True for n in outputs}
    for i, (ref, got) in enumerate(pairs):
        for n in outputs:
            if n in got and n in ref and got[n].shape != ref[n].shape:
                shape_ok[n] = False
                report.failures.append(f"feed {i}: {n} has shape {tuple(got[n].shape)}, torch gives {tuple(ref[n].shape)}")
    for n in outputs:
        s = spec.output_spec(n)
        usable = [(r[n], g[n]) for r, g in pairs if n in g and n in r and g[n].shape == r[n].shape]
        if not usable or not shape_ok[n]:
            continue
        ref_all = np.concatenate([r.astype(np.float64).ravel() for r, _ in usable])
        got_all = np.concatenate([g.astype(np.float64).ravel() for _, g in usable])
        absdiff = np.abs(got_all - ref_all)
        finite = np.isfinite(got_all)
        absdiff = np.where(finite, absdiff, np.inf)
        ok = absdiff <= s.atol + s.rtol * np.abs(ref_all)
        rel = absdiff / np.maximum(np.abs(ref_all), 1e-12)
        err = OutputError(name=n, max_abs=float(absdiff.max()), mean_abs=float(absdiff.mean()),
                          p99_abs=float(np.quantile(absdiff, 0.99)), max_rel=float(rel.max()),
                          atol=s.atol, rtol=s.rtol, within_tolerance=float(ok.mean()))
        report.outputs.append(err)
        if not finite.all():
            report.failures.append(f"{n}: {int((~finite).sum())} non-finite values")
        elif precision == "fp32" and not err.passed:
            report.failures.append(f"{n}: {int((~ok).sum())} of {ok.size} values outside atol {s.atol:g} + rtol {s.rtol:g} "
                                   f"(max abs error {err.max_abs:.3g})")
    return report


def parity_feeds(pruned: PrunedModel, samples: SampleSource | None = None, *, count: int = 4,
                 seed: int = 0) -> tuple[list[dict[str, np.ndarray]], list[str]]:
    """Feeds for the parity check: real samples if given, plus shape cases N = 1, N = max, batch 2.

    The shape cases use random inputs (they test the dynamic axes, not accuracy).
    """
    feeds, cases = [], []
    if samples is not None and len(samples):
        for i in range(min(count, len(samples))):
            feeds.append(_ensure_neighbours(samples.model_inputs(i)))
        cases.append(f"{len(feeds)} real samples")
    n_max = pruned.config.max_neighbours
    for batch, n, label in ((1, 1, "N=1"), (1, n_max, f"N={n_max}"), (2, n_max, f"batch 2 N={n_max}")):
        ex = pruned.example_inputs(batch=batch, neighbours=n, seed=seed + len(feeds))
        feeds.append({k: v.numpy() for k, v in ex.items()})
        cases.append(label)
    return feeds, cases


def check_parity(pruned: PrunedModel, onnx_path: str | Path, feeds: list[dict[str, np.ndarray]], *,
                 precision: str = "fp32", cases: list[str] | None = None) -> ParityReport:
    """Run both graphs on ``feeds`` and compare; FP32 failures raise ParityError."""
    ref, got = run_both(pruned, onnx_path, feeds)
    report = compare(ref, got, pruned.outputs, precision=precision, cases=cases)
    if precision == "fp32":
        report.raise_if_failed()
    return report


def _ensure_neighbours(feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Replace a zero-size neighbour axis by one masked, zero row (never feed N = 0)."""
    feeds = dict(feeds)
    if "nbr_past" in feeds and feeds["nbr_past"].shape[1] == 0:
        b, _, p, c = feeds["nbr_past"].shape
        feeds["nbr_past"] = np.zeros((b, 1, p, c), np.float32)
        feeds["nbr_mask"] = np.zeros((b, 1), np.float32)
    return feeds


# Accuracy ----------------------------------------------------------------------------------------

def trajectory_metrics(outputs: list[dict[str, np.ndarray]], truths: list[dict[str, np.ndarray]],
                       config: PLOPConfig) -> dict[str, float]:
    """minADE_K / minFDE_K / miss rate (2 m) for ego and (where predicted) neighbours, K = all modes.

    ``outputs[i]`` are one sample's model outputs (batch 1); ``truths[i]`` its raw fields
    (ego_future (T, 2), ego_future_mask (T,), nbr_future (N, T, 2), nbr_future_mask (N, T),
    nbr_mask (N,)). Scoring is ``plop_runtime.metrics.MetricAccumulator`` (nuScenes definitions);
    neighbours count where nbr_mask is 1 and at least one future step is known. Also reports
    confADE (the highest-pi mode) and the number of scored agents.
    """
    from plop_runtime.metrics import MetricAccumulator

    k = config.num_modes
    acc = {"ego": MetricAccumulator(ks=(k,)), "nbr": MetricAccumulator(ks=(k,))}
    for out, truth in zip(outputs, truths):
        acc["ego"].add_coef(out["ego_coef"][:1], out["ego_pi"][:1], np.asarray(truth["ego_future"])[None],
                            np.asarray(truth["ego_future_mask"])[None], config.dt)
        if "nbr_coef" in out:
            present = np.asarray(truth["nbr_mask"]) > 0.5  # (N,)
            n = min(out["nbr_coef"].shape[1], len(present))
            keep = np.flatnonzero(present[:n])
            if len(keep):
                acc["nbr"].add_coef(out["nbr_coef"][0, keep], out["nbr_pi"][0, keep],
                                    np.asarray(truth["nbr_future"])[keep], np.asarray(truth["nbr_future_mask"])[keep],
                                    config.dt)
    metrics: dict[str, float] = {}
    for who, a in acc.items():
        if a.count:
            summary = a.summary()
            metrics[f"{who}_minADE"] = summary[f"minADE_{k}"]
            metrics[f"{who}_minFDE"] = summary[f"minFDE_{k}"]
            metrics[f"{who}_miss_rate"] = summary[f"MR_{k}"]
            metrics[f"{who}_confADE"] = summary["confADE"]
            metrics[f"{who}_agents"] = a.count
    return metrics


def top_mode_agreement(reference: list[dict[str, np.ndarray]], candidate: list[dict[str, np.ndarray]],
                       truths: list[dict[str, np.ndarray]], config: PLOPConfig | None = None,
                       tolerance_m: float = FOLLOWED_TOLERANCE_M) -> dict[str, float]:
    """Share of agents whose followed trajectory the candidate keeps (batch 1 each): the same highest-pi
    mode; or a mode the reference weighted within :data:`PI_TIE` of its top one (the float model had no
    preference: its own top mode is then a coin flip that any rounding may turn); or (with ``config`` and
    coefficients) a top mode whose mean stays within ``tolerance_m`` (ADE over the horizon) of the
    reference's top-mode mean (modes that mean the same path).

    Ego: every sample; neighbours: the present ones (nbr_mask 1) with a known future step, the
    agents :func:`trajectory_metrics` scores.
    """
    return _agreement(reference, candidate, truths, config, tolerance_m)["agreement"]


def _agreement(reference, candidate, truths, config, tolerance_m) -> dict[str, dict[str, float]]:
    """{"agreement": the gated shares (:func:`top_mode_agreement`), "detail": the index-only shares and,
    where the index changed, the reference's pi margin between the two modes and the followed trajectory's
    displacement (median, max)}."""
    same: dict[str, list[bool]] = {"ego": [], "nbr": []}
    index: dict[str, list[bool]] = {"ego": [], "nbr": []}
    moved: dict[str, list[float]] = {"ego": [], "nbr": []}
    margin: dict[str, list[float]] = {"ego": [], "nbr": []}
    for ref, cand, truth in zip(reference, candidate, truths):
        for who in ("ego", "nbr"):
            if f"{who}_pi" not in ref or f"{who}_pi" not in cand:
                continue
            k = np.shape(ref[f"{who}_pi"])[-1]
            r_pi = np.asarray(ref[f"{who}_pi"][0], dtype=np.float64).reshape(-1, k)  # (A, K): A = 1 ego, N neighbours
            r_top = np.argmax(r_pi, axis=-1)
            c_top = np.argmax(np.asarray(cand[f"{who}_pi"][0]).reshape(-1, k), axis=-1)
            if who == "ego":
                rows = np.array([0])
            else:
                present = (np.asarray(truth["nbr_mask"]) > 0.5) & (np.asarray(truth["nbr_future_mask"]) > 0.5).any(-1)
                rows = np.flatnonzero(present[:min(len(r_top), len(present))])
            paths = config is not None and f"{who}_coef" in ref and f"{who}_coef" in cand
            if paths:  # (A, K, 2, D) views; a mean is decoded only where the top index changed
                r_coef = np.asarray(ref[f"{who}_coef"][0]).reshape(-1, k, *np.shape(ref[f"{who}_coef"])[-2:])
                c_coef = np.asarray(cand[f"{who}_coef"][0]).reshape(r_coef.shape)
            for j in rows:
                index[who].append(bool(r_top[j] == c_top[j]))
                if index[who][-1]:
                    same[who].append(True)
                    continue
                margin[who].append(float(r_pi[j, r_top[j]] - r_pi[j, c_top[j]]))  # how decided the reference was
                kept = margin[who][-1] <= PI_TIE
                if paths:  # each graph's followed mean (its own top mode, its own coefficients)
                    r_mean, c_mean = (means_from_coef(c[j, t[j]].astype(np.float64), config.horizon, config.dt)
                                      for c, t in ((r_coef, r_top), (c_coef, c_top)))  # (T, 2) each
                    moved[who].append(float(np.linalg.norm(r_mean - c_mean, axis=-1).mean()))
                    kept = kept or moved[who][-1] <= tolerance_m
                same[who].append(kept)
    detail: dict[str, float] = {}
    for who in ("ego", "nbr"):
        if index[who]:
            detail[f"{who}_top_index_agreement"] = float(np.mean(index[who]))
        if moved[who]:
            detail[f"{who}_changed_followed_ade_median_m"] = float(np.median(moved[who]))
            detail[f"{who}_changed_followed_ade_max_m"] = float(np.max(moved[who]))
        if margin[who]:
            detail[f"{who}_changed_pi_margin_median"] = float(np.median(margin[who]))
            detail[f"{who}_changed_pi_margin_max"] = float(np.max(margin[who]))
    return {"agreement": {f"{who}_top_mode_agreement": float(np.mean(v)) for who, v in same.items() if v},
            "detail": detail}


@dataclass
class AccuracyReport:
    """Metrics of the torch graph and the ONNX graph on the same held-out samples."""

    split: str
    samples: int
    torch: dict[str, float]
    onnx: dict[str, float]
    max_accuracy_loss: float
    agreement: dict[str, float] = field(default_factory=dict)
    min_top_mode_agreement: float = MIN_TOP_MODE_AGREEMENT
    agreement_detail: dict[str, float] = field(default_factory=dict)

    def loss(self, metric: str) -> float:
        """Relative loss (onnx - torch) / torch; positive means the ONNX model is worse."""
        a, b = self.torch[metric], self.onnx[metric]
        if a == 0:
            return 0.0 if b == 0 else float("inf")
        return (b - a) / abs(a)

    @property
    def gated(self) -> list[str]:
        return [m for m in GATED_METRICS if m in self.torch and m in self.onnx]

    def failures(self) -> list[str]:
        """One line per failing figure (empty when the gate passes)."""
        out = [f"{m} rises from {self.torch[m]:.4f} m (torch) to {self.onnx[m]:.4f} m, a {100 * self.loss(m):.2f} % "
               f"loss > the allowed {100 * self.max_accuracy_loss:g} %"
               for m in self.gated if self.loss(m) > self.max_accuracy_loss]
        out += [f"{m} is {100 * v:.1f} % (the followed trajectory changed on {100 * (1 - v):.1f} % of agents: "
                f"another top mode where the float model was not tied, more than {FOLLOWED_TOLERANCE_M:g} m ADE away), "
                f"below the "
                f"required {100 * self.min_top_mode_agreement:g} %"
                for m, v in self.agreement.items() if v < self.min_top_mode_agreement]
        return out

    def to_dict(self) -> dict:
        return {"split": self.split, "samples": self.samples, "torch": self.torch, "onnx": self.onnx,
                "relative_loss": {m: self.loss(m) for m in self.gated}, "max_accuracy_loss": self.max_accuracy_loss,
                "top_mode_agreement": self.agreement, "min_top_mode_agreement": self.min_top_mode_agreement,
                "followed_tolerance_m": FOLLOWED_TOLERANCE_M, "pi_tie": PI_TIE, "agreement_detail": self.agreement_detail,
                "failures": self.failures(), "passed": not self.failures()}

    def table(self) -> str:
        rows = [("metric", "torch", "onnx", "rel. change", "gate")]
        for m in self.torch:
            if m.endswith("_agents"):
                continue
            gate = ""
            if m in self.gated:
                gate = "ok" if self.loss(m) <= self.max_accuracy_loss else f"FAIL (> {100 * self.max_accuracy_loss:g} %)"
            a, b = self.torch[m], self.onnx.get(m, float("nan"))
            change = f"{100 * (b - a) / abs(a):+.2f} %" if a else "n/a"
            rows.append((m, f"{a:.4f}", f"{b:.4f}", change, gate))
        for m, v in self.agreement.items():
            gate = "ok" if v >= self.min_top_mode_agreement else f"FAIL (< {100 * self.min_top_mode_agreement:g} %)"
            rows.append((m, "", f"{100 * v:.1f} %", "", gate))
        for m, v in self.agreement_detail.items():
            value = f"{100 * v:.1f} %" if m.endswith("_agreement") else f"{v:.3f}" + (" m" if m.endswith("_m") else "")
            rows.append((m, "", value, "", "info"))
        return f"accuracy ({self.split} split, {self.samples} samples)\n" + _format_table(rows)

    def gate(self, *, precision: str, recipe: str | None, calib_method: str | None) -> None:
        """AccuracyGateError naming every failing figure (see :meth:`failures`)."""
        failures = self.failures()
        if failures:
            raise AccuracyGateError(
                f"accuracy gate ({self.split} split, {precision}{f', recipe {recipe}' if recipe else ''}): "
                + "; ".join(failures) + f"; try {suggestion(precision, recipe, calib_method)}")


def suggestion(precision: str, recipe: str | None, calib_method: str | None) -> str:
    """What to try when the gate fails, from the recipe that failed."""
    if precision != "int8":
        return "checking the export: an FP32 graph should not lose accuracy (re-export with exporter='dynamo')"
    tips = []
    if recipe == "static-qdq":
        if calib_method != "entropy":
            tips.append("--calib-method entropy")
        if calib_method != "percentile":
            tips.append("--calib-method percentile")
        tips.append("more calibration samples (--calib-samples)")
        tips.append("the dynamic recipe (--int8-dynamic)")
    tips.append("fp32 (drop --int8)")
    tips.append("a larger --max-accuracy-loss if the loss is acceptable")
    return ", or ".join(tips)


def accuracy_feeds(samples: SampleSource, max_samples: int | None, split: str
                   ) -> tuple[list[dict[str, np.ndarray]], list[dict[str, np.ndarray]]]:
    """(batch-1 feeds, raw fields) of the first ``max_samples`` samples (all when None)."""
    count = len(samples) if max_samples is None else min(len(samples), max_samples)
    if count == 0:
        raise ExportError(f"the {split} split has no samples to evaluate accuracy on; pass --eval-data with a held-out split")
    return [_ensure_neighbours(samples.model_inputs(i)) for i in range(count)], [samples[i] for i in range(count)]


def accuracy_report(torch_out: list[dict[str, np.ndarray]], graph_out: list[dict[str, np.ndarray]],
                    truths: list[dict[str, np.ndarray]], config: PLOPConfig, *, split: str,
                    max_accuracy_loss: float = 0.02,
                    min_top_mode_agreement: float = MIN_TOP_MODE_AGREEMENT) -> AccuracyReport:
    """Metrics and top-mode agreement of both graphs' outputs on the same samples (batch 1 each)."""
    agreement = _agreement(torch_out, graph_out, truths, config, FOLLOWED_TOLERANCE_M)
    return AccuracyReport(split=split, samples=len(truths), torch=trajectory_metrics(torch_out, truths, config),
                          onnx=trajectory_metrics(graph_out, truths, config), max_accuracy_loss=max_accuracy_loss,
                          agreement=agreement["agreement"], min_top_mode_agreement=min_top_mode_agreement,
                          agreement_detail=agreement["detail"])


def evaluate_accuracy(pruned: PrunedModel, onnx_path: str | Path, samples: SampleSource, *, split: str,
                      max_samples: int | None = None, max_accuracy_loss: float = 0.02,
                      min_top_mode_agreement: float = MIN_TOP_MODE_AGREEMENT, engine: str = "onnxruntime",
                      progress: bool = False) -> AccuracyReport:
    """Metrics of the torch graph and the graph at ``onnx_path`` on ``engine`` on ``samples`` (batch 1
    each); the gate is applied by the caller."""
    feeds, truths = accuracy_feeds(samples, max_samples, split)
    bundle = graph_bundle(onnx_path, pruned)
    with TorchRunner(pruned, mode="eager", threads=max(1, torch.get_num_threads()), name="torch") as ref:
        torch_out = run_all(ref, feeds, progress=progress, desc=f"accuracy ({split}, torch)")
    with open_runner(engine, bundle) as runner:
        graph_out = run_all(runner, feeds, progress=progress, desc=f"accuracy ({split}, {engine})")
    return accuracy_report(torch_out, graph_out, truths, pruned.config, split=split,
                           max_accuracy_loss=max_accuracy_loss, min_top_mode_agreement=min_top_mode_agreement)


METRICS_NOTE = ("plop_runtime.metrics.MetricAccumulator: minADE_K, minFDE_K, MR_K at 2 m with K = num_modes, confADE; "
                "top_mode_agreement: share of agents that follow the same trajectory in both graphs (the same highest-pi mode, "
                "one the float model weighted within pi_tie of it, or one whose mean is within followed_tolerance_m ADE of it); agreement_detail: the index-only share "
                "and how far the followed trajectory moved where the index changed")


# Branches: the codes the heads read ----------------------------------------------------------------

def torch_codes(model, feeds: list[dict[str, np.ndarray]], names: Iterable[str]) -> list[dict[str, np.ndarray]]:
    """The float model's branch codes on each feed, read with forward hooks
    (:func:`plop_deploy.activity.branch_codes`): image (B, Ci), bev (B, Cb), ego (B, He),
    nbr (B, N, Hn) and seg (the seg_logits output), for the branch ``names`` asked for."""
    from plop_deploy.activity import branch_codes

    names = tuple(names)
    out = []
    with torch.inference_mode(), branch_codes(model) as codes:
        for f in feeds:
            t = {k: torch.from_numpy(np.ascontiguousarray(f[k])) for k in spec.INPUT_NAMES}
            result = model(**t)
            sample = {}
            for name in names:
                if name == "seg":
                    sample[name] = result["seg_logits"].numpy().copy()
                elif name == "nbr":  # the encoder runs on (B * N, P, 2): back to (B, N, Hn)
                    sample[name] = codes["nbr"].reshape(*t["nbr_past"].shape[:2], -1).numpy().copy()
                else:
                    sample[name] = codes[name].numpy().copy()
            out.append(sample)
    return out


@dataclass
class BranchError:
    """How far one branch's code in the graph departs from the float model's, over the samples:
    per sample the relative error ``||graph - float|| / ||float||`` and the cosine similarity."""

    name: str
    samples: int
    max_rel_error: float
    mean_rel_error: float
    min_cosine: float
    tolerance: spec.BranchTolerance

    @property
    def passed(self) -> bool:  # NaN fails both comparisons
        return self.max_rel_error <= self.tolerance.max_rel_error and self.min_cosine >= self.tolerance.min_cosine

    def describe(self) -> str:
        return (f"relative error max {self.max_rel_error:.3g} (allowed {self.tolerance.max_rel_error:g}), "
                f"mean {self.mean_rel_error:.3g}; cosine min {self.min_cosine:.6f} "
                f"(required {self.tolerance.min_cosine:g}); {self.samples} samples")

    def to_dict(self) -> dict:
        return {"samples": self.samples, "max_rel_error": self.max_rel_error, "mean_rel_error": self.mean_rel_error,
                "min_cosine": self.min_cosine, "max_rel_error_allowed": self.tolerance.max_rel_error,
                "min_cosine_required": self.tolerance.min_cosine, "passed": self.passed}


def compare_branches(reference: list[dict[str, np.ndarray]], candidate: list[dict[str, np.ndarray]],
                     precision: str) -> list[BranchError]:
    """:class:`BranchError` of every branch in ``reference`` (float model) against ``candidate``
    (the graph), per sample, with the tolerances of ``plop_runtime.spec.BRANCHES`` for ``precision``."""
    errors = []
    for name in reference[0] if reference else ():
        rel, cos = [], []
        for ref, got in zip(reference, candidate):
            a = ref[name].astype(np.float64).ravel()
            b = got[name].astype(np.float64).ravel()
            if a.shape != b.shape or not np.isfinite(b).all():
                rel.append(np.inf)
                cos.append(-1.0)
                continue
            na, nb = np.linalg.norm(a), np.linalg.norm(b)
            rel.append(float(np.linalg.norm(b - a) / max(na, 1e-12)) if na or nb else 0.0)
            cos.append(float(a @ b / (na * nb)) if na and nb else float(na == nb))
        errors.append(BranchError(name=name, samples=len(rel), max_rel_error=float(np.max(rel)),
                                  mean_rel_error=float(np.mean(rel)), min_cosine=float(np.min(cos)),
                                  tolerance=spec.branch_spec(name).tolerance[precision]))
    return errors


# Sensitivity: the graph responds to each input as the float model does --------------------------

def expected_paths(outputs: dict[str, np.ndarray], present: np.ndarray | None, config: PLOPConfig) -> np.ndarray:
    """Each agent's expected trajectory, the pi-weighted mean of its modes at the T future steps:
    (1 + neighbours present, T, 2) metres, the ego first, then the rows where ``present`` (N,)."""
    times = poly.time_grid(config.horizon, config.dt)
    paths = [np.einsum("k,kat->ta", outputs["ego_pi"][0], poly.evaluate(outputs["ego_coef"][0], times))[None]]
    if "nbr_coef" in outputs and present is not None and present.any():
        n = min(len(present), outputs["nbr_coef"].shape[1])
        rows = np.flatnonzero(present[:n])
        means = poly.evaluate(outputs["nbr_coef"][0, rows], times)  # (n, K, 2, T)
        paths.append(np.einsum("nk,nkat->nta", outputs["nbr_pi"][0, rows], means))
    return np.concatenate(paths).astype(np.float64)


@dataclass
class SensitivityResult:
    """One ablation's effect on the float model and on the graph (see ``spec.SensitivityTolerance``)."""

    ablation: str
    samples: int
    response_float: float  # RMS change of the expected trajectories, metres
    response_graph: float
    rel_error: float  # ||d_graph - d_float|| / ||d_float||
    tolerance: spec.SensitivityTolerance

    @property
    def checked(self) -> bool:
        return self.response_float >= self.tolerance.min_response

    @property
    def passed(self) -> bool:
        return not self.checked or self.rel_error <= self.tolerance.max_rel_error

    def describe(self) -> str:
        if not self.checked:
            return (f"the float model does not respond (RMS {self.response_float:.3g} m < "
                    f"{self.tolerance.min_response:g} m; the graph: {self.response_graph:.3g} m): not checked")
        return (f"response {self.response_graph:.3g} m against the float model's {self.response_float:.3g} m, "
                f"relative error {self.rel_error:.3g} (allowed {self.tolerance.max_rel_error:g}); "
                f"{self.samples} samples")

    def to_dict(self) -> dict:
        return {"samples": self.samples, "response_float_m": self.response_float,
                "response_graph_m": self.response_graph, "rel_error": self.rel_error,
                "min_response_m": self.tolerance.min_response, "max_rel_error": self.tolerance.max_rel_error,
                "checked": self.checked, "passed": self.passed, "ablation": spec.ABLATIONS[self.ablation].doc}


def sensitivity(name: str, feeds: list[dict[str, np.ndarray]], float_base: list[dict], float_ablated: list[dict],
                graph_base: list[dict], graph_ablated: list[dict], config: PLOPConfig,
                precision: str) -> SensitivityResult:
    """How the graph's expected trajectories respond to ablation ``name`` against the float model's.

    Agents: the ego and the neighbours present both before and after the ablation (a neighbour the
    ablation removes has no trajectory to compare)."""
    d_float, d_graph = [], []
    for f, fb, fa, gb, ga in zip(feeds, float_base, float_ablated, graph_base, graph_ablated):
        present = None
        if "nbr_mask" in f:
            present = (f["nbr_mask"][0] > 0.5) & (spec.ablate(f, name)["nbr_mask"][0] > 0.5)
        d_float.append(expected_paths(fa, present, config) - expected_paths(fb, present, config))
        d_graph.append(expected_paths(ga, present, config) - expected_paths(gb, present, config))
    df, dg = np.concatenate(d_float), np.concatenate(d_graph)
    norm = float(np.linalg.norm(df))
    rel = float(np.linalg.norm(dg - df) / norm) if norm else (0.0 if not np.linalg.norm(dg) else float("inf"))
    if not np.isfinite(dg).all():
        rel = float("inf")
    rms = lambda d: float(np.sqrt(np.mean(np.sum(d * d, axis=-1))))  # noqa: E731 - metres per agent-step
    return SensitivityResult(ablation=name, samples=len(feeds), response_float=rms(df), response_graph=rms(dg),
                             rel_error=rel, tolerance=spec.SENSITIVITY[precision])


# The verifier: every check, on every engine --------------------------------------------------------

@dataclass(frozen=True)
class Check:
    """One verdict: which check, on what (an output, a branch, an ablation), on which engine."""

    check: str
    item: str
    engine: str
    passed: bool
    detail: str

    def to_dict(self) -> dict:
        return {"check": self.check, "item": self.item, "engine": self.engine, "passed": self.passed,
                "detail": self.detail}


@dataclass
class VerifyReport:
    """Every check of a graph against its float source (:func:`verify_graph`), per engine.

    ``engines[e]`` holds the full figures per check (the manifest's form: parity, accuracy,
    accuracy_test, branches, sensitivity), ``checks`` one verdict per item, ``skipped`` why a
    check did not run, ``layers`` the per-layer INT8 report when asked for.
    """

    precision: str
    checks: list[Check] = field(default_factory=list)
    engines: dict[str, dict] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    layers: object | None = None  # plop_export.layers.LayerReport
    accuracy: dict[str, AccuracyReport] = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    def failures(self) -> list[Check]:
        return [c for c in self.checks if not c.passed]

    def to_dict(self) -> dict:
        return {"precision": self.precision, "passed": self.passed, "checks": [c.to_dict() for c in self.checks],
                "engines": self.engines, "skipped": self.skipped, "timings_s": self.timings_s,
                **({"layers": self.layers.to_dict()} if self.layers is not None else {})}

    def engine_verdicts(self, report_only: tuple[str, ...] = ()) -> dict[str, dict]:
        """plop.json's ``engines`` (:mod:`plop_runtime.verdicts`): per engine verified, allowed or not, and on
        which ISA class and CPU, with the failures (checks in ``report_only`` do not count)."""
        from plop_runtime.cpu import cpu_model, engine_isa

        skip = {_CHECK_OF.get(c, c) for c in report_only}
        out: dict[str, dict] = {}
        for engine in self.engines:
            failures = [c for c in self.checks if c.engine == engine and not c.passed and c.check not in skip]
            named = [f"{c.check} {c.item}: {c.detail}"[:300] for c in failures]
            isa = engine_isa(engine)
            out[engine] = {"allowed": not failures,
                           "verified_on": {isa: {"cpu": cpu_model(), "passed": not failures, "failures": named[:20]}}}
            if failures:
                out[engine]["reason"] = f"on {isa}: " + "; ".join(named)[:1000]
        return out

    def table(self) -> str:
        """Every check as a row (check, item, engine, verdict, figures), then the failures named."""
        rows = [("check", "item", "engine", "result", "figures")]
        for c in self.checks:
            rows.append((c.check, c.item, c.engine, "ok" if c.passed else "FAIL", c.detail))
        text = f"verification ({self.precision})\n" + _format_table(rows)
        for check, why in self.skipped.items():
            text += f"\n{check}: skipped ({why})"
        failures = self.failures()
        if failures:
            text += f"\nFAILED ({len(failures)} check(s)):\n" + "\n".join(
                f"  - {c.check} {c.item} on {c.engine}: {c.detail}" for c in failures)
        return text

    def raise_if_failed(self, *, recipe: str | None = None, calib_method: str | None = None,
                        report_only: tuple[str, ...] = ()) -> None:
        """AccuracyGateError when the accuracy gate fails (its figures and what to try, then any other
        failure), else VerificationError naming every failed check; nothing when all pass. Checks in
        ``report_only`` (names of :data:`CHECKS`) never raise."""
        skip = {_CHECK_OF.get(c, c) for c in report_only}
        failures = [c for c in self.failures() if c.check not in skip]
        if not failures:
            return
        others = [c for c in failures if c.check != "accuracy"]
        lines = "; ".join(f"{c.check} {c.item} on {c.engine}: {c.detail}" for c in others)
        failed = [self.accuracy[c.engine] for c in failures if c.check == "accuracy"]
        if failed:
            try:
                failed[0].gate(precision=self.precision, recipe=recipe, calib_method=calib_method)
            except AccuracyGateError as exc:
                if others:
                    raise AccuracyGateError(f"{exc}. Also failed: {lines}") from None
                raise
        raise VerificationError(f"the {self.precision} graph fails {len(others)} check(s) beyond accuracy: {lines}; "
                                "a branch that departs from the float model, or a response that does not follow "
                                "its, points at the layers to keep in float (plop-verify --layers) or a broken graph")


_CHECK_OF = {"branches": "branch"}  # CHECKS name -> the Check.check its verdicts carry


def _ablation_feeds(feeds: list[dict[str, np.ndarray]], names: tuple[str, ...]) -> dict[str, list[dict]]:
    return {name: [spec.ablate(f, name) for f in feeds] for name in names}


def verify_graph(model, pruned: PrunedModel, bundle: Bundle, samples: SampleSource | None, *, split: str | None,
                 config: VerifyConfig | None = None, engines: tuple[str, ...] = ("onnxruntime",),
                 checks: tuple[str, ...] = CHECKS, test_samples: SampleSource | None = None, threads: int = 2,
                 progress: bool = False) -> VerifyReport:
    """Check ``bundle``'s graph against its float source on each engine in ``engines``.

    model: the float PLOP (its branch codes are read with hooks); pruned: the same pruned to the
    bundle's outputs (the reference outputs). samples: held-out samples (their ``split``) for the
    accuracy gate, the branch codes and the ablations; without them only output parity runs (on
    the shape cases). checks: any of :data:`CHECKS`, in that order:

    - parity: every output against the torch graph (``compare``; FP32 gated by the spec's
      tolerances, INT8 measured, non-finite values fail either way);
    - accuracy: minADE / confADE loss and top-mode agreement (:class:`AccuracyReport`), and the
      ``test_samples`` split scored and only reported;
    - branches: each fusion input the graph computes (``spec.branches_for``) against the float
      model's on ``config.branch_samples`` samples, through a verification-only copy of the graph
      with the codes as outputs (:mod:`plop_export.probe`), tolerances from ``spec.BRANCHES``;
    - sensitivity: each ablation the graph's inputs allow (``spec.ablations_for``): where the float
      model's trajectories respond, the graph's must respond the same way (``spec.SENSITIVITY``).

    Returns the report; nothing raises for a failed check (:meth:`VerifyReport.raise_if_failed`).
    """
    config = config or VerifyConfig()
    unknown = [c for c in checks if c not in CHECKS]
    if unknown:
        raise ExportError(f"unknown checks {unknown}; choose from {list(CHECKS)}")
    precision = bundle.precision
    report = VerifyReport(precision=precision)
    if samples is None or not len(samples):
        for c in checks:
            if c != "parity":
                report.skipped[c] = "no held-out samples (--data DIR with a val or test split)"
        checks = tuple(c for c in checks if c == "parity")
    timer = _Timer(report)
    names = {b.name for b in spec.branches_for(bundle.output_names)}
    ablations = tuple(a.name for a in spec.ablations_for(bundle.input_names))

    # The float side, once for every engine.
    reference = TorchRunner(pruned, mode="eager", threads=max(1, torch.get_num_threads()), name="torch")
    ref: dict[str, object] = {}
    with timer("torch reference"), reference:
        if "parity" in checks:
            feeds, cases = parity_feeds(pruned, samples, count=config.parity_samples)
            ref["parity"] = (feeds, cases, run_all(reference, feeds))
        if "accuracy" in checks:
            feeds, truths = accuracy_feeds(samples, config.eval_samples, split)
            ref["accuracy"] = (feeds, truths, run_all(reference, feeds, progress=progress, desc=f"accuracy ({split}, torch)"))
            if test_samples is not None and len(test_samples):
                feeds, truths = accuracy_feeds(test_samples, config.eval_samples, "test")
                ref["accuracy_test"] = (feeds, truths, run_all(reference, feeds, progress=progress,
                                                               desc="accuracy (test, torch)"))
        if "branches" in checks or "sensitivity" in checks:
            count = min(len(samples), config.branch_samples)
            feeds = [_ensure_neighbours(samples.model_inputs(i)) for i in range(count)]
            ref["feeds"] = feeds
            if "sensitivity" in checks:
                ablated = _ablation_feeds(feeds, ablations)
                ref["sensitivity"] = (run_all(reference, feeds), {a: run_all(reference, fs) for a, fs in ablated.items()},
                                      ablated)
    if "branches" in checks:
        with timer("torch branch codes"):
            ref["branches"] = torch_codes(model.eval(), ref["feeds"], [b for b in spec.BRANCH_NAMES if b in names])
        probe, probe_outputs = probe_bundle(bundle)

    for engine in engines:
        section = report.engines.setdefault(engine, {})
        with timer(f"{engine}"), open_runner(engine, bundle, threads) as runner:
            found = runner.self_check
            if found is not None and found.checked:  # a bundle with references: this CPU's figure against them
                section["self_check"] = found.to_dict()
                worst = max(found.figures, key=lambda k: found.figures[k] / max(found.tolerance.get(k, 1e-12), 1e-12))
                report.checks.append(Check("self-check", f"references on {found.isa}", engine, found.passed,
                                           found.reason if not found.passed else
                                           f"worst {worst} {found.figures[worst]:.3g} (tolerance "
                                           f"{found.tolerance.get(worst, 0):.3g})"))
            if "parity" in checks:
                feeds, cases, torch_out = ref["parity"]
                parity = compare(torch_out, run_all(runner, feeds), pruned.outputs, precision=precision, cases=cases)
                parity.engine = engine
                section["parity"] = parity.to_dict()
                worst = max(parity.outputs, key=lambda o: o.max_rel, default=None)
                detail = "; ".join(parity.failures) if parity.failures else (
                    f"{len(parity.outputs)} outputs, {parity.feeds} feeds"
                    + (f"; worst {worst.name} max abs {worst.max_abs:.2e}" if worst else "")
                    + ("" if precision == "fp32" else " (INT8: measured, the accuracy gate judges)"))
                report.checks.append(Check("parity", "outputs", engine, parity.passed, detail))
            if "accuracy" in checks:
                feeds, truths, torch_out = ref["accuracy"]
                accuracy = accuracy_report(torch_out, run_all(runner, feeds, progress=progress,
                                                              desc=f"accuracy ({split}, {engine})"),
                                           truths, pruned.config, split=split,
                                           max_accuracy_loss=config.max_accuracy_loss,
                                           min_top_mode_agreement=config.min_top_mode_agreement)
                section["accuracy"] = {**accuracy.to_dict(), "metrics": METRICS_NOTE}
                report.accuracy[engine] = accuracy
                failures = accuracy.failures()
                detail = "; ".join(failures) if failures else ", ".join(
                    f"{m} {100 * accuracy.loss(m):+.2f} %" for m in accuracy.gated)
                report.checks.append(Check("accuracy", split, engine, not failures, detail))
                if "accuracy_test" in ref:
                    feeds, truths, torch_out = ref["accuracy_test"]
                    reported = accuracy_report(torch_out, run_all(runner, feeds), truths, pruned.config, split="test",
                                               max_accuracy_loss=config.max_accuracy_loss,
                                               min_top_mode_agreement=config.min_top_mode_agreement)
                    section["accuracy_test"] = {**reported.to_dict(), "gated": False}
            if "sensitivity" in checks:
                float_base, float_ablated, ablated = ref["sensitivity"]
                graph_base = run_all(runner, ref["feeds"])
                section["sensitivity"] = {}
                for name in ablations:
                    result = sensitivity(name, ref["feeds"], float_base, float_ablated[name], graph_base,
                                         run_all(runner, ablated[name]), pruned.config, precision)
                    section["sensitivity"][name] = result.to_dict()
                    report.checks.append(Check("sensitivity", name, engine, result.passed, result.describe()))
        if "branches" in checks:
            with timer(f"{engine} branch codes"), open_runner(engine, probe, threads) as runner:
                got = [{b: out[probe_outputs[b]] for b in names} for out in run_all(runner, ref["feeds"])]
            section["branches"] = {}
            for err in compare_branches(ref["branches"], got, precision):
                section["branches"][err.name] = err.to_dict()
                report.checks.append(Check("branch", err.name, engine, err.passed, err.describe()))
    order = {"self-check": -1, "parity": 0, "accuracy": 1, "branch": 2, "sensitivity": 3}
    items = {**{("branch", n): i for i, n in enumerate(spec.BRANCH_NAMES)},
             **{("sensitivity", n): i for i, n in enumerate(spec.ABLATIONS)}}
    report.checks.sort(key=lambda c: (engines.index(c.engine), order[c.check], items.get((c.check, c.item), 0)))
    return report


class _Timer:
    """Logs and records each part of :func:`verify_graph` with its wall time."""

    def __init__(self, report: VerifyReport) -> None:
        self.report = report

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        yield
        self.report.timings_s[name] = round(time.perf_counter() - start, 3)
        log.info("verify: %s in %.1f s", name, self.report.timings_s[name])


# plop-verify: the checks again, on a bundle that exists ------------------------------------------

def check_source(manifest: dict, source: dict, model) -> None:
    """SourceMismatchError unless the checkpoint loaded (``source``, its manifest entry form, and
    ``model``) is the one the bundle's manifest names."""
    from plop_runtime.errors import SourceMismatchError

    named = manifest.get("source_checkpoint") or {}
    if named.get("sha256"):
        if named["sha256"] != source.get("sha256"):
            raise SourceMismatchError(
                f"the bundle was exported from checkpoint {named.get('name')!r} (sha256 {named['sha256'][:16]}...), "
                f"but {source.get('name')!r} is another file (sha256 {str(source.get('sha256'))[:16]}...); "
                "pass the bundle's source checkpoint with --checkpoint")
    elif named.get("state_dict_sha256"):
        from .pipeline import load_source

        _, entry = load_source(model)
        if entry["state_dict_sha256"] != named["state_dict_sha256"]:
            raise SourceMismatchError(
                f"the bundle was exported from an in-memory model (weights sha256 {named['state_dict_sha256'][:16]}...), "
                f"and {source.get('name')!r} holds other weights (sha256 {entry['state_dict_sha256'][:16]}...); "
                "pass the checkpoint of the model the bundle was exported from")
    else:
        raise SourceMismatchError("the bundle's manifest names no source checkpoint (no sha256); it cannot be "
                                  "verified against a checkpoint: re-export it with plop-export")


def verify_config_of(manifest: dict) -> VerifyConfig:
    """The checks' settings the bundle was exported with (``export_config.verify``), else the defaults."""
    saved = (manifest.get("export_config") or {}).get("verify")
    if not saved:
        return VerifyConfig()
    known = {f for f in VerifyConfig.__dataclass_fields__}
    return VerifyConfig(**{k: v for k, v in saved.items() if k in known})


def verify_bundle(bundle: str | Path, checkpoint: str | Path, data: str | Path, *, split: str = "val",
                  engines: tuple[str, ...] | list[str] = ("onnxruntime",), layers: bool = False,
                  config: VerifyConfig | None = None, eval_samples: int | None = None,
                  branch_samples: int | None = None, calib_split: str = "train", threads: int = 2,
                  trusted_keys=None, progress: bool = False) -> VerifyReport:
    """``plop-verify``: the export's checks (:func:`verify_graph`) again on the bundle folder
    ``bundle``, against its source ``checkpoint``, on ``data``'s ``split``, on each of ``engines``.

    The bundle is loaded and verified as the runtime loads it (hashes; signature with
    ``trusted_keys``). config: the checks' settings (default: those the bundle was exported with,
    ``export_config.verify`` in its manifest); eval_samples / branch_samples override two of them.
    layers: also the per-layer INT8 error report
    (:func:`plop_export.layers.layer_report`, on ``calib_split`` samples; INT8 static QDQ only).
    Raises SourceMismatchError when the checkpoint is not the bundle's source, DataError, BundleError.
    """
    from plop_runtime.bundle import load_bundle

    from .pipeline import load_source, open_samples
    from .prune import prune

    loaded = load_bundle(bundle, trusted_keys=trusted_keys)
    model, source = load_source(checkpoint)
    check_source(loaded.manifest, source, model)
    if model.config != loaded.config:
        from plop_runtime.errors import SourceMismatchError

        raise SourceMismatchError(f"checkpoint {checkpoint} has config {model.config.name!r}, the bundle "
                                  f"{loaded.config.name!r}; pass the bundle's source checkpoint")
    config = config or verify_config_of(loaded.manifest)
    if eval_samples is not None:
        config = dataclasses.replace(config, eval_samples=eval_samples)
    if branch_samples is not None:
        config = dataclasses.replace(config, branch_samples=branch_samples)
    pruned = prune(model, keep=loaded.output_names, measure=False)
    samples, split = open_samples(data, split, model.config)
    log.info("verifying %s (%s %s) against %s on the %s split of %s, engines %s", bundle, loaded.variant,
             loaded.precision, source["name"], split, data, ", ".join(engines))
    report = verify_graph(model, pruned, loaded, samples, split=split, config=config, engines=tuple(engines),
                          threads=threads, progress=progress)
    if layers:
        from .layers import layer_report

        calib, _ = open_samples(data, calib_split, model.config)
        start = time.perf_counter()
        report.layers = layer_report(loaded, pruned, calib, samples=config.layer_samples,
                                     export_config=loaded.manifest.get("export_config") or {}, threads=threads)
        report.timings_s["layers"] = round(time.perf_counter() - start, 3)
    return report


# What the engines run on the exporting machine (issue 23) ------------------------------------------

KERNEL_ENGINES = ("onnxruntime", "openvino")
_KERNEL_FIELDS = ("isa", "conv_layers", "conv_integer", "conv_primitives", "intended", "warning")


def observe_kernels(model_path: str | Path, manifest: dict, feeds: dict[str, np.ndarray], threads: int = 2,
                    engines: tuple[str, ...] = KERNEL_ENGINES) -> dict:
    """The convolution kernels each installed engine runs for the graph at ``model_path`` on this CPU, as
    the manifest's ``reports.kernels_observed`` records them: ``{isa: {"cpu": model, engine: {isa,
    conv_layers, conv_integer, conv_primitives, intended, warning} or {"skipped": why}}}``, keyed by the
    ISA class (:func:`plop_runtime.tools.sysinfo.cpu_isa`) because what runs depends on it; a bundle exported on
    another CPU kind records that kind. Each engine's runner reports its own kernels (the runtime's
    ``Runner.kernel_report``), on an in-memory bundle of the graph and ``manifest`` (no hash yet)."""
    from plop_runtime.engines import create_runner
    from plop_runtime.errors import PlopError
    from plop_runtime.tools.sysinfo import cpu_info, cpu_isa

    bundle = graph_bundle(model_path, manifest=manifest)
    feed = {name: feeds[name] for name in bundle.input_names}
    observed: dict = {"cpu": cpu_info()["model"]}
    for engine in engines:
        try:
            with create_runner(engine, bundle, threads=threads, self_check="off", verified_only=False) as runner:
                report = runner.kernel_report(feed)
        except PlopError as exc:  # not installed, or the engine cannot take the graph: say so, do not fail
            observed[engine] = {"skipped": str(exc)[:300]}
            continue
        observed[engine] = {k: report.get(k) for k in _KERNEL_FIELDS} if report else {"skipped": "no kernel report"}
    return {cpu_isa(): observed}


def kernels_line(observed: dict) -> str:
    """One log line of :func:`observe_kernels`' record: per ISA and engine, integer / all convolutions and
    the main primitive."""
    parts = []
    for isa, engines in observed.items():
        for engine, rep in engines.items():
            if engine == "cpu":
                continue
            if "skipped" in rep:
                parts.append(f"{engine} on {isa}: skipped ({rep['skipped'][:80]})")
                continue
            main = next(iter(rep.get("conv_primitives") or {"-": 0}))
            parts.append(f"{engine} on {isa}: {rep['conv_integer']}/{rep['conv_layers']} convolutions integer ({main})")
    return "; ".join(parts)
