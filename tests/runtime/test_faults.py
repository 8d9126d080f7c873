"""Faults mid-stream: an engine that raises, returns the wrong shape, stalls or returns NaN on one tick.

A fault-injecting runner wraps a real engine and misbehaves on chosen inference calls. Each fault
is a typed error or a flagged prediction for that tick, and the tick after it gives exactly the
prediction an undisturbed stream gives there: the streaming state survives the fault.
"""

from __future__ import annotations

import time
from typing import Mapping

import numpy as np
import pytest

import bundle_factory as bf
from plop_runtime import Predictor
from plop_runtime.bundle import load_bundle
from plop_runtime.engines import Runner, create_runner
from plop_runtime.errors import EngineError, OutputContractError
from plop_runtime.tools.replay import procedural_drive

FAULT_TICK = 24  # after the 20-frame warm-up
STALL_S = 0.3
DEADLINE_MS = 150.0


class FaultyRunner(Runner):
    """A real runner whose inference call number ``at`` (0-based, the load probe not counted) fails as ``fault``."""

    name = "faulty"

    def __init__(self, inner: Runner, fault: str, at: int) -> None:
        super().__init__(inner.bundle, threads=inner.threads)
        self.inner, self.fault, self.at, self.calls = inner, fault, at, 0

    def activate_impl(self) -> None:
        self.inner.activate()

    def deactivate_impl(self) -> None:
        self.inner.deactivate()

    def probe_impl(self, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        return self.inner.infer_impl(feeds)

    def infer_impl(self, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        call, self.calls = self.calls, self.calls + 1
        if call != self.at:
            return self.inner.infer_impl(feeds)
        if self.fault == "raise":
            raise RuntimeError("injected: the accelerator driver reset")
        out = self.inner.infer_impl(feeds)
        if self.fault == "shape":
            out = dict(out, ego_coef=out["ego_coef"][:, :6])  # half the modes
        elif self.fault == "stall":
            time.sleep(STALL_S)
        elif self.fault == "nan":
            out = dict(out, ego_coef=np.full_like(out["ego_coef"], np.nan))
        return out


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return load_bundle(bf.make_bundle(tmp_path_factory.mktemp("faults")))


@pytest.fixture(scope="module")
def frames():
    return procedural_drive(FAULT_TICK + 4, points=400, vehicles=3, image_size=(36, 64))


@pytest.fixture(scope="module")
def undisturbed(bundle, frames):
    with Predictor(bundle, create_runner("onnxruntime", bundle, threads=1), deadline_ms=DEADLINE_MS) as p:
        return [p.step(f) for f in frames]


@pytest.mark.parametrize("io_binding", [False, True])
@pytest.mark.parametrize("fault", ["raise", "shape", "stall", "nan"])
def test_the_tick_after_a_fault_is_the_undisturbed_prediction(bundle, frames, undisturbed, fault, io_binding):
    inner = create_runner("onnxruntime", bundle, threads=1, io_binding=io_binding)
    with Predictor(bundle, FaultyRunner(inner, fault, FAULT_TICK), deadline_ms=DEADLINE_MS) as predictor:
        for i, frame in enumerate(frames):
            if i == FAULT_TICK and fault == "raise":
                with pytest.raises(EngineError, match=r"faulty inference failed: RuntimeError: injected"):
                    predictor.step(frame)
                continue
            if i == FAULT_TICK and fault == "shape":
                with pytest.raises(OutputContractError, match=r"ego_coef: shape \[1, 6, 2, 4\]"):
                    predictor.step(frame)
                continue
            pred = predictor.step(frame)
            ref = undisturbed[i]
            if i == FAULT_TICK and fault == "stall":  # late but right: flagged, the same trajectories
                assert pred.health.overrun and not pred.health.ok and pred.health.total_ms >= 1e3 * STALL_S
                np.testing.assert_array_equal(pred.ego.means, ref.ego.means)
                continue
            if i == FAULT_TICK and fault == "nan":  # never returned as usable
                assert not pred.health.usable and pred.health.invalid == ("ego_output_invalid",)
                continue
            np.testing.assert_array_equal(pred.ego.coef, ref.ego.coef, err_msg=f"tick {i}")
            np.testing.assert_array_equal(pred.ego.means, ref.ego.means, err_msg=f"tick {i}")
            assert [n.agent for n in pred.neighbours] == [n.agent for n in ref.neighbours]
            for a, b in zip(pred.neighbours, ref.neighbours):
                np.testing.assert_array_equal(a.means, b.means)
            assert pred.health.degraded == ref.health.degraded, f"tick {i}"
        assert predictor.frames_seen == len(frames)  # the faulted frame is in the history, as undisturbed


def test_any_exception_from_an_engine_is_an_engine_error(bundle):
    class Broken(FaultyRunner):
        def infer_impl(self, feeds):
            raise MemoryError("injected: out of memory")

    runner = Broken(create_runner("onnxruntime", bundle, threads=1), "raise", 0)
    with runner:
        with pytest.raises(EngineError, match="MemoryError: injected: out of memory"):
            runner.infer(runner.probe_feeds())
