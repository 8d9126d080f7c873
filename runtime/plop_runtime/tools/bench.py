"""``plop-bench --fps``: how fast a bundle runs, end to end and engine only, on pinned cores.

Each case (bundle x engine) runs in a fresh process (spawned), so start-up time, first inference
and peak RSS belong to that case alone. The process is pinned to the given cores and the engine gets
the given thread count. Inputs are real frames (a dataset's drive log) or, without a dataset, a
procedural drive of realistic size (``replay.procedural_drive``), never zeros.

End to end = ``Predictor.step(frame)``: raw frame in (sweep rasterised, image resized, tracks
encoded), engine, and sampled, ranked trajectories out. Engine only = ``runner.infer(feeds)`` on
feeds prepared beforehand from the same frames (every 5th of the drive, so the neighbour counts
match). Timing is wall clock (``perf_counter``) after a warm-up; latencies are per tick.

Repeats: the measured time is split into ``repeats`` windows, end to end and engine only
alternating (e2e, engine, e2e, engine, ...), so both see the same machine load; FPS is reported
as the median of the windows with their spread (min .. max). An end-to-end median above the
engine-only median of the same case by more than the two spreads is flagged
(``e2e_above_engine``): it can only be load that changed between windows.

The timed end-to-end loop: the preloaded drive (``frames`` frames) is replayed in order; at its
end the predictor is reset (a new drive: history and tracks restart, a later timestamp is not
available) and re-primed untimed with the first ``bev_frames - 1`` frames, so every timed tick
has a full 20-frame BEV history, as in steady driving (a tick with a short history rasterises
fewer frames and would flatter the figure).

What ran (``kernels``): the per-layer kernels of the engine (:mod:`plop_runtime.tools.engine_kernels`), a
warning when an INT8 bundle runs float convolutions. Roofline: the graph's multiply-adds (counted
at export, manifest ``reports.prune.flops_after / 2``) over the engine-only p50, as a fraction of
this CPU's peak MAC rate for the precision that ran (:func:`peak_macs`).

``--vs-torch CKPT`` adds the same checkpoint in PyTorch eager FP32, torch.compile with BF16
autocast (dynamic neighbour axis, warmed until it stops recompiling, compile time reported apart)
and PT2E INT8 (X86 Inductor quantizer, then torch.compile), run through the same Predictor
(preprocessing and sampling included) so the ratio is like for like. That path imports torch and
the toolchain lazily; nothing else here does. A peer this machine cannot run (its build, compile,
warm-up or first inference fails with an ``EngineError``: oneDNN without a BF16 LSTM primitive on
an AVX2-only CPU, torchao not installed) is recorded as ``{"skipped": reason}`` and shown so in the
tables; the other peers and engines are measured as usual.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import resource
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import tick_loops
from ..bundle import MAX_MANIFEST_BYTES
from ..errors import BundleFileError, BundleNotFoundError, ConfigError, EngineError, PlopError
from ..files import read_regular
from .sysinfo import (cpu_clock_ghz, cpu_info, library_versions, load_average, measured_clock_ghz,
                      memory_total_gib)

TORCH_ENGINES = ("torch-eager", "torch-compile-bf16", "torch-pt2e-int8")
TORCH_PRECISIONS = {"torch-eager": "fp32", "torch-compile-bf16": "bf16-autocast", "torch-pt2e-int8": "int8-pt2e"}
# Multiply-accumulates per cycle per core by what ran (dense, both FMA ports where the core has two).
# AMX: a TDPBUSD tile op does 16x64 int8 MACs x 16 rows per 16 cycles = 1024/cycle (bf16: 512).
PEAK_MACS_PER_CYCLE = {
    "amx-int8": 1024, "amx-bf16": 512, "avx512-vnni-int8": 128, "avx512-bf16": 64, "avx512-fp32": 32,
    "avx2-vnni-int8": 64, "avx2-int8": 32, "avx2-fp32": 16,
}


@dataclass(frozen=True)
class BenchSettings:
    """What to measure. Durations in seconds; cores are CPU ids (None: leave the affinity alone)."""

    bundles: tuple[str, ...]
    engines: tuple[str, ...] = ("onnxruntime",)
    threads: int = 2
    cores: tuple[int, ...] | None = None
    data: str | None = None
    duration: float = 10.0
    warmup: float = 3.0
    end_to_end: bool = True
    engine_only: bool = True
    vs_torch: str | None = None
    torch_engines: tuple[str, ...] = ("torch-eager", "torch-compile-bf16")  # PT2E on request: minutes to compile
    frames: int = 200
    repeats: int = 3
    version: int = 2

    def __post_init__(self) -> None:
        if not self.bundles:
            raise ConfigError("plop-bench needs at least one bundle")
        if self.threads < 1:
            raise ConfigError(f"threads must be >= 1, got {self.threads}")
        if self.duration <= 0 or self.warmup < 0:
            raise ConfigError(f"duration must be > 0 and warmup >= 0, got {self.duration} / {self.warmup}")
        if self.repeats < 1:
            raise ConfigError(f"repeats must be >= 1, got {self.repeats}")
        bad_torch = [e for e in self.torch_engines if e not in TORCH_ENGINES]
        if bad_torch:
            raise ConfigError(f"unknown torch peers {bad_torch}; choose from {list(TORCH_ENGINES)}")
        if not (self.end_to_end or self.engine_only):
            raise ConfigError("nothing to measure: enable end-to-end or engine-only")
        for engine in self.engines:
            if engine in TORCH_ENGINES:
                raise ConfigError(f"{engine} is measured with --vs-torch CKPT, not --engine")
        if self.cores is not None and hasattr(os, "sched_getaffinity"):
            usable = os.sched_getaffinity(0)
            bad = [c for c in self.cores if c not in usable]
            if bad:
                raise ConfigError(f"cores {bad} are not usable by this process (usable: {sorted(usable)})")


def latency_stats(seconds: list[float] | np.ndarray) -> dict[str, float]:
    """Latency summary in milliseconds: mean, p50, p90, p99, max, and the count."""
    a = 1e3 * np.asarray(seconds, np.float64)
    if a.size == 0:
        return {"count": 0}
    return {"count": int(a.size), "mean_ms": float(a.mean()), "std_ms": float(a.std()),
            "p50_ms": float(np.percentile(a, 50)), "p90_ms": float(np.percentile(a, 90)),
            "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


def _timed_loop(fn, warmup: float, duration: float, on_record=None) -> tuple[list[float], float]:
    """Call fn() for `warmup` s unrecorded, then for `duration` s recorded; returns (per-call s, timed s).

    fn returns the seconds to record for that call (it times itself), so untimed work inside it
    (re-priming the predictor at the end of the drive) stays out of both the latencies and the FPS.
    on_record() is called after each recorded (not warm-up) call.
    """
    end = time.perf_counter() + warmup
    while time.perf_counter() < end:
        fn()
    times: list[float] = []
    stop = time.perf_counter() + duration
    while True:
        times.append(fn())
        if on_record is not None:
            on_record()
        if time.perf_counter() >= stop:
            break
    return times, float(sum(times))


def _windows(stats: list[dict[str, float]]) -> dict[str, Any]:
    """Median FPS of the repeat windows, their spread and every window's FPS."""
    fps = [w["fps"] for w in stats]
    return {"fps": float(np.median(fps)), "fps_min": float(min(fps)), "fps_max": float(max(fps)),
            "fps_windows": fps, "repeats": len(fps)}


