#!/usr/bin/env python3
"""Markdown accuracy tables from plop-eval JSON reports: the honest view of a trajectory predictor.

    scripts/accuracy_table.py NAME=REPORT.json [NAME=REPORT.json ...] [--out TABLE.md]

For each agent kind (ego, neighbours), one row per report plus the constant-velocity and
constant-acceleration baselines of the first report: minADE / minFDE / MR at K = 1 (the top mode), 5, 10 and all modes, confADE /
confFDE, weightFDE, how often the top mode is the best one and the ECE of pi. Ratios to the CV ADE
are given for minADE_K and confADE. Reports with a different K list their own top-k columns. Then,
per situation stratum, each report's top mode and minADE_K beside CV and CA with the ratio to CA, and
each report's input ablations (plop-eval --ablate) per stratum.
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


def _markdown(head: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows])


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
    return _markdown(head, rows)


def _in_order(groups) -> list[str]:
    """The keys of the mappings in ``groups`` in the evaluator's stratum order ("all", the situation strata,
    then ca_miss / ca_right; report JSON sorts its keys), any other key after them."""
    from plop_deploy.data.situations import STRATA
    from plop_deploy.metrics import CA_STRATA

    order = ("all", *STRATA, *CA_STRATA)
    present = dict.fromkeys(key for group in groups for key in group)
    return [k for k in order if k in present] + [k for k in present if k not in order]


def strata_table(reports: list[tuple[str, dict]], who: str) -> str:
    """Per situation stratum (plop_deploy.data.situations): the agents, CV and CA ADE, and each report's top
    mode (confADE) and minADE_K with their ratio to CA; empty where no report has strata."""
    strata = _in_order(r["metrics"][who].get("by_stratum", {}) for _, r in reports)
    if not strata:
        return ""
    first = reports[0][1]["metrics"][who]["by_stratum"]
    k = max(_ks(reports[0][1]["metrics"][who]["model"]))
    head = ["stratum", "agents", "CV ADE", "CA ADE"] + [f"{n}: confADE (x CA)" for n, _ in reports] + [
        f"{n}: minADE_{k} (x CA)" for n, _ in reports]
    rows = []
    for stratum in strata:
        base = first.get(stratum)
        if base is None:
            continue
        ca = base["ca"]["minADE_1"]
        cells = [stratum, str(int(base["model"]["count"])), _fmt(base["cv"]["minADE_1"]), _fmt(ca)]
        for key in ("confADE", f"minADE_{k}"):
            for _, r in reports:
                m = r["metrics"][who].get("by_stratum", {}).get(stratum, {}).get("model", {})
                v = m.get(key)
                cells.append("-" if v is None else f"{_fmt(v)} ({_fmt(v / ca, 2) if ca else '-'})")
        rows.append(cells)
    return _markdown(head, rows)


def ablation_table(name: str, report: dict) -> str:
    """The input ablations of one report (plop-eval --ablate): the change of the ego's and the neighbours'
    top-mode ADE and minADE_K per stratum, percent (+ = worse without that input)."""
    changes = report.get("ablations", {}).get("changes")
    if not changes:
        return ""
    parts = []
    for who, label in (("ego", "ego"), ("nbr", "neighbours")):
        strata = _in_order(changes[a].get(who, {}) for a in changes)
        metrics = [m for m in next(iter(next(iter(changes.values()))[who].values())) if m != "count"]
        head = ["stratum"] + [f"without {a}: {m}" for a in changes for m in metrics]
        rows = []
        for stratum in strata:
            cells = [stratum]
            for a in changes:
                values = changes[a].get(who, {}).get(stratum, {})
                cells += [("-" if values.get(m) is None or values[m] != values[m] else f"{100 * values[m]:+.1f} %")
                          for m in metrics]
            rows.append(cells)
        parts.append(f"{name}, {label}: change without each input\n\n" + _markdown(head, rows))
    return "\n\n".join(parts)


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
    for who, label in (("ego", "ego"), ("nbr", "neighbours")):
        strata = strata_table(reports, who)
        if strata:
            text += f"\n\n**{label} by situation** (ca_miss: CA FDE > 2 m)\n\n{strata}"
    for name, r in reports:
        ablations = ablation_table(name, r)
        if ablations:
            text += "\n\n" + ablations
    if args.out:
        Path(args.out).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
