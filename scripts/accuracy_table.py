#!/usr/bin/env python3
"""Markdown accuracy tables from plop-eval JSON reports: the honest view of a trajectory predictor.

    scripts/accuracy_table.py NAME=REPORT.json [NAME=REPORT.json ...] [--out TABLE.md]

For each agent kind (ego, neighbours), one row per report plus the constant-velocity and
constant-acceleration baselines of the first report: minADE / minFDE / MR at K = 1 (the top mode), 5, 10 and all modes, confADE /
confFDE, weightFDE, how often the top mode is the best one and the ECE of pi. Ratios to the CV ADE
are given for minADE_K and confADE. Reports with a different K list their own top-k columns.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def _ks(model: dict) -> list[int]:
    return sorted({int(k.split("_")[1]) for k in model if k.startswith("minADE_") and k.count("_") == 1})


def _fmt(v: float | None, digits: int = 3) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def table(reports: list[tuple[str, dict]], who: str) -> str:
    ks = sorted({k for _, r in reports for k in _ks(r["metrics"][who]["model"])})
    head = ["", *(f"minADE_{k}" for k in ks), *(f"minFDE_{k}" for k in ks), *(f"MR_{k}" for k in ks),
            "confADE", "confADE / CV", "confFDE", "weightFDE", "top1 = best", "ECE", "agents"]
    cv = reports[0][1]["metrics"][who]["cv"]
    cv_ade = cv["minADE_1"]
    rows = []
    baselines = [("constant velocity", cv)]
    if "ca" in reports[0][1]["metrics"][who]:  # reports written before the CA baseline have none
        baselines.append(("constant acceleration", reports[0][1]["metrics"][who]["ca"]))
    for label, b in baselines:
        rows.append([label, *([_fmt(b["minADE_1"])] * len(ks)), *([_fmt(b["minFDE_1"])] * len(ks)),
                     *([_fmt(b["MR_1"])] * len(ks)), _fmt(b["confADE"]), _fmt(b["confADE"] / cv_ade, 2),
                     _fmt(b["confFDE"]), _fmt(b["weightFDE"]), "-", "-", str(int(b["count"]))])
    for name, r in reports:
        m = r["metrics"][who]["model"]
        cal = r["metrics"][who].get("calibration", {})

        def get(key: str) -> float | None:
            return m.get(key)

        rows.append([name, *(_fmt(get(f"minADE_{k}")) for k in ks), *(_fmt(get(f"minFDE_{k}")) for k in ks),
                     *(_fmt(get(f"MR_{k}")) for k in ks), _fmt(m["confADE"]), _fmt(m["confADE"] / cv_ade, 2),
                     _fmt(m["confFDE"]), _fmt(m["weightFDE"]), _fmt(cal.get("top1_is_best"), 2),
                     _fmt(cal.get("ece_top"), 3), str(int(m["count"]))])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("reports", nargs="+", metavar="NAME=REPORT.json")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    reports = []
    for item in args.reports:
        name, _, path = item.rpartition("=")  # names may hold "=" ("K = 1=eval.json"), paths rarely do
        if not name or not path:
            p.error(f"expected NAME=REPORT.json, got {item!r}")
        reports.append((name, json.loads(Path(path).read_text())))
    text = "\n\n".join(f"**{label}**\n\n{table(reports, who)}" for who, label in (("ego", "ego"), ("nbr", "neighbours")))
    if args.out:
        Path(args.out).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
