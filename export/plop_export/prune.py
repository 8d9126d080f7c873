"""Stage 1: prune a PLOP model to the outputs a deployment needs.

The model is traced with torch.fx, the output node is rewritten to return only the kept outputs (a
tuple in ``plop_runtime.spec.OUTPUT_NAMES`` order), dead code is eliminated, submodules nothing
calls any more are deleted, and graph inputs nothing reads any more are removed (ego-only loses
``nbr_past`` and ``nbr_mask``). Parameters and FLOPs before and after are measured at batch 1 with
N = ``config.max_neighbours``.

A pruned graph is saved as a checkpoint of its own with :func:`save_pruned`: a plain dict holding
the format tag, the config (``PLOPConfig.to_dict()``), the variant name, the kept outputs and the
GraphModule's ``state_dict`` (tensors only). :func:`load_pruned` reads it with
``torch.load(weights_only=True)`` (no code runs on load), rebuilds ``PLOP(config)``, prunes it
again to the same outputs and loads the weights strictly, so the graph is always the one this code
produces and the file holds data only.
"""

from __future__ import annotations

import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import fx, nn
from torch.utils.flop_counter import FlopCounterMode

from plop_deploy.model import PLOP, example_inputs
from plop_runtime import spec
from plop_runtime.config import PLOPConfig
from plop_runtime.errors import (CheckpointCorruptError, CheckpointError, CheckpointFileError, CheckpointFormatError,
                                 ConfigError, ExportError)
from plop_runtime.files import open_regular

PRUNED_FORMAT = "plop-pruned"
PRUNED_VERSION = 1


def registered_variants() -> dict[str, tuple[str, ...]]:
    """The variant table: name -> kept outputs (from ``plop_runtime.spec.VARIANTS``)."""
    return {name: v.outputs for name, v in spec.VARIANTS.items()}


def resolve_outputs(variant: str | None = None, keep: tuple[str, ...] | list[str] | None = None) -> tuple[str, tuple[str, ...]]:
    """Turn a variant name or a custom output list into (variant name, kept outputs in spec order).

    Exactly one of ``variant`` / ``keep`` may be given; neither means "full". A custom list that
    equals a registered variant takes that variant's name; otherwise the name is "custom".
    """
    if variant is not None and keep:
        raise ConfigError(f"give either a variant ({variant!r}) or a list of outputs to keep ({list(keep)}), not both")
    if keep:
        unknown = [n for n in keep if n not in spec.OUTPUT_NAMES]
        if unknown:
            raise ConfigError(f"unknown outputs {unknown} to keep; outputs are {list(spec.OUTPUT_NAMES)}")
        outputs = tuple(n for n in spec.OUTPUT_NAMES if n in set(keep))
        return spec.variant_for(outputs), outputs
    v = spec.get_variant(variant or "full")
    return v.name, tuple(n for n in spec.OUTPUT_NAMES if n in v.outputs)


@dataclass(frozen=True)
class PruneReport:
    """Model size before and after pruning; FLOPs at batch 1, N = max_neighbours (a MAC counts 2)."""

    params_before: int
    params_after: int
    flops_before: int
    flops_after: int
    neighbours: int

    def to_dict(self) -> dict:
        return {"params_before": self.params_before, "params_after": self.params_after,
                "flops_before": self.flops_before, "flops_after": self.flops_after,
                "flops_batch": 1, "flops_neighbours": self.neighbours,
                "flops_note": "torch.utils.flop_counter (convolutions and matmuls; LSTM cells are not counted)"}

    def table(self) -> str:
        def pct(a: int, b: int) -> str:
            return f"{100.0 * (b - a) / a:+.1f} %" if a else "n/a"

        rows = [("", "before", "after", "change"),
                ("parameters", f"{self.params_before:,}", f"{self.params_after:,}", pct(self.params_before, self.params_after)),
                ("GFLOPs", f"{self.flops_before / 1e9:.4f}", f"{self.flops_after / 1e9:.4f}", pct(self.flops_before, self.flops_after))]
        return _format_table(rows)


