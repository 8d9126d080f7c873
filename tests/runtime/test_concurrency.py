"""The threading model: one Predictor per thread, or one shared Predictor behind a lock.

Several threads predicting at once must give exactly the single-threaded results, and finish
(a join timeout catches a hang). Each Predictor here uses one engine thread, so three of them
share the two cores of the test machine fairly and their results are bitwise reproducible.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from plop_runtime import Predictor
from plop_runtime.tools.replay import procedural_drive


import test_bundle as bundles  # noqa: E402 (tests/runtime/conftest.py puts this folder on sys.path)
STREAMS = 3
STEPS = 24
JOIN_TIMEOUT_S = 120


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return bundles.make_bundle(tmp_path_factory.mktemp("conc"))


@pytest.fixture(scope="module")
def streams():
    return [procedural_drive(STEPS, seed=s, points=3000, vehicles=3 + s, image_size=(90, 160)) for s in range(STREAMS)]


def _summary(prediction) -> dict[str, np.ndarray]:
    out = {"ego_means": prediction.ego.means, "ego_sigmas": prediction.ego.sigmas, "ego_pi": prediction.ego.pi}
    for agent in prediction.neighbours:
        out[f"{agent.track_id}_means"] = agent.means
        out[f"{agent.track_id}_pi"] = agent.pi
    if prediction.seg is not None:
        out["seg"] = prediction.seg
    return out


def _assert_same(got: list[dict], want: list[dict]) -> None:
    assert len(got) == len(want)
    for a, b in zip(got, want):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


@pytest.fixture(scope="module")
def reference(folder, streams):
    """Single-threaded: each stream stepped through its own fresh Predictor, one after the other."""
    results = []
    for frames in streams:
        with Predictor.from_bundle(folder, threads=1) as p:
            results.append([_summary(p.step(f)) for f in frames])
    return results


def _run_threads(targets) -> None:
    errors: list[BaseException] = []

    def guard(fn):
        def run():
            try:
                fn()
            except BaseException as exc:  # re-raised in the main thread
                errors.append(exc)
        return run

    threads = [threading.Thread(target=guard(fn), daemon=True) for fn in targets]
    for t in threads:
        t.start()
    for t in threads:
        t.join(JOIN_TIMEOUT_S)
    assert not any(t.is_alive() for t in threads), "a predicting thread hung"
    if errors:
        raise errors[0]


def test_one_predictor_per_thread_equals_single_threaded(folder, streams, reference):
    predictors = [Predictor.from_bundle(folder, threads=1) for _ in streams]
    results: list[list[dict]] = [[] for _ in streams]
    start = threading.Barrier(len(streams))

    def worker(i):
        def run():
            start.wait()
            for f in streams[i]:
                results[i].append(_summary(predictors[i].step(f)))
        return run

    try:
        _run_threads([worker(i) for i in range(len(streams))])
    finally:
        for p in predictors:
            p.close()
    for got, want in zip(results, reference):
        _assert_same(got, want)


def test_shared_predictor_behind_a_lock_equals_single_threaded(folder, streams, reference):
    """Threads take turns on one Predictor: ``predict`` on each stream's growing window, under a lock."""
    lock = threading.Lock()
    results: list[list[dict]] = [[] for _ in streams]
    start = threading.Barrier(len(streams))
    with Predictor.from_bundle(folder, threads=1) as shared:
        def worker(i):
            def run():
                start.wait()
                for k in range(1, STEPS + 1):
                    window = streams[i][max(0, k - shared.config.bev_frames):k]
                    with lock:
                        results[i].append(_summary(shared.predict(window)))
            return run

        _run_threads([worker(i) for i in range(len(streams))])
    # predict() on the last F frames equals step() after the whole stream: every history is <= F ticks.
    for got, want in zip(results, reference):
        _assert_same(got, want)


def test_shared_streaming_predictor_behind_a_lock(folder, streams, reference):
    """Several producer threads feeding one stream's frames in order through one Predictor and a lock."""
    lock = threading.Condition()
    frames = streams[0]
    state = {"next": 0}
    results: list[dict] = []
    with Predictor.from_bundle(folder, threads=1) as shared:
        def producer(offset):
            def run():
                for k in range(offset, len(frames), 2):
                    with lock:
                        lock.wait_for(lambda: state["next"] == k, timeout=JOIN_TIMEOUT_S)
                        results.append(_summary(shared.step(frames[k])))
                        state["next"] += 1
                        lock.notify_all()
            return run

        _run_threads([producer(0), producer(1)])
    _assert_same(results, reference[0])
