"""``plop-bench --fps``: how fast a bundle runs, end to end and engine only, on pinned cores.

Each case (bundle x engine) runs in a fresh process (spawned), so start-up time, first inference
and peak RSS belong to that case alone. The process is pinned to the given cores and the engine gets
the given thread count. Inputs are real frames (a dataset's drive log) or, without a dataset, a
procedural drive of realistic size (``replay.procedural_drive``), never zeros.

End to end = ``Predictor.step(frame)``: raw frame in (sweep rasterised, image resized, tracks
encoded), engine, and sampled, ranked trajectories out. Engine only = ``runner.infer(feeds)`` on
feeds prepared beforehand. Timing is wall clock (``perf_counter``) after a warm-up, for a fixed
duration; latencies are per tick.

``--vs-torch CKPT`` adds the same checkpoint in PyTorch eager FP32 and torch.compile with BF16
autocast, run through the same Predictor (preprocessing and sampling included) so the ratio is like
for like. That path imports torch and the toolchain lazily; nothing else here does.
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

from .errors import ConfigError, PlopError
from .sysinfo import cpu_info, library_versions, memory_total_gib

TORCH_ENGINES = ("torch-eager", "torch-compile-bf16")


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
    frames: int = 200
    version: int = 1

    def __post_init__(self) -> None:
        if not self.bundles:
            raise ConfigError("plop-bench needs at least one bundle")
        if self.threads < 1:
            raise ConfigError(f"threads must be >= 1, got {self.threads}")
        if self.duration <= 0 or self.warmup < 0:
            raise ConfigError(f"duration must be > 0 and warmup >= 0, got {self.duration} / {self.warmup}")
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


def _timed_loop(fn, warmup: float, duration: float) -> tuple[list[float], float]:
    """Call fn(i) for `warmup` s unrecorded, then for `duration` s recorded; returns (per-call s, elapsed s)."""
    i = 0
    end = time.perf_counter() + warmup
    while time.perf_counter() < end:
        fn(i)
        i += 1
    times: list[float] = []
    start = time.perf_counter()
    stop = start + duration
    while True:
        t0 = time.perf_counter()
        fn(i)
        t1 = time.perf_counter()
        times.append(t1 - t0)
        i += 1
        if t1 >= stop:
            break
    return times, time.perf_counter() - start


def _frames(settings: dict[str, Any]):
    from .replay import load_frames, procedural_drive

    if settings["data"]:
        return load_frames(settings["data"], count=settings["frames"]), f"drive log from {settings['data']}"
    return procedural_drive(settings["frames"]), "procedural drive (no --data given)"


def _make_predictor(bundle_path: str, engine: str, threads: int, checkpoint: str | None):
    from .bundle import load_bundle
    from .engines import create_runner
    from .predictor import Predictor

    bundle = load_bundle(bundle_path)
    if engine in TORCH_ENGINES:
        import importlib

        torch_runner = importlib.import_module("plop_export.torch_runner")  # toolchain: only for --vs-torch
        runner = torch_runner.TorchRunner(bundle, checkpoint, threads=threads, compile_bf16=(engine != "torch-eager"))
    else:
        name, _, hint = engine.partition(":")
        options = {"precision_hint": hint} if hint else {}
        runner = create_runner(name, bundle, threads=threads, **options)
    return Predictor(bundle, runner), bundle


def measure_case(case: dict[str, Any]) -> dict[str, Any]:
    """Measure one bundle on one engine in this process (called in a fresh spawned process)."""
    if case.get("cores") and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, set(case["cores"]))
    from .stream import InputBuilder

    frames, source = _frames(case)
    t0 = time.perf_counter()
    predictor, bundle = _make_predictor(case["bundle"], case["engine"], case["threads"], case.get("checkpoint"))
    startup_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    predictor.step(frames[0])
    first_s = time.perf_counter() - t0
    result: dict[str, Any] = {
        "bundle": case["bundle"], "engine": case["engine"], "threads": case["threads"], "cores": case.get("cores"),
        "variant": bundle.variant, "precision": bundle.precision if case["engine"] not in TORCH_ENGINES else
        ("fp32" if case["engine"] == "torch-eager" else "bf16-autocast"),
        "image_size": list(bundle.config.image_size), "model": bundle.config.name,
        "model_bytes": len(bundle.model_bytes), "inputs_from": source, "startup_s": startup_s,
        "first_inference_s": first_s, "engine_settings": predictor.runner.describe(),
    }

    if case["end_to_end"]:
        split = {"preprocess_ms": [], "engine_ms": [], "postprocess_ms": []}
        state = {"k": 1, "t": float(frames[0].timestamp)}

        def tick(_: int) -> None:
            k = state["k"]
            if k >= len(frames):  # wrap around: a new drive, history restarts
                predictor.reset()
                k = 0
            pred = predictor.step(frames[k])
            state["k"] = k + 1
            h = pred.health
            split["preprocess_ms"].append(h.preprocess_ms)
            split["engine_ms"].append(h.engine_ms)
            split["postprocess_ms"].append(h.postprocess_ms)

        times, elapsed = _timed_loop(tick, case["warmup"], case["duration"])
        n = len(times)
        parts = {k: float(np.mean(v[-n:])) for k, v in split.items()}
        total = float(np.mean(times)) * 1e3
        result["end_to_end"] = {"fps": n / elapsed, **latency_stats(times), **parts,
                                "preprocess_share": parts["preprocess_ms"] / total,
                                "postprocess_share": parts["postprocess_ms"] / total,
                                "engine_share": parts["engine_ms"] / total}

    if case["engine_only"]:
        builder = InputBuilder(bundle.config, with_neighbours=bundle.has_neighbours)
        feeds = []
        for frame in frames[: min(len(frames), 40)]:
            builder.push(frame)
            inputs = builder.build().copy()  # build() reuses its buffers
            feeds.append({k: inputs.feeds[k] for k in bundle.input_names})
        runner = predictor.runner
        times, elapsed = _timed_loop(lambda i: runner.infer(feeds[i % len(feeds)], check=False),
                                     case["warmup"], case["duration"])
        result["engine_only"] = {"fps": len(times) / elapsed, **latency_stats(times)}

    predictor.close()
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return result


def _run_isolated(case: dict[str, Any]) -> dict[str, Any]:
    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        try:
            return pool.apply(measure_case, (case,))
        except PlopError as exc:
            return {"bundle": case["bundle"], "engine": case["engine"], "error": f"{type(exc).__name__}: {exc}"}


def run_bench(settings: BenchSettings, progress: bool = True) -> dict[str, Any]:
    """Run every case and return the report (machine, versions, settings, results, ratios)."""
    cases = []
    torch_variants: set[str] = set()  # the torch references run once per variant, not once per bundle
    for bundle in settings.bundles:
        manifest = Path(bundle) / "plop.json"
        if not manifest.is_file():
            raise ConfigError(f"{bundle} is not a bundle folder (no plop.json); make one with plop-export")
        engines = list(settings.engines)
        variant = json.loads(manifest.read_text()).get("variant")
        if settings.vs_torch and variant not in torch_variants:
            torch_variants.add(variant)
            engines += list(TORCH_ENGINES)
        for engine in engines:
            cases.append({"bundle": str(bundle), "engine": engine, "threads": settings.threads,
                          "cores": list(settings.cores) if settings.cores else None, "data": settings.data,
                          "frames": settings.frames, "duration": settings.duration, "warmup": settings.warmup,
                          "end_to_end": settings.end_to_end, "engine_only": settings.engine_only,
                          "checkpoint": settings.vs_torch})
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
    return {"format": "plop-bench", "version": 1, "machine": {"cpu": cpu_info(), "memory_gib": memory_total_gib()},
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
    return f"{r.get('variant', '?')} {r.get('precision', '?')}"


def table_rows(report: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    head = ["bundle", "engine", "thr", "e2e FPS", "p50 ms", "p90 ms", "p99 ms", "engine FPS", "pre %", "post %",
            "x eager", "x compile", "start s", "1st ms", "RSS MB", "model MB"]
    rows = []
    for r in report["results"]:
        if "error" in r:
            rows.append([Path(r["bundle"]).name, r["engine"], "", "error: " + r["error"][:60]] + [""] * (len(head) - 4))
            continue
        e2e, eng = r.get("end_to_end", {}), r.get("engine_only", {})
        f = lambda d, k, fmt="{:.1f}": fmt.format(d[k]) if k in d else "-"  # noqa: E731
        rows.append([_label(r), r["engine"], str(r["threads"]), f(e2e, "fps"), f(e2e, "p50_ms"), f(e2e, "p90_ms"),
                     f(e2e, "p99_ms"), f(eng, "fps"),
                     f({"v": 100 * e2e["preprocess_share"]} if e2e else {}, "v"),
                     f({"v": 100 * e2e["postprocess_share"]} if e2e else {}, "v"),
                     f(e2e or eng, "x_torch_eager", "{:.2f}"), f(e2e or eng, "x_torch_compile_bf16", "{:.2f}"),
                     f"{r['startup_s']:.2f}", f"{1e3 * r['first_inference_s']:.0f}", f"{r['peak_rss_mb']:.0f}",
                     f"{r['model_bytes'] / 2**20:.1f}"])
    return head, rows


def format_table(report: dict[str, Any]) -> str:
    head, rows = table_rows(report)
    widths = [max(len(str(c)) for c in col) for col in zip(head, *rows)]
    line = lambda cells: "  ".join(str(c).rjust(w) if i > 1 else str(c).ljust(w)  # noqa: E731
                                   for i, (c, w) in enumerate(zip(cells, widths)))
    cpu = report["machine"]["cpu"]
    s = report["settings"]
    out = [f"plop-bench on {cpu['model']} ({', '.join(cpu['flags']) or 'no AVX-512/AMX flags'}), "
           f"cores {s['cores'] or cpu['usable_cores']}, {s['threads']} threads, warm-up {s['warmup']} s, "
           f"{s['duration']} s per case", line(head), line(["-" * w for w in widths])]
    out += [line(r) for r in rows]
    return "\n".join(out)


def format_markdown(report: dict[str, Any]) -> str:
    head, rows = table_rows(report)
    cpu = report["machine"]["cpu"]
    lines = [f"Machine: {cpu['model']}, flags {', '.join(cpu['flags'])}, cores {report['settings']['cores'] or cpu['usable_cores']}, "
             f"{report['machine']['memory_gib']} GiB; versions: "
             + ", ".join(f"{k} {v}" for k, v in report["versions"].items()), "",
             "| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def plot_fps(report: dict[str, Any], path: str | Path) -> Path:
    """Bar chart of FPS (end to end and engine only) by variant, precision and engine."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ConfigError("--plot needs matplotlib: pip install plop-runtime[plot]") from None
    ok = [r for r in report["results"] if "error" not in r]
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