def peak_macs(kind: str, cores: int, clock_ghz: float) -> float:
    """Peak multiply-accumulates per second of ``cores`` cores at ``clock_ghz`` for a kernel kind."""
    return PEAK_MACS_PER_CYCLE[kind] * cores * clock_ghz * 1e9


def kernel_kind(engine: str, kernels: dict[str, Any] | None, flags: list[str]) -> tuple[str, str]:
    """(peak-table key, how it was decided) for what the engine ran.

    From the reported convolution primitives where the engine reports them (OpenVINO: oneDNN
    names such as ``brgconv_avx512_amx_I8``; ONNX Runtime: integer ops run MLAS U8S8 on VNNI), else
    from the torch peer's precision and the best ISA of this CPU (an assumption, said so).
    """
    has = set(flags)
    simd = "avx512" if "avx512f" in has else "avx2"
    int8 = "amx-int8" if "amx_int8" in has else (f"{simd}-vnni-int8" if ("avx512_vnni" in has or "avx_vnni" in has)
                                                 else "avx2-int8")
    if kernels and kernels.get("conv_primitives"):
        prim = next(iter(kernels["conv_primitives"])).lower()
        if engine == "onnxruntime":
            if kernels.get("conv_integer"):
                kind = f"{simd}-vnni-int8" if ("avx512_vnni" in has or "avx_vnni" in has) else "avx2-int8"
                return kind, f"ONNX Runtime {prim} (MLAS U8S8, VNNI where present; no AMX)"
            return f"{simd}-fp32", f"ONNX Runtime {prim} (float)"
        isa = "avx512" if "avx512" in prim else "avx2"
        if "amx" in prim:
            return ("amx-bf16" if "bf16" in prim else "amx-int8"), prim
        if prim.endswith("_i8"):
            vnni = isa == "avx512" and "avx512_vnni" in has or isa == "avx2" and "avx_vnni" in has
            return (f"{isa}-vnni-int8" if vnni else "avx2-int8"), prim
        if prim.endswith("bf16"):
            return "avx512-bf16", prim
        return f"{isa}-fp32", prim
    precision = TORCH_PRECISIONS.get(engine)
    if precision == "int8-pt2e":
        return int8, "assumed: oneDNN int8 convolutions on the best ISA of this CPU"
    if precision == "bf16-autocast":
        return ("amx-bf16" if "amx_bf16" in has else "avx512-bf16" if "avx512_bf16" in has else f"{simd}-fp32",
                "assumed: oneDNN bf16 convolutions on the best ISA of this CPU")
    return f"{simd}-fp32", "assumed: FP32 FMA"


