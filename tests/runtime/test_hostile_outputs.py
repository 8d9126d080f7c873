"""Hostile graphs: wrong output shapes are refused at load, wrong output values never come back healthy.

Each case edits the exporter's graph (one more node after an output), keeps plop.json, and
re-embeds and re-hashes it: a consistent bundle whose graph misbehaves. A graph that computes
invalid values on every input (NaN weights) is refused at load by the probe inference; one that
misbehaves only on real inputs (here: whenever the ego has moved) is caught at every tick.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

import bundle_factory as bf
from plop_runtime import Predictor
from plop_runtime.errors import OutputContractError, ProbeValueError, SelfCheckError
from plop_runtime.tools.replay import procedural_drive

HAS_OPENVINO = __import__("importlib").util.find_spec("openvino") is not None
ENGINES = ["onnxruntime"] + (["openvino"] if HAS_OPENVINO else [])


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    return bf.make_bundle(tmp_path_factory.mktemp("hostile-out"))


@pytest.fixture
def bundle(source, tmp_path):
    dest = tmp_path / "bundle"
    shutil.copytree(source, dest)
    return dest


@pytest.fixture(scope="module")
def frames():
    return procedural_drive(4, points=400, vehicles=3, image_size=(36, 64))


def _slice(output: str, axis: int, end: int):
    def edit(proto):
        import numpy as np
        from onnx import helper, numpy_helper

        inner = output + "_full"
        for node in proto.graph.node:
            node.output[:] = [inner if o == output else o for o in node.output]
            node.input[:] = [inner if i == output else i for i in node.input]
        for name, value in (("s_starts", [0]), ("s_ends", [end]), ("s_axes", [axis])):
            proto.graph.initializer.append(numpy_helper.from_array(np.array(value, np.int64), output + name))
        proto.graph.node.append(helper.make_node("Slice", [inner, output + "s_starts", output + "s_ends",
                                                           output + "s_axes"], [output]))
        for o in proto.graph.output:  # the declared output shape would otherwise contradict the Slice
            if o.name == output:
                o.type.tensor_type.ClearField("shape")
    return edit


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("output, axis, end, what", [
    ("ego_coef", 1, 6, r"ego_coef: shape \[1, 6, 2, 4\], plop.json declares \['batch', 12, 2, 4\]"),  # modes
    ("ego_sigma", 3, 20, r"ego_sigma: shape \[1, 12, 2, 20\], plop.json declares .* = \[1, 12, 2, 40\]"),  # horizon
    ("nbr_coef", 4, 3, r"nbr_coef: shape \[1, 1, 12, 2, 3\]"),  # degree
])
def test_output_shapes_differing_from_the_manifest_are_refused_at_load(bundle, engine, output, axis, end, what):
    bf.rewrite_graph(bundle, _slice(output, axis, end))
    with pytest.raises(OutputContractError, match=rf"{engine}: the graph's outputs do not match plop.json at load.*{what}"):
        Predictor.from_bundle(bundle, engine=engine)


def _scale(output: str, factor: float):
    """``output`` times ``factor`` whenever ego_past is not all zero (any real drive), unchanged on the
    zero feeds of the load-time probe: a graph that passes the probe and misbehaves in the car."""
    def edit(proto):
        from onnx import helper, numpy_helper

        inner = output + "_inner"
        for node in proto.graph.node:
            node.output[:] = [inner if o == output else o for o in node.output]
            node.input[:] = [inner if i == output else i for i in node.input]
        proto.graph.initializer.extend([numpy_helper.from_array(np.array(factor, np.float32), output + "_factor"),
                                        numpy_helper.from_array(np.array(0.0, np.float32), output + "_zero")])
        n = output + "_"
        proto.graph.node.extend([
            helper.make_node("Abs", ["ego_past"], [n + "abs"]),
            helper.make_node("ReduceMax", [n + "abs"], [n + "max"], keepdims=0),
            helper.make_node("Greater", [n + "max", n + "zero"], [n + "moving"]),
            helper.make_node("Mul", [inner, n + "factor"], [n + "scaled"]),
            helper.make_node("Where", [n + "moving", n + "scaled", inner], [output]),
        ])
        import onnx

        onnx.checker.check_model(proto)
    return edit


def _nan_weights(proto):
    """Every weight of the graph's largest float initializer set to NaN (re-hashed and re-embedded)."""
    from onnx import numpy_helper

    tensors = [t for t in proto.graph.initializer if t.data_type == 1]  # float32
    biggest = max(tensors, key=lambda t: int(np.prod(t.dims)))
    values = numpy_helper.to_array(biggest)
    biggest.CopyFrom(numpy_helper.from_array(np.full_like(values, np.nan), biggest.name))


