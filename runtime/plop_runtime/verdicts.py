"""Which engines a bundle may run on: the export's per-engine verdicts (plop.json ``engines``).

``plop-export`` verifies the graph it ships on every engine it may run on (every installed CPU
engine by default) and records, per engine, whether it passed and on which ISA class and CPU:

    "engines": {"onnxruntime": {"allowed": true, "verified_on": {"avx2": {"cpu": "AMD EPYC", "passed": true}}},
                "openvino": {"allowed": false, "reason": "ego_confADE +2.57 % > 2 % on avx2 ...",
                             "verified_on": {"avx2": {"cpu": "AMD EPYC", "passed": false, "failures": [...]}}}}

An engine the export refused is refused at load (:class:`~plop_runtime.errors.EngineNotVerifiedError`),
and ``engine="auto"`` only chooses among the engines the verification passed. A bundle written
before the verdicts existed carries none: every engine is allowed and the load-time self-check
(:mod:`plop_runtime.selfcheck`) is what stands between it and a CPU that computes differently.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

from .errors import EngineNotVerifiedError

ENGINES_KEY = "engines"

SCHEMA: dict[str, Any] = {
    "type": "object", "maxProperties": 16,
    "additionalProperties": {
        "type": "object", "required": ["allowed"], "additionalProperties": True,
        "properties": {"allowed": {"type": "boolean"}, "reason": {"type": "string", "maxLength": 4096},
                       "verified_on": {"type": "object", "maxProperties": 16,
                                       "additionalProperties": {"type": "object"}}}},
}


def verdicts(manifest: Mapping[str, Any]) -> dict[str, dict[str, Any]] | None:
    """The manifest's per-engine verdicts, None for a bundle that records none."""
    found = manifest.get(ENGINES_KEY)
    return dict(found) if isinstance(found, Mapping) else None


def check_allowed(manifest: Mapping[str, Any], engine: str, where: str = "the bundle") -> None:
    """EngineNotVerifiedError when the export verified ``engine`` and refused it. An engine the
    export did not try (or a bundle without verdicts) passes here: the self-check decides."""
    entry = (verdicts(manifest) or {}).get(engine)
    if entry is not None and not entry.get("allowed", False):
        passed = [name for name, e in (verdicts(manifest) or {}).items() if e.get("allowed")]
        raise EngineNotVerifiedError(
            f"{where} failed its verification on engine {engine!r} at export ({entry.get('reason') or 'no reason given'}); "
            f"it is allowed on {passed or 'no engine'}: choose one of those, engine='auto', or re-export with a "
            f"recipe that holds on {engine}")


def auto_candidates(manifest: Mapping[str, Any], candidates: Sequence[str]) -> tuple[list[str], dict[str, str]]:
    """(the candidates ``engine="auto"`` may time, {refused candidate: why}): with verdicts, only the
    engines the verification passed; without, every candidate."""
    found = verdicts(manifest)
    if found is None:
        return list(candidates), {}
    kept, skipped = [], {}
    for name in candidates:
        entry = found.get(name)
        if entry is None:
            skipped[name] = "not verified at export"
        elif not entry.get("allowed", False):
            skipped[name] = f"failed the export's verification ({entry.get('reason') or 'no reason given'})"[:300]
        else:
            kept.append(name)
    return kept, skipped
