"""The speed targets the benchmark tables are read against, per ISA class, each defined once.

A CPU's targets are those of its ISA class (:func:`plop_runtime.tools.sysinfo.cpu_isa`; a report's real
CPU, :func:`benchmarks.cpu_kind.isa`): what a target can ask depends on the kernels the CPU has (on Zen 4
the INT8 VNNI peak is only twice the BF16 one, so no INT8 graph reaches 2.5x torch.compile BF16 there).
A run with the ISA capped (``plop-bench --max-isa``) is read against no target. An ISA without an entry
has no targets: its tables give the figures only.

- ``amx`` (issues 6, 11 and 12, an Intel Xeon with AMX): the paper preset's best default INT8 engine at
  ``fps`` end to end per variant, the best bundle ``peers`` times each PyTorch peer of the same run (the
  ``x_torch_*`` fields of a plop-bench case), pre + post of a tick at most ``tick_ms`` and ``tick_share``
  of it; the edge models at ``edge_fps`` (issue 11 holds them to the paper preset's figures).
- ``avx512_vnni`` (issue 23, measured on an AMD EPYC Zen 4): the edge models at ``edge_fps`` (best
  engine) with the end-to-end time at most ``edge_e2e_over_engine`` x the engine time; a VGG16-family
  bundle (the paper's image encoder, channel widths cut) at ``family_p99_ms`` p99 end to end; the paper
  VGG16's INT8 engine time at ``paper_int8_roofline`` of the ISA's INT8 roofline at the measured clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class IsaTargets:
    """The targets of one ISA class; None / empty: that target is not set for the ISA."""

    isa: str
    source: str  # where the targets come from (issue, CPU they were set on)
    fps: dict[str, float] = field(default_factory=dict)  # paper preset, best default INT8 engine, e2e FPS by variant
    peers: dict[str, float] = field(default_factory=dict)  # x_torch_* field -> least end-to-end ratio
    tick_ms: float | None = None  # pre + post of a tick, ms
    tick_share: float | None = None  # pre + post as a share of the end-to-end time
    edge_fps: dict[str, float] = field(default_factory=dict)  # edge models, best engine, e2e FPS by variant
    edge_e2e_over_engine: float | None = None  # the best edge case's end-to-end time / its engine-only time
    family_p99_ms: float | None = None  # the best VGG16-family bundle's end-to-end p99, ms
    paper_int8_roofline: float | None = None  # paper VGG16 INT8 engine: share of the INT8 roofline, measured clock
    int8_kind: str | None = None  # the roofline kind (plop-bench's kernel kind) that INT8 target is read against


TARGETS: dict[str, IsaTargets] = {
    "amx": IsaTargets(
        isa="amx", source="issues 6, 11 and 12, Intel Xeon with AMX, 2 cores",
        fps={"no-seg": 60.0, "ego-only": 70.0, "full": 30.0},
        peers={"x_torch_eager": 15.0, "x_torch_compile_bf16": 2.5, "x_torch_pt2e_int8": 1.5},
        tick_ms=1.5, tick_share=0.10,
        edge_fps={"no-seg": 60.0, "ego-only": 70.0, "full": 30.0}),
    "avx512_vnni": IsaTargets(
        isa="avx512_vnni", source="issue 23, AMD EPYC Zen 4 (AVX-512 VNNI and BF16, no AMX), 2 cores",
        edge_fps={"no-seg": 120.0, "ego-only": 150.0, "full": 80.0}, edge_e2e_over_engine=1.5,
        family_p99_ms=50.0, paper_int8_roofline=0.80, int8_kind="avx512-vnni-int8"),
}


def for_isa(isa: str) -> IsaTargets | None:
    """The targets of ISA class ``isa``, None where none are set."""
    return TARGETS.get(isa)
