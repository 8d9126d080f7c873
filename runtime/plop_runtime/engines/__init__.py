"""Inference engines behind one runner interface, registered by name.

``ENGINES`` is the table: name -> where the runner lives and what to install for it. Runner
modules are imported only when their engine is asked for, and each imports its own package
lazily, so ``import plop_runtime`` never loads openvino or tensorrt.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass
from typing import Any

from ..bundle import Bundle
from ..errors import EngineError, EngineUnavailableError
from .base import Runner
from ..verdicts import check_allowed


@dataclass(frozen=True)
class EngineEntry:
    """Where a runner lives and what it needs."""

    name: str
    module: str  # relative to this package
    cls: str
    packages: tuple[str, ...]  # importable module names the engine needs
    install: str  # what to run when they are missing
    doc: str


ENGINES: dict[str, EngineEntry] = {}


def register_engine(entry: EngineEntry) -> EngineEntry:
    ENGINES[entry.name] = entry
    return entry


register_engine(EngineEntry("onnxruntime", ".onnxruntime", "OnnxRuntimeRunner", ("onnxruntime",),
                            "pip install plop-runtime", "ONNX Runtime CPU (default)"))
register_engine(EngineEntry("openvino", ".openvino", "OpenVinoRunner", ("openvino",),
                            "pip install plop-runtime[openvino]", "OpenVINO CPU; BF16/INT8 on AMX"))
register_engine(EngineEntry("tensorrt", ".tensorrt", "TensorRtRunner", ("tensorrt", "polygraphy"),
                            "pip install plop-runtime[tensorrt]", "TensorRT via Polygraphy (NVIDIA GPU)"))
register_engine(EngineEntry("auto", ".auto", "choose_engine", (), "pip install plop-runtime[openvino] (a candidate)",
                            "the fastest installed CPU engine by a short measured trial (see engines/auto.py)"))


def available_engines() -> dict[str, bool]:
    """Engine name -> whether its packages are importable here (nothing is imported)."""
    return {name: all(importlib.util.find_spec(p) is not None for p in e.packages) for name, e in ENGINES.items()}


def runner_class(name: str) -> type[Runner]:
    """The runner class for an engine name; EngineUnavailableError when unknown or not installed."""
    entry = ENGINES.get(name)
    if entry is None:
        raise EngineUnavailableError(f"unknown engine {name!r}; known engines are {sorted(ENGINES)}")
    if name == "auto":
        raise EngineError("'auto' is not a runner class: it picks one; call create_runner('auto', bundle)")
    missing = [p for p in entry.packages if importlib.util.find_spec(p) is None]
    if missing:
        raise EngineUnavailableError(f"engine {name!r} needs {missing}, which is not installed: {entry.install}")
    module = importlib.import_module(entry.module, __name__)
    return getattr(module, entry.cls)


SELF_CHECK_POLICIES = ("enforce", "report", "off")


def create_runner(name: str, bundle: Bundle, threads: int = 2, *, self_check: str = "enforce",
                  verified_only: bool = True, **options: Any) -> Runner:
    """An (inactive) runner of engine ``name`` for ``bundle``; options go to the runner.

    verified_only: refuse an engine the bundle's export verified and refused (plop.json ``engines``,
    :mod:`plop_runtime.verdicts`) with EngineNotVerifiedError; ``plop-verify`` passes False to
    check such an engine again. self_check: what :meth:`Runner.activate` does with the bundle's
    reference inputs (:mod:`plop_runtime.selfcheck`): "enforce" refuses a bundle whose outputs leave the
    verified tolerance (SelfCheckError), "report" only records the result in ``runner.self_check``,
    "off" skips it (the export, on a graph not bundled yet).

    ``name="auto"``: :func:`plop_runtime.engines.auto.choose_engine` times the installed CPU engines
    and returns the fastest one's runner, already active, with the choice (what, why, the timings)
    in its ``engine_choice`` attribute; options are ``candidates``, ``warmup``, ``runs``, ``budget_s``
    and per-engine ``options``.
    """
    if self_check not in SELF_CHECK_POLICIES:
        raise EngineError(f"self_check must be one of {list(SELF_CHECK_POLICIES)}, got {self_check!r}")
    if name == "auto":
        from .auto import choose_engine

        try:
            choice = choose_engine(bundle, threads=threads, self_check=self_check, **options)
        except TypeError as exc:
            raise EngineError(f"engine 'auto' does not take these options: {exc}") from None
        runner = choice.runner
        runner.engine_choice = choice
        return runner
    cls = runner_class(name)
    if verified_only:
        check_allowed(bundle.manifest, name, f"bundle {bundle.path}")
    try:
        runner = cls(bundle, threads=threads, **options)
    except TypeError as exc:
        raise EngineError(f"engine {name!r} does not take these options: {exc}") from None
    runner.self_check_policy = self_check
    return runner


__all__ = ["ENGINES", "EngineEntry", "Runner", "available_engines", "create_runner", "register_engine",
           "runner_class"]
