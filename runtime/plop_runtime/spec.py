"""The single declaration of the model's inputs and outputs.

The exporter names and shapes the ONNX graph from it, the verifier takes its tolerances from it,
and the runtime validates feeds against it. Beside the graph's own tensors it declares the
branches (the codes the heads read, with their tolerances per precision: :data:`BRANCHES`) and the
ablations (each input's neutral value: :data:`ABLATIONS`, :func:`ablate`) that ``plop-verify``
checks and ``plop-eval --ablate`` applies. Shapes use names for dynamic axes ("batch",
"neighbours") and config attribute names (strings starting with "cfg.") for sizes fixed by the
configuration; :func:`resolve_shape` turns them into concrete values.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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

# Branches: what the heads read, checked between the float source and a bundle (plop-verify) --------

@dataclass(frozen=True)
class BranchTolerance:
    """How far a branch may depart from the float source, per sample: relative error
    ``||bundle - source|| / ||source||`` at most ``max_rel_error`` and cosine similarity at least
    ``min_cosine`` (both over the sample's whole code, all neighbour rows included)."""

    max_rel_error: float
    min_cosine: float


@dataclass(frozen=True)
class BranchSpec:
    """One fusion input of the heads (or, for "seg", the segmentation output, the decoder's branch).

    ``module``: the PLOP submodule whose output it is (``plop_deploy.activity.BRANCHES``) or, for
    an output, its name. ``needs``: the output groups that read it; a variant keeping none of
    them has no such branch. ``shape`` as in :class:`TensorSpec`. ``tolerance`` per precision.
    """

    name: str
    module: str
    shape: tuple[object, ...]
    doc: str
    needs: tuple[str, ...]
    tolerance: dict[str, BranchTolerance]


# Measured on tiny and small no-seg static QDQ bundles (Kaiming-init weights on synthetic samples, and
# a tiny checkpoint trained 6 steps on the synthetic drive logs: "real" below), max over the samples:
#
#   branch  untouched INT8               its first layer broken (weight scale x4)   dynamic INT8
#   image   0.026 / 0.016 / 0.156 real   0.317 / 0.324 / 0.445 real (cos >= 0.966)  0.005
#   bev     0.090 / 0.044 / 0.227 real   0.81 real to 1.49 (cos <= 0.88)            0.007
#   ego     <= 0.007 (the LSTMs stay float under static QDQ)                          0.002
#   nbr     <= 0.012                     LSTM input weights x4: 1.05 to 1.49        0.006
#   seg     0.06 (tiny full bundle; the classifier stays float)
#
# The BEV code is the noisiest (a sparse input with large counts through 3-D convolutions), hence a
# tolerance per branch. FP32: engine arithmetic only (about 1e-6 on ONNX Runtime and OpenVINO). The
# image limit is the tightest call: 1.6x the worst untouched figure, 0.8x the mildest broken one.
# Re-measure on a trained checkpoint's bundle before tightening.
_FP32_BRANCH = BranchTolerance(max_rel_error=1e-3, min_cosine=0.99999)

BRANCHES: tuple[BranchSpec, ...] = (
    BranchSpec("image", "image_code", ("batch", "cfg.image_code"), "image code (camera branch): ImageCode output",
               ("ego",), {"fp32": _FP32_BRANCH, "int8": BranchTolerance(max_rel_error=0.25, min_cosine=0.98)}),
    BranchSpec("bev", "bev_encoder", ("batch", "cfg.bev_code"), "BEV code (lidar and detections): BEVEncoder output",
               ("ego", "nbr"), {"fp32": _FP32_BRANCH, "int8": BranchTolerance(max_rel_error=0.4, min_cosine=0.95)}),
    BranchSpec("ego", "ego_encoder", ("batch", "cfg.ego_hidden"), "ego track code: last LSTM state of the ego past",
               ("ego",), {"fp32": _FP32_BRANCH, "int8": BranchTolerance(max_rel_error=0.1, min_cosine=0.99)}),
    BranchSpec("nbr", "nbr_encoder", ("batch", "neighbours", "cfg.nbr_hidden"),
               "neighbour track codes: last LSTM state per neighbour row (absent rows too)",
               ("nbr",), {"fp32": _FP32_BRANCH, "int8": BranchTolerance(max_rel_error=0.1, min_cosine=0.99)}),
    BranchSpec("seg", "seg_logits", ("batch", "cfg.num_seg_classes", "cfg.image_height", "cfg.image_width"),
               "segmentation logits (the decoder branch; a graph output)", ("seg",),
               {"fp32": _FP32_BRANCH, "int8": BranchTolerance(max_rel_error=0.25, min_cosine=0.95)}),
)
BRANCH_NAMES = tuple(b.name for b in BRANCHES)


def branches_for(outputs: tuple[str, ...] | list[str]) -> tuple[BranchSpec, ...]:
    """The branches a graph keeping ``outputs`` computes (those some kept output group reads)."""
    groups = {output_spec(n).group for n in outputs}
    return tuple(b for b in BRANCHES if groups & set(b.needs))


def branch_spec(name: str) -> BranchSpec:
    for b in BRANCHES:
        if b.name == name:
            return b
    raise ConfigError(f"unknown branch {name!r}; branches are {list(BRANCH_NAMES)}")


# Ablations: one sensor taken away, for plop-verify's sensitivity check and plop-eval --ablate -------

@dataclass(frozen=True)
class Ablation:
    """One input source set to its neutral value: every tensor in ``inputs`` filled with ``value``.

    Zero is neutral for each: images are normalised ((x / 255 - mean) / std), so 0 is the mean
    colour everywhere; a BEV of zeros is an empty scene (no point, no detection); ``nbr_mask`` 0
    says no neighbour is present (the tracks are zeroed too, as the model does for absent rows).
    """

    name: str
    inputs: tuple[str, ...]
    doc: str
    value: float = 0.0


ABLATIONS: dict[str, Ablation] = {
    a.name: a for a in (
        Ablation("camera", ("image",), "image all zeros: the normalised mean colour"),
        Ablation("bev", ("bev",), "BEV stack all zeros: an empty scene"),
        Ablation("neighbours", ("nbr_mask", "nbr_past"), "nbr_mask all zeros (no neighbour), tracks zeroed"),
    )
}


def ablations_for(inputs: tuple[str, ...] | list[str]) -> tuple[Ablation, ...]:
    """The ablations a graph reading ``inputs`` can take (every tensor they set is an input)."""
    return tuple(a for a in ABLATIONS.values() if set(a.inputs) <= set(inputs))


def ablate(feeds, name: str) -> dict:
    """A copy of ``feeds`` (name -> numpy array or torch tensor) with ablation ``name`` applied: its
    inputs replaced by new arrays of the same shape and dtype filled with the neutral value; the
    other entries are the same objects, not copies. ConfigError for an unknown ablation or feeds
    that lack one of its inputs."""
    try:
        ablation = ABLATIONS[name]
    except KeyError:
        raise ConfigError(f"unknown ablation {name!r}; choose one of {sorted(ABLATIONS)}") from None
    missing = [n for n in ablation.inputs if n not in feeds]
    if missing:
        raise ConfigError(f"ablation {name!r} sets {list(ablation.inputs)}, but the feeds lack {missing} "
                          f"(they hold {sorted(feeds)}); this graph does not read that input")
    out = dict(feeds)
    for n in ablation.inputs:
        value = feeds[n]
        out[n] = (np.full_like(value, ablation.value) if isinstance(value, np.ndarray)
                  else value.new_full(tuple(value.shape), ablation.value))  # a torch tensor, without importing torch
    return out


@dataclass(frozen=True)
class SensitivityTolerance:
    """How closely a bundle's response to an ablation must follow the float model's.

    The response of one sample is the change of each agent's expected trajectory (the pi-weighted
    mean of its modes at the T future steps, metres) when the input is ablated. The check applies
    where the float model responds, i.e. its RMS response over the samples is at least
    ``min_response`` metres; there the bundle's response must be within ``max_rel_error`` of the
    float one: ``||d_bundle - d_float|| / ||d_float||`` over all samples, agents and steps.
    """

    min_response: float
    max_rel_error: float


# Measured (the bundles above): FP32 relative error below 1e-4; untouched INT8 up to 0.16 (random
# weights) and 0.28 (the trained tiny checkpoint); the image path broken 0.30 to 0.73 on the camera
# ablation, the BEV path 0.99 to 1.25 on the BEV one. A model that ignores an input responds below
# min_response: not checked.
SENSITIVITY: dict[str, SensitivityTolerance] = {
    "fp32": SensitivityTolerance(min_response=1e-3, max_rel_error=1e-2),
    "int8": SensitivityTolerance(min_response=1e-2, max_rel_error=0.5),
}


# The deployment bundle's manifest (plop.json) schema version this runtime reads and writes.
MANIFEST_SCHEMA = 1
MANIFEST_FORMAT = "plop-bundle"
ONNX_METADATA_KEY = "plop.json"

