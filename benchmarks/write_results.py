"""Turn a plop-bench JSON report into benchmarks/RESULTS.md: machine, command, table, targets.

    python benchmarks/write_results.py benchmarks/results.json --out benchmarks/RESULTS.md --command "..."
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from plop_runtime.bench import format_markdown

TARGETS = [  # (label, variant, minimum end-to-end FPS) from issue 6
    ("no-seg (ego + neighbours), best INT8 engine, end to end", "no-seg", 60.0),
    ("full (with segmentation), best INT8 engine, end to end", "full", 30.0),
    ("ego-only, best INT8 engine, end to end", "ego-only", 70.0),
]


def _best(results: list[dict], variant: str | None = None, precision: str | None = None) -> dict | None:
    pool = [r for r in results if "end_to_end" in r and not r["engine"].startswith("torch")
            and (variant is None or r["variant"] == variant) and (precision is None or r["precision"] == precision)]
    return max(pool, key=lambda r: r["end_to_end"]["fps"], default=None)


def targets_table(report: dict) -> str:
    results = report["results"]
    rows = ["| target | goal | measured | met |", "|---|---|---|---|"]
    for label, variant, goal in TARGETS:
        best = _best(results, variant, "int8")
        if best is None:
            rows.append(f"| {label} | >= {goal:.0f} FPS | not measured | - |")
            continue
        fps = best["end_to_end"]["fps"]
        rows.append(f"| {label} | >= {goal:.0f} FPS | {fps:.1f} FPS ({best['engine']}) | "
                    f"{'yes' if fps >= goal else f'no ({fps / goal:.0%} of goal)'} |")
    best = _best(results)
    for key, label, goal in (("x_torch_eager", "best bundle against PyTorch eager FP32, same run", 15.0),
                             ("x_torch_compile_bf16", "best bundle against torch.compile BF16, same run", 2.5)):
        ratio = best["end_to_end"].get(key) if best else None
        if ratio is None:
            rows.append(f"| {label} | >= {goal}x | not measured | - |")
        else:
            rows.append(f"| {label} | >= {goal}x | {ratio:.2f}x ({best['variant']} {best['precision']} "
                        f"{best['engine']}) | {'yes' if ratio >= goal else 'no'} |")
    shares = [r["end_to_end"]["preprocess_share"] + r["end_to_end"]["postprocess_share"]
              for r in results if "end_to_end" in r and not r["engine"].startswith("torch")]
    if shares:
        worst = max(shares)
        rows.append(f"| preprocessing + sampling share of end-to-end time | <= 10 % | {100 * min(shares):.1f} - "
                    f"{100 * worst:.1f} % | {'yes' if worst <= 0.10 else 'no'} |")
    return "\n".join(rows)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("report")
    p.add_argument("--out", required=True)
    p.add_argument("--command", required=True, help="the command that produced the report")
    args = p.parse_args()
    report = json.loads(Path(args.report).read_text())
    cpu = report["machine"]["cpu"]
    text = [
        "# Benchmark results",
        "",
        f"Measured {report['created']} by `{args.command}` (raw report: `benchmarks/results.json`, chart: "
        "`benchmarks/fps.png`). Where the time goes and what was tried: `benchmarks/PROFILE.md`.",
        "",
        f"Machine: {cpu['model']}, {cpu['logical_cpus']} logical CPUs, flags: {', '.join(cpu['flags']) or 'none'}. "
        f"Settings: {report['settings']['threads']} threads pinned to cores {report['settings']['cores']}, "
        f"warm-up {report['settings']['warmup']} s, {report['settings']['duration']} s measured per case, "
        f"inputs replayed from drive logs ({report['results'][0].get('inputs_from', '?') if report['results'] else '?'}).",
        "",
        "## Targets (issue 6)",
        "",
        targets_table(report),
        "",
        "## All cases",
        "",
        "e2e = raw frame in (sweep rasterised, image resized, tracks encoded) to ranked, sampled trajectories out; "
        "engine = the inference call alone on prepared feeds. `x eager` / `x compile`: end-to-end FPS over the "
        "PyTorch reference of the same variant run through the same Predictor in the same run.",
        "",
        format_markdown(report),
    ]
    Path(args.out).write_text("\n".join(text))


if __name__ == "__main__":
    main()