def _frames(settings: dict[str, Any]):
    from .replay import load_frames, procedural_drive

    if settings["data"]:
        return load_frames(settings["data"], count=settings["frames"]), f"drive log from {settings['data']}"
    return procedural_drive(settings["frames"]), "procedural drive (no --data given)"


def _make_predictor(bundle_path: str, engine: str, threads: int, checkpoint: str | None, calib_feeds=None):
    from ..bundle import load_bundle
    from ..engines import create_runner
    from ..predictor import Predictor

    bundle = load_bundle(bundle_path)
    if engine in TORCH_ENGINES:
        import importlib

        torch_runner = importlib.import_module("plop_export.torch_runner")  # toolchain: only for --vs-torch
        runner = torch_runner.torch_runner_for_bench(engine, bundle, checkpoint, threads, calib_feeds=calib_feeds)
    else:
        name, _, hint = engine.partition(":")
        options = {"precision_hint": hint} if hint else {}
        runner = create_runner(name, bundle, threads=threads, **options)
    return Predictor(bundle, runner), bundle


def _feeds_for(bundle, frames, every: int = 5, limit: int = 40) -> list[dict[str, np.ndarray]]:
    """Engine feeds for every ``every``-th frame of the drive (full history each), at most ``limit``."""
    from ..stream import InputBuilder

    builder = InputBuilder(bundle.config, with_neighbours=bundle.has_neighbours)
    feeds = []
    for k, frame in enumerate(frames):
        builder.push(frame)
        if k % every == every - 1 and len(feeds) < limit:
            inputs = builder.build().copy()  # build() reuses its buffers
            feeds.append({n: inputs.feeds[n] for n in bundle.input_names})
    return feeds


def _start(case: dict[str, Any], frames, calib_feeds):
    """(predictor, bundle, start-up s, first inference s) of one case; the predictor is closed if its
    first inference fails."""
    t0 = time.perf_counter()
    predictor, bundle = _make_predictor(case["bundle"], case["engine"], case["threads"], case.get("checkpoint"),
                                        calib_feeds)
    startup_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    try:
        predictor.step(frames[0])
    except BaseException:
        predictor.close()
        raise
    return predictor, bundle, startup_s, time.perf_counter() - t0


def _skipped(case: dict[str, Any], exc: EngineError) -> dict[str, Any]:
    """The record of a torch peer this machine cannot run: what it is and why (one line)."""
    return {"bundle": case["bundle"], "engine": case["engine"], "threads": case["threads"], "cores": case.get("cores"),
            "variant": _variant(case["bundle"]), "precision": TORCH_PRECISIONS[case["engine"]],
            "skipped": " ".join(f"{type(exc).__name__}: {exc}".split())}


