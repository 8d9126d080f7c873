"""The CPU the runtime runs on: its flags and the ISA class INT8 kernels are chosen by.

Vehicle path: the load-time self-check (:mod:`plop_runtime.selfcheck`) and ``engine="auto"`` key
their decisions on the ISA class, because INT8 arithmetic differs between AMX, AVX-512 VNNI, AVX2
and ARM (on AVX2 without VNNI, u8 x s8 products go through saturating 16-bit sums). The tools
(``plop-bench``, ``plop-export``'s kernel record) read the same functions.
"""

from __future__ import annotations

import os

CPU_FLAGS_OF_INTEREST = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "avx_vnni", "amx_tile", "amx_int8",
                         "amx_bf16", "amx_fp16")
# oneDNN's dispatcher cap (the ONEDNN_MAX_CPU_ISA environment variable, read by OpenVINO's and torch's
# oneDNN at their first kernel choice) -> the flags of CPU_FLAGS_OF_INTEREST a CPU of that ISA has.
# Under a cap, only these are reported, so nothing above the cap is assumed for the run.
ISA_CAPS: dict[str, tuple[str, ...]] = {
    "AVX512_CORE_AMX": CPU_FLAGS_OF_INTEREST,
    "AVX512_CORE_BF16": ("avx2", "avx512f", "avx512_vnni", "avx512_bf16"),
    "AVX512_CORE_VNNI": ("avx2", "avx512f", "avx512_vnni"),
    "AVX2_VNNI": ("avx2", "avx_vnni"),
    "AVX2": ("avx2",),
}
ISA_CAP_ENV = "ONEDNN_MAX_CPU_ISA"
OV_ISA_CAP_ENV = "OV_CPU_MAX_ISA"  # OpenVINO's own kernels (release builds from 2026.x); set to the same value

# The ISA classes INT8 kernels are chosen by (oneDNN's dispatch, widest first): what a kernel report,
# a recipe's intended kernels, the export's per-engine verdicts and the tests key their expectations on.
# Each needs all of its flags.
ISA_CLASSES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("amx", ("amx_tile", "amx_int8")),
    ("avx512_vnni", ("avx512f", "avx512_vnni")),
    ("avx512", ("avx512f",)),
    ("avx2_vnni", ("avx2", "avx_vnni")),
    ("avx2", ("avx2",)),
)
ISA_CLASS_NAMES = tuple(name for name, _ in ISA_CLASSES) + ("generic",)
# Engines whose kernels oneDNN picks, so that ONEDNN_MAX_CPU_ISA caps them; ONNX Runtime's MLAS reads
# CPUID itself and always runs the CPU's native kernels.
ONEDNN_ENGINES = ("openvino",)


def read_cpuinfo(path: str = "/proc/cpuinfo") -> tuple[str | None, set[str]]:
    """The first CPU's model name (None if not given) and flags from ``path``; (None, set()) where it
    cannot be read."""
    model = None
    try:
        with open(path) as f:
            for line in f:
                if line.startswith("model name") and model is None:
                    model = line.split(":", 1)[1].strip()
                elif line.startswith("flags"):
                    return model, set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return model, set()


def isa_cap() -> str | None:
    """The oneDNN ISA cap this process runs under (upper case), None when none is set."""
    return os.environ.get(ISA_CAP_ENV, "").strip().upper() or None


def cpu_flags(capped: bool = True) -> list[str]:
    """The flags of :data:`CPU_FLAGS_OF_INTEREST` this CPU has; ``capped``: less what the oneDNN cap forbids."""
    _, flags = read_cpuinfo()
    native = [f for f in CPU_FLAGS_OF_INTEREST if f in flags]
    cap = isa_cap() if capped else None
    return native if cap is None else [f for f in native if f in ISA_CAPS.get(cap, native)]


def cpu_isa(flags: list[str] | tuple[str, ...] | set[str] | None = None) -> str:
    """The widest ISA class of :data:`ISA_CLASSES` the CPU (or ``flags``) has, under the run's oneDNN cap;
    ``"generic"`` below AVX2 (and on other architectures)."""
    have = set(cpu_flags() if flags is None else flags)
    return next((name for name, need in ISA_CLASSES if have.issuperset(need)), "generic")


def engine_isa(engine: str) -> str:
    """The ISA class whose kernels ``engine`` runs here: the capped class for oneDNN engines
    (:data:`ONEDNN_ENGINES`), the CPU's native class for the others (ONNX Runtime has no cap)."""
    return cpu_isa() if engine in ONEDNN_ENGINES else cpu_isa(cpu_flags(capped=False))


def cpu_model() -> str:
    """The CPU's model name ("unknown" where /proc/cpuinfo does not say)."""
    import platform

    listed, _ = read_cpuinfo()
    return listed or platform.processor() or "unknown"
