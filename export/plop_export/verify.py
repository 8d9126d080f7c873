"""Stage 4: check the exported graph against the pruned torch graph.

Parity: both run the same feeds through Polygraphy's ``Comparator.run`` (ONNX Runtime through
Polygraphy's ``OnnxrtRunner``, the torch graph through the project's one torch runner,
``torch_runner.TorchRunner``, wrapped by :func:`polygraphy_runner`), then the run
results are checked in order - output names, then shapes, then values per output against the
spec's tolerances (an element passes when ``|onnx - torch| <= atol + rtol * |torch|``) - and every
failure is reported, not just the first. FP32 must pass (:class:`ParityError` otherwise); INT8
reports its error distribution (max / mean / p99 absolute error per output).

Accuracy: minADE_K, minFDE_K, miss rate (2 m) and confADE (the top mode, the one the car follows)
of the ONNX model against the torch model on a held-out split; the relative loss on ego and
neighbour minADE and confADE is gated by ``max_accuracy_loss``, and the top-mode agreement (the
share of agents whose highest-pi mode is the same in both graphs) by ``min_top_mode_agreement``.
:class:`AccuracyGateError` names every failing figure, both values and what to try instead.

Feeds never carry a zero-size neighbour axis: ONNX Runtime aborts the process on N = 0.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Protocol

import numpy as np
import torch

from plop_runtime import spec
from plop_runtime.config import PLOPConfig
from plop_runtime.errors import AccuracyGateError, ExportError, ParityError

from .prune import PrunedModel, _format_table
from .torch_runner import TorchRunner

GATED_METRICS = ("ego_minADE", "nbr_minADE", "ego_confADE", "nbr_confADE")
AGREEMENT_METRICS = ("ego_top_mode_agreement", "nbr_top_mode_agreement")
MIN_TOP_MODE_AGREEMENT = 0.97  # an INT8 graph may change the top mode on at most 3 % of agents


@dataclass(frozen=True)
class VerifyConfig:
    """How a graph is checked against its source: feeds for output parity (real samples, then the
    shape cases), held-out samples for accuracy (None: the whole split), the relative minADE /
    confADE loss allowed (0.02 = 2 %) and the share of agents whose top mode must not change."""

    parity_samples: int = 4
    eval_samples: int | None = 200
    max_accuracy_loss: float = 0.02
    min_top_mode_agreement: float = MIN_TOP_MODE_AGREEMENT

    def __post_init__(self) -> None:
        if self.max_accuracy_loss < 0:
            raise ExportError(f"max_accuracy_loss must be >= 0, got {self.max_accuracy_loss}")
        if not 0.0 <= self.min_top_mode_agreement <= 1.0:
            raise ExportError(f"min_top_mode_agreement is a share in [0, 1], got {self.min_top_mode_agreement}")
        if self.parity_samples < 0:
            raise ExportError(f"parity_samples must be >= 0, got {self.parity_samples}")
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
        head = f"parity ({self.precision}, ONNX Runtime vs torch, {self.feeds} feeds: {', '.join(self.cases)})"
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
                       truths: list[dict[str, np.ndarray]]) -> dict[str, float]:
    """Share of agents whose highest-pi mode is the same in both graphs' outputs (batch 1 each).

    Ego: every sample; neighbours: the present ones (nbr_mask 1) with a known future step, the
    agents :func:`trajectory_metrics` scores.
    """
    same: dict[str, list[bool]] = {"ego": [], "nbr": []}
    for ref, cand, truth in zip(reference, candidate, truths):
        same["ego"].append(int(np.argmax(ref["ego_pi"][0])) == int(np.argmax(cand["ego_pi"][0])))
        if "nbr_pi" in ref and "nbr_pi" in cand:
            present = (np.asarray(truth["nbr_mask"]) > 0.5) & (np.asarray(truth["nbr_future_mask"]) > 0.5).any(-1)
            n = min(ref["nbr_pi"].shape[1], len(present))
            for j in np.flatnonzero(present[:n]):
                same["nbr"].append(int(np.argmax(ref["nbr_pi"][0, j])) == int(np.argmax(cand["nbr_pi"][0, j])))
    return {f"{who}_top_mode_agreement": float(np.mean(v)) for who, v in same.items() if v}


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
        out += [f"{m} is {100 * v:.1f} % (the top mode changed on {100 * (1 - v):.1f} % of agents), below the "
                f"required {100 * self.min_top_mode_agreement:g} %"
                for m, v in self.agreement.items() if v < self.min_top_mode_agreement]
        return out

    def to_dict(self) -> dict:
        return {"split": self.split, "samples": self.samples, "torch": self.torch, "onnx": self.onnx,
                "relative_loss": {m: self.loss(m) for m in self.gated}, "max_accuracy_loss": self.max_accuracy_loss,
                "top_mode_agreement": self.agreement, "min_top_mode_agreement": self.min_top_mode_agreement,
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


def evaluate_accuracy(pruned: PrunedModel, onnx_path: str | Path, samples: SampleSource, *, split: str,
                      max_samples: int | None = None, max_accuracy_loss: float = 0.02,
                      min_top_mode_agreement: float = MIN_TOP_MODE_AGREEMENT,
                      progress: bool = False) -> AccuracyReport:
    """Metrics of both graphs on ``samples`` (batch 1 each); the gate is applied by the caller."""
    from tqdm import tqdm

    count = len(samples) if max_samples is None else min(len(samples), max_samples)
    if count == 0:
        raise ExportError(f"the {split} split has no samples to evaluate accuracy on; pass --eval-data with a held-out split")
    indices = range(count)
    feeds = [_ensure_neighbours(samples.model_inputs(i)) for i in indices]
    truths = [samples[i] for i in indices]
    torch_out, onnx_out = [], []
    ref_runner, ort_runner = torch_reference(pruned), onnx_runner(onnx_path)
    from polygraphy.logger import G_LOGGER

    with G_LOGGER.verbosity(G_LOGGER.ERROR), ref_runner, ort_runner:
        for f in tqdm(feeds, desc=f"accuracy ({split})", disable=not progress, leave=False):
            f = {n: f[n] for n in pruned.inputs}
            torch_out.append(dict(ref_runner.infer(f)))
            onnx_out.append({k: np.array(v) for k, v in ort_runner.infer(f).items()})
    return AccuracyReport(split=split, samples=count, torch=trajectory_metrics(torch_out, truths, pruned.config),
                          onnx=trajectory_metrics(onnx_out, truths, pruned.config), max_accuracy_loss=max_accuracy_loss,
                          agreement=top_mode_agreement(torch_out, onnx_out, truths),
                          min_top_mode_agreement=min_top_mode_agreement)


METRICS_NOTE = ("plop_runtime.metrics.MetricAccumulator: minADE_K, minFDE_K, MR_K at 2 m with K = num_modes, confADE; "
                "top_mode_agreement: share of agents with the same highest-pi mode in both graphs")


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
    from plop_runtime.bundle import Bundle, _io_specs
    from plop_runtime.engines import create_runner
    from plop_runtime.errors import PlopError
    from plop_runtime.tools.sysinfo import cpu_info, cpu_isa

    config = PLOPConfig.from_dict(manifest["config"])
    data = Path(model_path).read_bytes()
    bundle = Bundle(path=Path(model_path).parent, manifest=manifest, config=config, model_bytes=data,
                    sha256="(not yet bundled)", variant=manifest["variant"], precision=manifest["precision"],
                    inputs=_io_specs(manifest, config, "inputs"), outputs=_io_specs(manifest, config, "outputs"))
    feed = {name: feeds[name] for name in bundle.input_names}
    observed: dict = {"cpu": cpu_info()["model"]}
    for engine in engines:
        try:
            with create_runner(engine, bundle, threads=threads) as runner:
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