def measure_case(case: dict[str, Any]) -> dict[str, Any]:
    """Measure one bundle on one engine in this process (called in a fresh spawned process).

    A torch peer whose build, activation or first inference fails with an EngineError is returned as
    :func:`_skipped` (this machine cannot run it); every other failure is raised.
    """
    if case.get("cores") and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, set(case["cores"]))
    from ..bundle import load_bundle

    load_before = load_average()
    frames, source = _frames(case)
    engine = case["engine"]
    calib = None
    if engine == "torch-pt2e-int8":
        calib = _feeds_for(load_bundle(case["bundle"]), frames, every=max(1, len(frames) // 8), limit=8)
    try:
        predictor, bundle, startup_s, first_s = _start(case, frames, calib)
    except EngineError as exc:
        if engine not in TORCH_ENGINES:
            raise
        return _skipped(case, exc)
    settings = predictor.runner.describe()
    choice = getattr(predictor.runner, "engine_choice", None)
    result: dict[str, Any] = {
        "bundle": case["bundle"], "engine": engine, "threads": case["threads"], "cores": case.get("cores"),
        "variant": bundle.variant, "precision": TORCH_PRECISIONS.get(engine, bundle.precision),
        "image_size": list(bundle.config.image_size), "model": bundle.config.name,
        "model_bytes": len(bundle.model_bytes), "inputs_from": source, "startup_s": startup_s,
        "first_inference_s": first_s, "engine_settings": settings,
        "compile_s": (settings.get("compile") or {}).get("compile_s"),
        "quantization": (bundle.manifest.get("quantization") or {}) if engine not in TORCH_ENGINES else None,
    }
    if choice is not None:
        result["auto"] = choice.to_dict()
        result["engine_ran"] = choice.engine
    flops = (bundle.manifest.get("reports", {}).get("prune") or {}).get("flops_after")
    result["macs"] = flops / 2 if flops else None

    cfg = bundle.config
    state = {"k": 1}

    def tick() -> float:
        k = state["k"]
        if k >= len(frames):  # end of the drive: a new one starts, primed untimed (see the module docstring)
            predictor.reset()
            prime = min(cfg.bev_frames - 1, len(frames) - 1)
            for j in range(prime):
                predictor.step(frames[j])
            k = prime
        t0 = time.perf_counter()
        pred = predictor.step(frames[k])
        dt = time.perf_counter() - t0
        state["k"] = k + 1
        state["health"] = pred.health
        return dt

    def record_split() -> None:
        h = state["health"]
        split["preprocess_ms"].append(h.preprocess_ms)
        split["engine_ms"].append(h.engine_ms)
        split["postprocess_ms"].append(h.postprocess_ms)
        split["step_ms"].append(h.total_ms)

    split: dict[str, list[float]] = {"preprocess_ms": [], "engine_ms": [], "postprocess_ms": [], "step_ms": []}
    feeds = _feeds_for(bundle, frames) if case["engine_only"] else []
    runner = predictor.runner

    def engine_call() -> float:
        f = feeds[state.setdefault("e", 0) % len(feeds)]
        state["e"] += 1
        t0 = time.perf_counter()
        runner.infer(f, check=False)
        return time.perf_counter() - t0

    repeats = case.get("repeats", 1)
    window = case["duration"] / repeats
    e2e_times: list[float] = []
    eng_times: list[float] = []
    e2e_windows: list[dict[str, float]] = []
    eng_windows: list[dict[str, float]] = []
    for r in range(repeats):
        warm = case["warmup"] if r == 0 else min(0.5, case["warmup"])
        if case["end_to_end"]:
            times, elapsed = _timed_loop(tick, warm, window, record_split)
            e2e_times += times
            e2e_windows.append({"fps": len(times) / elapsed})
        if case["engine_only"]:
            times, elapsed = _timed_loop(engine_call, warm if not case["end_to_end"] else 0.2, window)
            eng_times += times
            eng_windows.append({"fps": len(times) / elapsed})

    if case["end_to_end"]:
        result["end_to_end"] = {**_windows(e2e_windows), **latency_stats(e2e_times),
                                **tick_parts(split, float(np.mean(e2e_times)) * 1e3)}
    if case["engine_only"]:
        result["engine_only"] = {**_windows(eng_windows), **latency_stats(eng_times)}
    if "end_to_end" in result and "engine_only" in result:
        e, g = result["end_to_end"], result["engine_only"]
        slack = (e["fps_max"] - e["fps_min"]) + (g["fps_max"] - g["fps_min"])
        result["e2e_above_engine"] = bool(e["fps"] > g["fps"] + slack)

    try:
        result["kernels"] = runner.kernel_report(feeds[0] if feeds else _feeds_for(bundle, frames, limit=1)[0])
    except PlopError as exc:
        result["kernels"] = {"error": str(exc)}
    predictor.close()
    # The clock the case's cores run at when all are busy, right after its windows (the roofline's clock).
    result["clock"] = measured_clock_ghz(case.get("cores") or None)
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    result["load_average"] = {"before": load_before, "after": load_average()}
    _add_roofline(result)
    return result


# Where a tick's time goes, in order; they add up to the mean tick (tick_parts).
TICK_PARTS = ("preprocess_ms", "engine_ms", "checks_ms", "postprocess_ms", "outside_ms")


def tick_parts(split: dict[str, list[float]], tick_ms: float) -> dict[str, float]:
    """Every millisecond of the mean tick ``tick_ms`` (timed around ``Predictor.step``), from the health
    reports' timestamps of the same ticks: preprocessing (frame in to feeds), the engine call inside the
    tick, the runner's checks of feeds and outputs around it, post-processing (decoding, ranking,
    sampling, output checks), and what lies outside ``step``'s own clock (the health report and the
    Prediction built, the call). The five add up to ``tick_ms``; each also as a share."""
    mean = {k: float(np.mean(v)) for k, v in split.items()}
    parts = {"preprocess_ms": mean["preprocess_ms"], "engine_ms": mean["engine_ms"],
             "checks_ms": mean["step_ms"] - mean["preprocess_ms"] - mean["engine_ms"] - mean["postprocess_ms"],
             "postprocess_ms": mean["postprocess_ms"], "outside_ms": tick_ms - mean["step_ms"]}
    return {**parts, "tick_ms": tick_ms, **{k.replace("_ms", "_share"): v / tick_ms for k, v in parts.items()}}


def _add_roofline(result: dict[str, Any]) -> None:
    """result["roofline"]: engine-only p50 against this CPU's peak for the kernels that ran."""
    cpu = cpu_info()
    clock, clock_source = cpu_clock_ghz()
    measured = result.get("clock")
    if measured:  # the real clock of the case's cores under load, else the nominal one (stated)
        clock, clock_source = measured["ghz"], "measured: " + measured["method"]
    kernels = result.get("kernels") if isinstance(result.get("kernels"), dict) else None
    engine = result.get("engine_ran", result["engine"])
    kind, basis = kernel_kind(engine, kernels if kernels and "error" not in kernels else None, cpu["flags"])
    cores = len(result["cores"]) if result.get("cores") else min(result["threads"], len(cpu["usable_cores"]))
    cores = min(cores, result["threads"])
    eng = result.get("engine_only") or {}
    entry: dict[str, Any] = {"kind": kind, "basis": basis, "clock_ghz": clock, "clock_source": clock_source,
                             "cores": cores, "peak_gmacs": peak_macs(kind, cores, clock) / 1e9}
    if result.get("macs") and eng.get("p50_ms"):
        achieved = result["macs"] / (eng["p50_ms"] / 1e3)
        entry.update(gmacs=achieved / 1e9, fraction=achieved / peak_macs(kind, cores, clock))
    result["roofline"] = entry


def _run_isolated(case: dict[str, Any]) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        try:
            return pool.apply(measure_case, (case,))
        except PlopError as exc:
            return {"bundle": case["bundle"], "engine": case["engine"], "error": f"{type(exc).__name__}: {exc}"}


def _variant(bundle: str | Path) -> str | None:
    """The bundle's variant, from its plop.json (read as the loader reads it, without loading the model)."""
    manifest = Path(bundle) / "plop.json"
    if not manifest.is_file():
        raise ConfigError(f"{bundle} is not a bundle folder (no plop.json); make one with plop-export")
    return json.loads(read_regular(manifest, "plop.json", BundleFileError, BundleNotFoundError,
                                   limit=MAX_MANIFEST_BYTES)).get("variant")


def run_bench(settings: BenchSettings, progress: bool = True) -> dict[str, Any]:
    """Run every case and return the report (machine, versions, settings, results, ratios)."""
    cases = []
    torch_variants: set[str] = set()  # the torch references run once per variant, not once per bundle
    for bundle in settings.bundles:
        engines = list(settings.engines)
        variant = _variant(bundle)
        if settings.vs_torch and variant not in torch_variants:
            torch_variants.add(variant)
            engines += list(settings.torch_engines)
        for engine in engines:
            cases.append({"bundle": str(bundle), "engine": engine, "threads": settings.threads,
                          "cores": list(settings.cores) if settings.cores else None, "data": settings.data,
                          "frames": settings.frames, "duration": settings.duration, "warmup": settings.warmup,
                          "end_to_end": settings.end_to_end, "engine_only": settings.engine_only,
                          "checkpoint": settings.vs_torch, "repeats": settings.repeats})
    results = []
    bar = None
    if progress:
        try:
            from tqdm import tqdm

            bar = tqdm(total=len(cases), desc="plop-bench", unit="case")
        except ImportError:
            bar = None
    for case in cases:
        if bar is not None:
            bar.set_postfix_str(f"{Path(case['bundle']).name} / {case['engine']}")
        results.append(_run_isolated(case))
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    _add_ratios(results)
    clock, clock_source = cpu_clock_ghz()
    return {"format": "plop-bench", "version": 2,
            "machine": {"cpu": cpu_info(), "memory_gib": memory_total_gib(), "clock_ghz": clock,
                        "clock_source": clock_source, "load_average_end": load_average(),
                        # the tick's loops (plop_runtime/tick_loops.py lists them): compiled (_tick.c) or NumPy
                        "tick_kernels": tick_loops.FORM},
            "versions": library_versions(), "settings": asdict(settings), "results": results,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def _add_ratios(results: list[dict[str, Any]]) -> None:
    """Each case's FPS over the torch references of the same variant (measured in this run)."""
    for mode in ("end_to_end", "engine_only"):
        refs = {(r["variant"], r["engine"]): r[mode]["fps"] for r in results
                if r.get("engine") in TORCH_ENGINES and mode in r}
        for r in results:
            if mode not in r:
                continue
            for ref in TORCH_ENGINES:
                fps = refs.get((r["variant"], ref))
                if fps:
                    r[mode][f"x_{ref.replace('-', '_')}"] = r[mode]["fps"] / fps


def _label(r: dict[str, Any]) -> str:
    """Variant and precision; an INT8 recipe other than the default (U8 asymmetric) is named."""
    label = f"{r.get('variant', '?')} {r.get('precision', '?')}"
    q = r.get("quantization") or {}
    act, sym = q.get("activation_type"), q.get("activation_symmetric")
    if r.get("precision") == "int8" and act and (act != "quint8" or sym):
        label += f" {'s8' if act == 'qint8' else 'u8'}-{'sym' if sym else 'asym'}"
    return label


def _engine_label(r: dict[str, Any]) -> str:
    return f"auto->{r['engine_ran']}" if r.get("engine_ran") else r["engine"]


def table_rows(report: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    head = ["bundle", "engine", "thr", "e2e FPS", "e2e spread", "e2e p50 / p90 / p99 ms", "engine FPS", "eng spread",
            "engine p50 / p90 / p99 ms", "tick ms = pre + engine + checks + post + other", "x eager", "x compile", "x pt2e", "kernel", "roofline",
            "clock GHz", "compile s", "1st ms", "RSS MB", "load", "notes"]
    from .engine_kernels import main_primitive

    rows = []
    for r in report["results"]:
        if "error" in r:
            rows.append([Path(r["bundle"]).name, r["engine"], "", "error: " + r["error"][:80]] + [""] * (len(head) - 4))
            continue
        if "skipped" in r:  # the reason in full, in the last column (notes), where its length widens no other
            rows.append([_label(r), r["engine"], str(r["threads"]), "skipped"] + ["-"] * (len(head) - 5)
                        + ["skipped: " + r["skipped"]])
            continue
        e2e, eng = r.get("end_to_end", {}), r.get("engine_only", {})
        f = lambda d, k, fmt="{:.1f}": fmt.format(d[k]) if d.get(k) is not None else "-"  # noqa: E731
        spread = lambda d: f"{d['fps_min']:.1f}-{d['fps_max']:.1f}" if "fps_min" in d else "-"  # noqa: E731
        k = r.get("kernels") if isinstance(r.get("kernels"), dict) else {}
        roof = r.get("roofline", {})
        notes = []
        if k.get("warning"):
            notes.append(f"WARNING float fall-back: {k['conv_layers'] - k['conv_integer']}/{k['conv_layers']} convs")
        if r.get("e2e_above_engine"):
            notes.append("e2e above engine: load changed between windows")
        if r.get("engine_settings", {}).get("compile", {}).get("stable") is False:
            notes.append("still recompiling after warm-up")
        load = r.get("load_average", {}).get("before")
        rows.append([_label(r), _engine_label(r), str(r["threads"]), f(e2e, "fps"), spread(e2e), _percentiles(e2e),
                     f(eng, "fps"), spread(eng), _percentiles(eng), _tick_text(e2e),
                     f(e2e or eng, "x_torch_eager", "{:.2f}"), f(e2e or eng, "x_torch_compile_bf16", "{:.2f}"),
                     f(e2e or eng, "x_torch_pt2e_int8", "{:.2f}"),
                     main_primitive(k) if k and "error" not in k else "-",
                     (f"{100 * roof['fraction']:.1f} % {roof['kind']}" if roof.get("fraction") is not None else "-"),
                     (f"{roof['clock_ghz']:.2f}" + ("" if roof.get("clock_source", "").startswith("measured") else " nominal")
                      if roof.get("clock_ghz") else "-"),
                     f(r, "compile_s"), f"{1e3 * r['first_inference_s']:.0f}", f"{r['peak_rss_mb']:.0f}",
                     f"{load[0]:.1f}" if load else "-", "; ".join(notes)])
    return head, rows


def _percentiles(d: dict[str, Any]) -> str:
    """p50 / p90 / p99 latency of one mode, ms ("-" where not measured)."""
    if d.get("p50_ms") is None:
        return "-"
    return " / ".join(f"{d[k]:.1f}" if d.get(k) is not None else "-" for k in ("p50_ms", "p90_ms", "p99_ms"))


# In the tick column: the checks and what lies outside step's clock together, from a report written
# before the tick's parts were split (it has pre, engine and post, and the mean tick).
UNSPLIT_NOTE = "[x] in the tick column: checks + other together (a report written before they were split)"


def _tick_text(e2e: dict[str, Any]) -> str:
    """The tick and its parts (:data:`TICK_PARTS`), e.g. "13.21 = 4.02 + 5.90 + 0.11 + 0.42 + 0.06"; for an
    older report, the mean tick with checks and other together in brackets (:data:`UNSPLIT_NOTE`)."""
    if e2e.get("tick_ms") is not None:
        return f"{e2e['tick_ms']:.2f} = " + " + ".join(f"{e2e[k]:.2f}" for k in TICK_PARTS)
    if all(e2e.get(k) is not None for k in ("mean_ms", "preprocess_ms", "engine_ms", "postprocess_ms")):
        rest = e2e["mean_ms"] - e2e["preprocess_ms"] - e2e["engine_ms"] - e2e["postprocess_ms"]
        return (f"{e2e['mean_ms']:.2f} = {e2e['preprocess_ms']:.2f} + {e2e['engine_ms']:.2f} + [{rest:.2f}] + "
                f"{e2e['postprocess_ms']:.2f}")
    return "-"


def isa_cap_note(cpu: dict[str, Any]) -> str | None:
    """The line every table carries when the run capped the ISA (plop-bench --max-isa), else None."""
    if not cpu.get("isa_cap"):
        return None
    return (f"ISA capped to {cpu['isa_cap']} (ONEDNN_MAX_CPU_ISA; CPU flags {', '.join(cpu.get('native_flags', []))}): "
            "OpenVINO's and torch's oneDNN kernels are those a CPU of that ISA runs, on this CPU's cores and clock; "
            "ONNX Runtime (MLAS) dispatches on the real CPU and is not capped")


def format_table(report: dict[str, Any]) -> str:
    head, rows = table_rows(report)
    widths = [max(len(str(c)) for c in col) for col in zip(head, *rows)]
    line = lambda cells: "  ".join(str(c).rjust(w) if i > 1 else str(c).ljust(w)  # noqa: E731
                                   for i, (c, w) in enumerate(zip(cells, widths)))
    cpu = report["machine"]["cpu"]
    s = report["settings"]
    out = [f"plop-bench on {cpu['model']} ({', '.join(cpu['flags']) or 'no AVX-512/AMX flags'}), "
           f"cores {s['cores'] or cpu['usable_cores']}, {s['threads']} threads, warm-up {s['warmup']} s, "
           f"{s['duration']} s per mode and case in {s.get('repeats', 1)} windows"]
    out += [note for note in (isa_cap_note(cpu),) if note]
    out += [line(head), line(["-" * w for w in widths])] + [line(r) for r in rows]
    for r in report["results"]:
        k = r.get("kernels") if isinstance(r.get("kernels"), dict) else {}
        if k.get("warning"):
            out.append(f"warning: {Path(r['bundle']).name} / {r['engine']}: {k['warning']}")
        if r.get("auto"):
            out.append(f"auto: {Path(r['bundle']).name}: picked {r['auto']['engine']}, {r['auto']['reason']}")
    return "\n".join(out)


def format_markdown(report: dict[str, Any]) -> str:
    head, rows = table_rows(report)
    cpu = report["machine"]["cpu"]
    m = report["machine"]
    lines = [f"Machine: {cpu['model']}, flags {', '.join(cpu['flags'])}, cores {report['settings']['cores'] or cpu['usable_cores']}, "
             f"{m['memory_gib']} GiB, clock {m.get('clock_ghz', '?')} GHz ({m.get('clock_source', '?')}); "
             f"tick loops {m.get('tick_kernels', 'numpy')}; versions: "
             + ", ".join(f"{k} {v}" for k, v in report["versions"].items()), "",
             *(f"{note}.\n" for note in (isa_cap_note(cpu),) if note),
             "| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    if any("[" in r[head.index("tick ms = pre + engine + checks + post + other")] for r in rows):
        lines += ["", UNSPLIT_NOTE + "."]
    return "\n".join(lines) + "\n"


def plot_fps(report: dict[str, Any], path: str | Path) -> Path:
    """Bar chart of FPS (end to end and engine only) by variant, precision and engine."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ConfigError("--plot needs matplotlib: pip install plop-runtime[plot]") from None
    ok = [r for r in report["results"] if "error" not in r and "skipped" not in r]
    labels = [f"{_label(r)}\n{r['engine']}" for r in ok]
    e2e = [r.get("end_to_end", {}).get("fps", 0.0) for r in ok]
    eng = [r.get("engine_only", {}).get("fps", 0.0) for r in ok]
    x = np.arange(len(ok))
    fig, ax = plt.subplots(figsize=(max(6, 1.3 * len(ok)), 4.5))
    ax.bar(x - 0.2, e2e, 0.4, label="end to end")
    ax.bar(x + 0.2, eng, 0.4, label="engine only")
    for xi, v in zip(x, e2e):
        ax.text(xi - 0.2, v, f"{v:.1f}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x, labels, fontsize=7)
    ax.set_ylabel("frames per second")
    cpu = report["machine"]["cpu"]
    ax.set_title(f"plop-bench, {report['settings']['threads']} threads on {cpu['model']}", fontsize=9)
    ax.axhline(10, color="grey", lw=0.8, ls="--")
    ax.text(len(ok) - 0.5, 10, "10 Hz", fontsize=7, color="grey", va="bottom", ha="right")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_outputs(report: dict[str, Any], json_out: str | None = None, markdown_out: str | None = None,
                  plot_out: str | None = None) -> None:
    if json_out:
        Path(json_out).write_text(json.dumps(report, indent=2) + "\n")
    if markdown_out:
        Path(markdown_out).write_text(format_markdown(report))
    if plot_out:
        plot_fps(report, plot_out)
