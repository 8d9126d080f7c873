"""The CPU kinds the benchmarks were measured on: one folder per kind under ``benchmarks/machines/``, named
from the CPU's ISA class (:func:`plop_runtime.tools.sysinfo.cpu_isa`) and its model, holding that machine's
own reports. RESULTS.md and EDGE.md keep one section per folder, each read from its own reports only.

A report written with the ISA capped (``plop-bench --max-isa``) belongs to the folder of the machine it
ran on (its real ISA) and stands for the kernels of the capped ISA on that machine's cores and clock: a
kernel-level estimate, never read against a target (:func:`is_capped`).

    python -m benchmarks.cpu_kind folder     # this machine's folder (made if missing), as run_paper.sh uses it
    python -m benchmarks.cpu_kind isa        # this machine's ISA class, e.g. amx, avx512_vnni
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import Any, Callable

from plop_runtime.tools.sysinfo import cpu_info, cpu_isa

ROOT = Path(__file__).resolve().parent / "machines"

# What each ISA class of sysinfo.ISA_CLASSES means for the INT8 kernels, as a section title says it.
ISA_WORDS = {
    "amx": "with AMX",
    "avx512_vnni": "with AVX-512 VNNI, no AMX",
    "avx512": "with AVX-512, no VNNI",
    "avx2_vnni": "with AVX2 VNNI, no AVX-512",
    "avx2": "with AVX2 only",
    "generic": "below AVX2",
}
# Vendor marks and words that say nothing about the kind ("Intel(R) Xeon(R) Processor" is an Intel Xeon).
_NOISE = re.compile(r"\((R|TM|tm|r)\)|\bCPU\b|\bProcessor\b|\b\d+-Core\b|@.*$", re.I)


def native_flags(cpu: dict[str, Any]) -> list[str]:
    """The CPU's own flags of interest: under an ISA cap, ``cpu_info()`` lists only those below the cap."""
    return list(cpu.get("native_flags") or cpu.get("flags") or [])


def isa(cpu: dict[str, Any]) -> str:
    """The ISA class of the real CPU (not of a cap)."""
    return cpu_isa(native_flags(cpu))


def is_capped(report: dict[str, Any]) -> bool:
    """Whether a plop-bench report ran with oneDNN capped below the CPU's ISA (a kernel-level estimate)."""
    return bool(((report.get("machine") or {}).get("cpu") or {}).get("isa_cap"))


def model_name(cpu: dict[str, Any]) -> str:
    """The CPU model without vendor marks, core counts or clock: "Intel Xeon", "AMD EPYC 9R14"."""
    return " ".join(_NOISE.sub(" ", str(cpu.get("model") or "unknown CPU")).split()) or "unknown CPU"


def kind(cpu: dict[str, Any]) -> str:
    """The folder name of a CPU kind: its ISA class and model, e.g. ``amx-intel-xeon``."""
    slug = re.sub(r"[^a-z0-9]+", "-", model_name(cpu).lower()).strip("-")
    return f"{isa(cpu)}-{slug}"


def label(cpu: dict[str, Any]) -> str:
    """A section title: "Intel Xeon with AMX", "AMD EPYC 9R14 with AVX-512 VNNI and BF16, no AMX"."""
    words = ISA_WORDS[isa(cpu)]
    if isa(cpu) == "avx512_vnni" and "avx512_bf16" in native_flags(cpu):
        words = "with AVX-512 VNNI and BF16, no AMX"
    return f"{model_name(cpu)} {words}"


def folder(cpu: dict[str, Any] | None = None, root: Path = ROOT) -> Path:
    """The folder of ``cpu``'s kind (default: this machine's, ignoring any ISA cap of this process)."""
    return Path(root) / kind(cpu if cpu is not None else cpu_info())


def folders(root: Path = ROOT) -> list[Path]:
    """Every machine folder under ``root``, in name order (the ISA class first: the sections' order)."""
    return sorted(p for p in Path(root).iterdir() if p.is_dir()) if Path(root).is_dir() else []


def anchor(title: str) -> str:
    """The Markdown heading anchor GitHub makes of ``title`` (for the documents' lists of machines)."""
    return re.sub(r"[^\w\- ]", "", title.lower()).replace(" ", "-")


def document(intro: list[str], section: Callable[[Path], list[str]], root: Path = ROOT) -> str:
    """A Markdown document: ``intro``, the list of machines, then ``section(folder)`` of every machine folder under
    ``root`` that gives one (its first line the ``## title`` heading; empty: the folder has nothing for it)."""
    sections = [(f, lines) for f in folders(root) if (lines := section(f))]
    text = [*intro, "Machines:", ""]
    for folder, lines in sections:
        title = lines[0].removeprefix("## ")
        text.append(f"- [{title}](#{anchor(title)}) (`{folder.name}`)")
    text.append("")
    for _, lines in sections:
        text += lines
    return "\n".join(text).rstrip("\n") + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="This machine's CPU kind, as the benchmark scripts file reports by.")
    p.add_argument("what", choices=("folder", "isa", "label"))
    p.add_argument("--root", default=str(ROOT))
    args = p.parse_args(argv)
    cpu = cpu_info()
    if args.what == "folder":
        out = folder(cpu, Path(args.root))
        out.mkdir(parents=True, exist_ok=True)
        print(out)
    else:
        print(isa(cpu) if args.what == "isa" else label(cpu))


if __name__ == "__main__":
    main()
