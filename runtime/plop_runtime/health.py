"""The health report attached to every prediction: what was degraded, and how long it took.

``degraded`` lists the documented degradations the preprocessing applied to this tick (points
dropped as non-finite, ground or out of range, an empty sweep, neighbours dropped beyond N,
history gaps filled, missing frames, the camera image missing, warm-up before the history is
full), as the preprocessing's ``Degradations.degraded()`` names them; ``counters`` holds the
numbers behind them. Timings are wall-clock milliseconds; ``overrun`` is True when the tick took
longer than ``deadline_ms`` (the 10 Hz budget by default).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any


def _counters(degradations: Any) -> dict[str, Any]:
    if degradations is None:
        return {}
    if hasattr(degradations, "as_dict"):
        raw = dict(degradations.as_dict())
    elif dataclasses.is_dataclass(degradations):
        raw = dataclasses.asdict(degradations)
    elif hasattr(degradations, "__dict__"):
        raw = dict(vars(degradations))
    else:
        return {}
    out = {}
    for key, value in raw.items():
        if key.startswith("_"):
            continue
        if isinstance(value, bool):
            out[key] = value
        elif isinstance(value, (int, float, str)) or value is None:
            out[key] = value
        elif hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
            out[key] = value.item()
        elif isinstance(value, (list, tuple)):
            out[key] = list(value)
    return out


@dataclass(frozen=True)
class HealthReport:
    """What this tick degraded and how long it took (milliseconds)."""

    degraded: tuple[str, ...] = ()
    counters: dict[str, Any] = field(default_factory=dict)
    preprocess_ms: float = 0.0
    engine_ms: float = 0.0
    postprocess_ms: float = 0.0
    total_ms: float = 0.0
    deadline_ms: float = 100.0
    overrun: bool = False

    @property
    def ok(self) -> bool:
        """True when nothing was degraded and the deadline was met."""
        return not self.degraded and not self.overrun

    @classmethod
    def build(cls, degradations: Any, preprocess_ms: float, engine_ms: float, postprocess_ms: float,
              total_ms: float, deadline_ms: float) -> "HealthReport":
        """From the preprocessing's Degradations (anything with ``degraded() -> list[str]``)."""
        items = tuple(degradations.degraded()) if degradations is not None else ()
        return cls(degraded=items, counters=_counters(degradations), preprocess_ms=float(preprocess_ms),
                   engine_ms=float(engine_ms), postprocess_ms=float(postprocess_ms), total_ms=float(total_ms),
                   deadline_ms=float(deadline_ms), overrun=bool(total_ms > deadline_ms))

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "degraded": list(self.degraded), "counters": dict(self.counters),
                "preprocess_ms": round(self.preprocess_ms, 3), "engine_ms": round(self.engine_ms, 3),
                "postprocess_ms": round(self.postprocess_ms, 3), "total_ms": round(self.total_ms, 3),
                "deadline_ms": self.deadline_ms, "overrun": self.overrun}
