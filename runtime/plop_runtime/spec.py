"""The single declaration of the model's inputs and outputs.

The exporter names and shapes the ONNX graph from it, the verifier takes its tolerances from it,
and the runtime validates feeds against it. Shapes use names for dynamic axes ("batch",
"neighbours") and config attribute names (strings starting with "cfg.") for sizes fixed by the
configuration; :func:`resolve_shape` turns them into concrete values.
"""

from __future__ import annotations

from dataclasses import dataclass

from .config import PLOPConfig
from .errors import ConfigError

DYNAMIC_AXES = ("batch", "neighbours")


@dataclass(frozen=True)
class TensorSpec:
    """One graph input or output.

    ``shape`` entries are ints, dynamic axis names ("batch", "neighbours") or "cfg.<attr>" /
    "cfg.<attr>[i]" references into the config. ``atol`` / ``rtol`` are the FP32 parity tolerances
    (outputs only): an element passes when ``|a - b| <= atol + rtol * |b|``.
    """

    name: str
    dtype: str
    shape: tuple[object, ...]
    doc: str
    atol: float = 0.0
    rtol: float = 0.0
    group: str = ""  # "ego", "nbr", "seg" or "" (shared)


INPUTS: tuple[TensorSpec, ...] = (
    TensorSpec("image", "float32", ("batch", 3, "cfg.image_height", "cfg.image_width"),
               "front camera, RGB, resized and normalised (x/255 - mean) / std", group=""),
    TensorSpec("bev", "float32", ("batch", 5, "cfg.bev_frames", "cfg.bev_size[0]", "cfg.bev_size[1]"),
               "BEV stack (C, F, X, Y): channels mean_dx, mean_dy, state, class, lidar_count; frame F-1 is now"),
    TensorSpec("ego_past", "float32", ("batch", "cfg.ego_past", 2),
               "ego positions in the current ego frame, t = -(P-1)dt .. 0, metres"),
    TensorSpec("command", "int64", ("batch",), "index into config.commands"),
    TensorSpec("nbr_past", "float32", ("batch", "neighbours", "cfg.nbr_past", 2),
               "neighbour positions in the current ego frame, metres", group="nbr"),
    TensorSpec("nbr_mask", "float32", ("batch", "neighbours"), "1 where a neighbour is present, else 0", group="nbr"),
)

OUTPUTS: tuple[TensorSpec, ...] = (
    TensorSpec("ego_coef", "float32", ("batch", "cfg.num_modes", 2, "cfg.degree"),
               "ego mean polynomial per mode and axis (x, y), highest power first, no constant term; m/s^j",
               atol=1e-4, rtol=1e-4, group="ego"),
    TensorSpec("ego_sigma", "float32", ("batch", "cfg.num_modes", 2, "cfg.horizon"),
               "ego standard deviation per mode, axis and future step, metres", atol=1e-4, rtol=1e-4, group="ego"),
    TensorSpec("ego_pi", "float32", ("batch", "cfg.num_modes"), "ego mixture weights (sum 1)",
               atol=1e-5, rtol=1e-4, group="ego"),
    TensorSpec("nbr_coef", "float32", ("batch", "neighbours", "cfg.num_modes", 2, "cfg.degree"),
               "neighbour mean polynomials, relative to each neighbour's current position",
               atol=1e-4, rtol=1e-4, group="nbr"),
    TensorSpec("nbr_sigma", "float32", ("batch", "neighbours", "cfg.num_modes", 2, "cfg.horizon"),
               "neighbour standard deviations, metres", atol=1e-4, rtol=1e-4, group="nbr"),
    TensorSpec("nbr_pi", "float32", ("batch", "neighbours", "cfg.num_modes"), "neighbour mixture weights",
               atol=1e-5, rtol=1e-4, group="nbr"),
    TensorSpec("seg_logits", "float32", ("batch", "cfg.num_seg_classes", "cfg.image_height", "cfg.image_width"),
               "segmentation logits over config.seg_classes", atol=1e-3, rtol=1e-3, group="seg"),
)

INPUT_NAMES = tuple(t.name for t in INPUTS)
OUTPUT_NAMES = tuple(t.name for t in OUTPUTS)


@dataclass(frozen=True)
class Variant:
    """A named set of kept outputs; the inputs follow from what those outputs read."""

    name: str
    outputs: tuple[str, ...]
    doc: str

    @property
    def inputs(self) -> tuple[str, ...]:
        return inputs_for(self.outputs)


VARIANTS: dict[str, Variant] = {}


def register_variant(variant: Variant) -> Variant:
    unknown = set(variant.outputs) - set(OUTPUT_NAMES)
    if unknown:
        raise ConfigError(f"variant {variant.name!r} keeps unknown outputs {sorted(unknown)}")
    VARIANTS[variant.name] = variant
    return variant


