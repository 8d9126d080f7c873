"""``plop-bench``: a thin CLI over :func:`plop_runtime.tools.bench.run_bench`."""

from __future__ import annotations

import argparse
import os
import sys

from ..errors import PlopError
from .bench import TORCH_ENGINES
from .sysinfo import ISA_CAP_ENV, ISA_CAPS, OV_ISA_CAP_ENV


def _cores(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(c) for c in text.split(",") if c.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--cores takes a comma-separated list of CPU ids, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="plop-bench", description="Benchmark PLOP bundles on pinned CPU cores.")
    p.add_argument("bundles", nargs="+", help="bundle folders made by plop-export")
    p.add_argument("--fps", action="store_true", help="measure FPS and latency (the default and only mode)")
    p.add_argument("--engine", default="onnxruntime",
                   help="comma-separated engines: onnxruntime, openvino, openvino:bf16 (BF16 hint), "
                        "auto (the fastest installed engine by a short trial; the table says which ran)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--cores", type=_cores, default=None, help="pin to these CPU ids, e.g. 0,1")
    p.add_argument("--data", default=None, help="dataset directory whose drive logs are replayed")
    p.add_argument("--frames", type=int, default=200, help="frames preloaded from the drive")
    p.add_argument("--duration", type=float, default=10.0, help="seconds measured per case, end to end and engine only each (split into --repeats windows)")
    p.add_argument("--warmup", type=float, default=3.0, help="seconds of warm-up per case")
    p.add_argument("--repeats", type=int, default=3,
                   help="measurement windows per mode (median and spread reported; default 3)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--end-to-end", action="store_true", help="only end to end (raw frame to trajectories)")
    mode.add_argument("--engine-only", action="store_true", help="only the engine on prepared feeds")
    p.add_argument("--vs-torch", metavar="CKPT", default=None,
                   help="also run this checkpoint in PyTorch eager FP32, torch.compile BF16 and PT2E INT8 "
                        "(needs the toolchain; PT2E needs torchao)")
    p.add_argument("--torch-peers", default="torch-eager,torch-compile-bf16",
                   help=f"which torch peers --vs-torch runs, from {','.join(TORCH_ENGINES)} (default: eager and "
                        "compile-bf16; the PT2E INT8 peer compiles for minutes and is asked for by the paper matrix)")
    p.add_argument("--max-isa", default=None, type=str.upper, choices=sorted(ISA_CAPS),
                   help="cap oneDNN's ISA (OpenVINO and the torch peers) to measure the kernels of a CPU without AMX "
                        "(or without AVX-512) on this one; sets ONEDNN_MAX_CPU_ISA and OV_CPU_MAX_ISA for this run and "
                        "says so in every table (ONNX Runtime is not capped)")
    p.add_argument("--json", dest="json_out", default=None)
    p.add_argument("--markdown", dest="markdown_out", default=None)
    p.add_argument("--plot", dest="plot_out", default=None)
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.max_isa:
        # Before any engine loads: oneDNN reads the cap once, at its first kernel choice. OpenVINO's own
        # kernels read OV_CPU_MAX_ISA (release builds from 2026.x); both are set so the two agree.
        loaded = [m for m in ("openvino", "torch") if m in sys.modules]
        if loaded:
            print(f"error: --max-isa must be set before {', '.join(loaded)} loads; run plop-bench in a fresh process",
                  file=sys.stderr)
            return 2
        os.environ[ISA_CAP_ENV] = os.environ[OV_ISA_CAP_ENV] = args.max_isa
    from .bench import BenchSettings, format_table, run_bench, write_outputs

    try:
        settings = BenchSettings(
            bundles=tuple(args.bundles), engines=tuple(e.strip() for e in args.engine.split(",") if e.strip()),
            threads=args.threads, cores=args.cores, data=args.data, duration=args.duration, warmup=args.warmup,
            end_to_end=not args.engine_only, engine_only=not args.end_to_end, vs_torch=args.vs_torch,
            torch_engines=tuple(e.strip() for e in args.torch_peers.split(",") if e.strip()),
            frames=args.frames, repeats=args.repeats)
        report = run_bench(settings, progress=not args.no_progress)
        print(format_table(report))
        write_outputs(report, args.json_out, args.markdown_out, args.plot_out)
    except PlopError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
