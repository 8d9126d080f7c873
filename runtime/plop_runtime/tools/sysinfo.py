"""Facts about the machine a benchmark ran on (CPU model and flags, cores, library versions)."""

from __future__ import annotations

import os
import platform
from importlib import metadata

from ..cpu import (CPU_FLAGS_OF_INTEREST, ISA_CAP_ENV, ISA_CAPS, ISA_CLASSES, OV_ISA_CAP_ENV, cpu_isa,  # noqa: F401
                   read_cpuinfo)


def cpu_info() -> dict:
    """CPU model, the SIMD/AMX flags that matter for INT8/BF16 inference, and the usable cores."""
    model = platform.processor() or "unknown"
    listed, flags = read_cpuinfo()
    if listed and model in ("unknown", "", "x86_64"):
        model = listed
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else list(range(os.cpu_count() or 1))
    native = [f for f in CPU_FLAGS_OF_INTEREST if f in flags]
    cap = os.environ.get(ISA_CAP_ENV, "").strip().upper() or None
    info = {"model": model, "machine": platform.machine(), "logical_cpus": os.cpu_count(), "usable_cores": cores,
            "flags": native if cap is None else [f for f in native if f in ISA_CAPS.get(cap, native)]}
    if cap is not None:
        info |= {"isa_cap": cap, "native_flags": native}
    return info


def library_versions(names: tuple[str, ...] = ("plop-runtime", "numpy", "onnxruntime", "openvino",
                                                "opencv-python-headless", "torch", "onnx")) -> dict:
    out = {"python": platform.python_version()}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return out


def memory_total_gib() -> float | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        return None
    return None


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (``uptime``), rounded; None where unavailable."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


SPIN_ADDS_PER_ROUND = 16  # tools/_clock.c: dependent adds per spin round (one cycle each)


def measured_clock_ghz(cores: list[int] | tuple[int, ...] | None = None, seconds: float = 0.05,
                       repeats: int = 3) -> dict | None:
    """The clock each of ``cores`` (default: the usable ones) runs at while all of them are loaded: every
    core runs the dependent-add chain of ``tools/_clock.c`` at once (one thread pinned to each), for about
    ``seconds``, ``repeats`` times; per core the best repeat (the least disturbed). Returns {"ghz": the
    lowest core's clock (what a kernel spread over them all is held to), "per_core": {core: GHz},
    "method"} or None where the probe was not built (no C compiler, not x86-64)."""
    try:
        from . import _clock
    except ImportError:
        return None
    import threading
    import time

    usable = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0]
    cores = list(usable if cores is None else cores)
    try:
        _clock.spin(1)
    except NotImplementedError:
        return None
    # Calibrate the rounds to about `seconds` at a guessed 3 GHz, then measure.
    rounds = max(1000, int(seconds * 3e9 / SPIN_ADDS_PER_ROUND))
    best: dict[int, float] = {}

    def probe(core: int, out: dict[int, float], barrier: threading.Barrier) -> None:
        if hasattr(os, "sched_setaffinity"):
            os.sched_setaffinity(0, {core})  # this thread only (Linux: pid 0 is the calling thread)
        barrier.wait()
        t0 = time.perf_counter()
        _clock.spin(rounds)
        out[core] = rounds * SPIN_ADDS_PER_ROUND / (time.perf_counter() - t0) / 1e9

    for _ in range(repeats):
        got: dict[int, float] = {}
        barrier = threading.Barrier(len(cores))
        threads = [threading.Thread(target=probe, args=(c, got, barrier)) for c in cores]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        for c, ghz in got.items():
            best[c] = max(best.get(c, 0.0), ghz)
    return {"ghz": round(min(best.values()), 3), "per_core": {c: round(g, 3) for c, g in sorted(best.items())},
            "method": f"dependent-add chain on every core at once ({SPIN_ADDS_PER_ROUND} adds a round, one per cycle), "
                      f"best of {repeats} x {seconds:g} s"}


def cpu_clock_ghz() -> tuple[float, str]:
    """(clock in GHz, where it came from) for roofline figures.

    The highest ``cpu MHz`` in /proc/cpuinfo (on virtual machines this is the nominal TSC clock;
    turbo and AVX-512 / AMX licence clocks differ, so a roofline fraction is relative to this
    stated clock); else ``PLOP_CPU_GHZ``; else 2.0 GHz, stated as an assumption.
    """
    env = os.environ.get("PLOP_CPU_GHZ")
    if env:
        try:
            return float(env), "PLOP_CPU_GHZ"
        except ValueError:
            pass
    mhz = []
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("cpu MHz"):
                    mhz.append(float(line.split(":", 1)[1]))
    except (OSError, ValueError):
        mhz = []
    if mhz:
        return round(max(mhz) / 1e3, 3), "/proc/cpuinfo cpu MHz (nominal; turbo and AVX-512/AMX clocks differ)"
    return 2.0, "assumed 2.0 GHz (no clock in /proc/cpuinfo)"