register_variant(Variant("full", OUTPUT_NAMES, "every output: ego, neighbours, segmentation"))
register_variant(Variant("no-seg", tuple(n for n in OUTPUT_NAMES if not n.startswith("seg")),
                         "trajectories only: the segmentation decoder is removed"))
register_variant(Variant("ego-only", tuple(n for n in OUTPUT_NAMES if n.startswith("ego")),
                         "ego trajectories only: segmentation decoder, neighbour LSTM, head and inputs removed"))


def inputs_for(outputs: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """Graph inputs needed by a set of outputs (neighbour inputs only for neighbour outputs)."""
    groups = {output_spec(n).group for n in outputs}
    return tuple(t.name for t in INPUTS if t.group != "nbr" or "nbr" in groups)


def variant_for(outputs: tuple[str, ...] | list[str]) -> str:
    """The registered variant keeping exactly these outputs, or "custom"."""
    for v in VARIANTS.values():
        if set(v.outputs) == set(outputs):
            return v.name
    return "custom"


def get_variant(name: str) -> Variant:
    try:
        return VARIANTS[name]
    except KeyError:
        raise ConfigError(f"unknown variant {name!r}; choose one of {sorted(VARIANTS)}") from None


def input_spec(name: str) -> TensorSpec:
    for t in INPUTS:
        if t.name == name:
            return t
    raise ConfigError(f"unknown input {name!r}; inputs are {list(INPUT_NAMES)}")


def output_spec(name: str) -> TensorSpec:
    for t in OUTPUTS:
        if t.name == name:
            return t
    raise ConfigError(f"unknown output {name!r}; outputs are {list(OUTPUT_NAMES)}")


def _resolve_dim(dim: object, config: PLOPConfig) -> object:
    if isinstance(dim, str) and dim.startswith("cfg."):
        attr = dim[4:]
        index = None
        if attr.endswith("]"):
            attr, idx = attr[:-1].split("[")
            index = int(idx)
        value = getattr(config, attr)
        return int(value[index] if index is not None else value)
    return dim


def resolve_shape(spec: TensorSpec, config: PLOPConfig) -> tuple[object, ...]:
    """Shape with config sizes filled in; dynamic axes stay as their names."""
    return tuple(_resolve_dim(d, config) for d in spec.shape)


def io_description(names: tuple[str, ...] | list[str], config: PLOPConfig, *, outputs: bool) -> list[dict]:
    """Manifest form: name, dtype, shape (dynamic axes by name), doc and tolerances."""
    table = []
    for name in names:
        spec = output_spec(name) if outputs else input_spec(name)
        entry = {"name": name, "dtype": spec.dtype, "shape": list(resolve_shape(spec, config)), "doc": spec.doc}
        if outputs:
            entry.update(atol=spec.atol, rtol=spec.rtol)
        table.append(entry)
    return table

# The deployment bundle's manifest (plop.json) schema version this runtime reads and writes.
MANIFEST_SCHEMA = 1
MANIFEST_FORMAT = "plop-bundle"
ONNX_METADATA_KEY = "plop.json"


# Input ablations: each input replaced by its neutral value, to measure what the network reads ---------


@dataclass(frozen=True)
class Ablation:
    """Graph inputs set to zero together: ``inputs`` names them; ``doc`` says what the zeros mean."""

    name: str
    inputs: tuple[str, ...]
    doc: str


ABLATIONS: dict[str, Ablation] = {a.name: a for a in (
    Ablation("camera", ("image",), "every image all zeros after normalisation: the mean colour, no content"),
    Ablation("bev", ("bev",), "the BEV stack all zeros: an empty scene (no lidar point, no detection)"),
    Ablation("neighbours", ("nbr_past", "nbr_mask"), "no neighbour present: tracks zeroed, mask 0 (their outputs "
             "are then what the graph gives a zero track)"),
)}


def ablate(feeds, name: str):
    """A copy of ``feeds`` (name -> array, numpy or torch) with the inputs of ablation ``name`` zeroed;
    inputs the feeds do not hold (an ego-only graph has no neighbour inputs) are left out."""
    if name not in ABLATIONS:
        raise ConfigError(f"unknown ablation {name!r}; choose from {sorted(ABLATIONS)}")
    import numpy as np

    out = dict(feeds)
    for key in ABLATIONS[name].inputs:
        if key in out:
            value = out[key]  # a torch tensor has new_zeros (the runtime never imports torch)
            out[key] = value.new_zeros(value.shape) if hasattr(value, "new_zeros") else np.zeros_like(value)
    return out