@dataclass
class PrunedModel:
    """A pruned graph and what it keeps.

    ``module`` is a ``torch.fx.GraphModule`` whose positional inputs are ``inputs`` (spec order) and
    which returns a tuple of tensors named ``outputs`` (spec order). Calling the PrunedModel with a
    dict of feeds returns a dict of outputs.
    """

    module: fx.GraphModule
    outputs: tuple[str, ...]
    inputs: tuple[str, ...]
    variant: str
    config: PLOPConfig
    report: PruneReport | None = None

    def __call__(self, feeds: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        missing = [n for n in self.inputs if n not in feeds]
        if missing:
            raise ExportError(f"pruned model ({self.variant}) needs inputs {missing}; got {sorted(feeds)}")
        with torch.no_grad():
            result = self.module(*(feeds[n] for n in self.inputs))
        return dict(zip(self.outputs, result))

    def example_inputs(self, batch: int = 1, neighbours: int | None = None, seed: int = 0) -> dict[str, torch.Tensor]:
        """Random feeds for this graph's inputs (tracing and tests only)."""
        full = example_inputs(self.config, batch=batch, neighbours=neighbours, seed=seed)
        return {n: full[n] for n in self.inputs}


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def count_flops(module: nn.Module, args: tuple[torch.Tensor, ...]) -> int:
    """Total FLOPs of one forward (torch.utils.flop_counter; one multiply-add counts 2)."""
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        module(*args)
    return int(counter.get_total_flops())


def prune(model: PLOP, variant: str | None = None, keep: tuple[str, ...] | list[str] | None = None, *,
          measure: bool = True) -> PrunedModel:
    """Prune ``model`` to a registered variant ("full", "no-seg", "ego-only") or to ``keep`` outputs.

    The model is not modified (the GraphModule shares its parameters). With ``measure`` the report
    holds parameters and FLOPs before and after.
    """
    if not isinstance(model, PLOP):
        raise ExportError(f"prune expects a plop_deploy.model.PLOP, got {type(model).__name__}")
    name, outputs = resolve_outputs(variant, keep)
    model.eval()
    try:
        gm = fx.symbolic_trace(model)
    except Exception as exc:  # noqa: BLE001 - any tracing failure is an export failure
        raise ExportError(f"torch.fx could not trace the model: {exc}") from exc

    graph = gm.graph
    out_node = next(n for n in graph.nodes if n.op == "output")
    returned = out_node.args[0]
    if not isinstance(returned, dict) or set(returned) != set(spec.OUTPUT_NAMES):
        raise ExportError(f"the traced model returns {type(returned).__name__} {list(returned) if isinstance(returned, dict) else ''}; "
                          f"expected a dict keyed by {list(spec.OUTPUT_NAMES)}")
    out_node.args = (tuple(returned[n] for n in outputs),)
    graph.eliminate_dead_code()
    for node in list(graph.nodes):
        if node.op == "placeholder" and not node.users:
            graph.erase_node(node)
    graph.lint()
    gm.delete_all_unused_submodules()
    gm.recompile()

    inputs = tuple(n.target for n in graph.nodes if n.op == "placeholder")
    expected_inputs = spec.inputs_for(outputs)
    if inputs != expected_inputs:
        raise ExportError(f"pruned graph reads inputs {list(inputs)}, the spec says {list(expected_inputs)} for outputs {list(outputs)}")
    pruned = PrunedModel(module=gm.eval(), outputs=outputs, inputs=inputs, variant=name, config=model.config)
    if measure:
        n = model.config.max_neighbours
        feeds = model.example_inputs(batch=1, neighbours=n)
        pruned.report = PruneReport(
            params_before=count_parameters(model), params_after=count_parameters(gm),
            flops_before=count_flops(model, tuple(feeds[k] for k in spec.INPUT_NAMES)),
            flops_after=count_flops(gm, tuple(feeds[k] for k in inputs)), neighbours=n)
    return pruned


def save_pruned(pruned: PrunedModel, path: str | Path) -> Path:
    """Save a pruned graph as data only (see the module docstring); returns the path."""
    path = Path(path)
    payload = {"format": PRUNED_FORMAT, "version": PRUNED_VERSION, "config": pruned.config.to_dict(),
               "variant": pruned.variant, "outputs": list(pruned.outputs),
               "state_dict": _weights(pruned.module)}
    torch.save(payload, path)
    return path


_TRACE_CONSTANT = "_tensor_constant"  # constants torch.fx lifts out of forward; rebuilt by re-pruning


def _weights(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items() if not k.startswith(_TRACE_CONSTANT)}


def load_pruned(path: str | Path) -> PrunedModel:
    """Load a pruned checkpoint written by :func:`save_pruned` (``weights_only=True``)."""
    path = Path(path)
    try:
        with open_regular(path, "pruned checkpoint", CheckpointFileError, CheckpointError) as f:
            payload = torch.load(f, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, zipfile.BadZipFile, RuntimeError, EOFError) as exc:
        raise CheckpointCorruptError(f"{path} is not a readable pruned checkpoint ({exc}); re-run the pruning") from None
    if not isinstance(payload, dict) or payload.get("format") != PRUNED_FORMAT:
        raise CheckpointFormatError(f"{path}: expected a {PRUNED_FORMAT!r} checkpoint, found format "
                                    f"{payload.get('format') if isinstance(payload, dict) else type(payload).__name__!r}")
    missing = [k for k in ("version", "config", "variant", "outputs", "state_dict") if k not in payload]
    if missing:
        raise CheckpointFormatError(f"{path}: the pruned checkpoint lacks {missing}; it was not written by "
                                    f"save_pruned, re-run the pruning")
    if not isinstance(payload["version"], int) or payload["version"] > PRUNED_VERSION:
        raise CheckpointFormatError(f"{path}: pruned-checkpoint version {payload['version']!r} is not one this "
                                    f"plop-deploy reads (<= {PRUNED_VERSION}); upgrade plop-deploy")
    config = PLOPConfig.from_dict(payload["config"])
    pruned = prune(PLOP(config), keep=tuple(payload["outputs"]), measure=False)
    pruned.variant = payload["variant"]
    missing, unexpected = pruned.module.load_state_dict(payload["state_dict"], strict=False)
    missing = [k for k in missing if not k.startswith(_TRACE_CONSTANT)]
    if missing or unexpected:
        raise CheckpointFormatError(f"{path}: weights do not fit the {pruned.variant} graph "
                                    f"(missing {list(missing)[:5]}, unexpected {list(unexpected)[:5]})")
    return pruned


def _format_table(rows: list[tuple[str, ...]]) -> str:
    widths = [max(len(str(r[i])) for r in rows) for i in range(len(rows[0]))]
    lines = []
    for j, row in enumerate(rows):
        lines.append("  ".join(str(c).ljust(w) if i == 0 else str(c).rjust(w) for i, (c, w) in enumerate(zip(row, widths))))
        if j == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)