@pytest.mark.parametrize("engine", ENGINES)
def test_a_graph_computing_nan_is_refused_at_load(bundle, engine, tmp_path):
    from plop_runtime.signing import generate_keypair, sign_bundle

    bf.rewrite_graph(bundle, _nan_weights)
    private, public = generate_keypair(tmp_path / "vendor")
    sign_bundle(bundle, private)  # consistent and validly signed: only its values give it away
    with pytest.raises(ProbeValueError, match=rf"{engine}: the probe inference at load gave invalid outputs "
                                              r"\(ego: non-finite values in rows \[0\]"):
        Predictor.from_bundle(bundle, engine=engine, trusted_keys=[public])
    assert issubclass(ProbeValueError, OutputContractError)


@pytest.mark.parametrize("output, factor, problem", [
    ("ego_coef", np.nan, r"ego: non-finite values in rows \[0\]"),
    ("ego_coef", np.inf, r"ego: non-finite values"),
    ("ego_sigma", -1.0, r"ego: sigma <= 0 in rows \[0\]"),
    ("ego_sigma", 0.0, r"ego: sigma <= 0"),
    ("ego_pi", 2.0, r"ego: pi not a distribution"),
])
def test_bad_ego_outputs_are_flagged_invalid(bundle, frames, output, factor, problem):
    bf.rewrite_graph(bundle, _scale(output, factor))
    # The graph goes wrong only while the ego moves: the zero probe passes, the self-check's references do not.
    with pytest.raises(SelfCheckError, match=rf"{output} "):
        Predictor.from_bundle(bundle, threads=1)
    bf.drop_self_check(bundle)  # a bundle without references: the per-tick checks are what is left
    with Predictor.from_bundle(bundle, threads=1) as p:
        pred = p.predict(frames)
    h = pred.health
    assert not h.ok and not h.usable and h.invalid == ("ego_output_invalid",)
    assert h.flags["ego_output_invalid"] == "invalid" and h.counters["ego_output_invalid"] == 1
    assert any(__import__("re").search(problem, line) for line in h.output_problems), h.output_problems
    assert h.to_dict()["usable"] is False


def test_bad_neighbour_outputs_are_dropped_and_counted(bundle, frames):
    bf.rewrite_graph(bundle, _scale("nbr_sigma", np.nan))
    with pytest.raises(SelfCheckError, match=r"nbr_sigma inf"):
        Predictor.from_bundle(bundle, threads=1)
    bf.drop_self_check(bundle)
    with Predictor.from_bundle(bundle, threads=1) as p:
        pred = p.predict(frames)
    h = pred.health
    assert pred.neighbours == [] and h.counters["nbr_output_invalid"] == 3
    assert "nbr_output_invalid" in h.degraded and not h.ok and h.usable  # the ego is fine
    assert np.isfinite(pred.ego.means).all()


def test_good_outputs_pass_the_checks(source, frames):
    with Predictor.from_bundle(source, threads=1) as p:
        pred = p.predict(frames)
    assert pred.health.usable and pred.health.output_problems == ()
    assert pred.health.counters["ego_output_invalid"] == 0 and pred.health.counters["nbr_output_invalid"] == 0
    assert len(pred.neighbours) == 3
