"""Streams that are not a clean 10 Hz: faster sensors are resampled onto the grid, jittering clocks snapped.

The reference is a true 10 Hz recording of a synthetic drive (plop_deploy.data.synth: scene 2
accelerates from 0.4 to 11.5 m/s through a 50-degree turn, with 14-18 tracked vehicles). The
same motion at 15 Hz and 20 Hz is sampled from a Catmull-Rom curve through the 10 Hz poses and
track positions (it passes through them exactly), so the 10 Hz recording is that curve sampled at
10 Hz; lidar sweeps are the nearest 10 Hz sweep re-expressed in the new pose (static points stay
where they are in the world).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import bundle_factory as bf
from plop_runtime import Predictor
from plop_runtime.config import PLOPConfig
from plop_runtime.frames import Detections, Frame
from plop_runtime.geometry import ego_to_world, world_to_ego
from plop_runtime.stream import InputBuilder
from plop_runtime.tools.replay import procedural_drive

CFG = PLOPConfig.preset("tiny")
DT = 0.1


class Drive:
    """A synthetic 10 Hz drive as a continuous-time motion: sample it at any time in [0, (F-1) dt]."""

    def __init__(self, frames: int = 60, seed: int = 0, index: int = 2) -> None:
        from plop_deploy.data.synth.generator import simulate_scene

        sim = list(simulate_scene(seed, index, frames=frames, camera_size=(64, 36), render=False).frames)
        self.n = len(sim)
        self.poses = np.array([f.pose for f in sim], np.float64)  # (F, 3) world
        self.poses[:, 2] = np.unwrap(self.poses[:, 2])
        self.sweeps = [f.lidar for f in sim]
        self.tracks: dict[int, dict] = {}
        for i, f in enumerate(sim):
            det = f.detections
            world = ego_to_world(np.asarray(det.box[:, :2], np.float64), self.poses[i]).reshape(-1, 2)
            for j, tid in enumerate(np.asarray(det.track_id).tolist()):
                tr = self.tracks.setdefault(tid, {"state": np.full((self.n, 5), np.nan), "cls": int(det.cls[j]),
                                                  "mode": int(det.state[j])})
                tr["state"][i] = [world[j, 0], world[j, 1], det.box[j, 2] + self.poses[i, 2], det.box[j, 3],
                                  det.box[j, 4]]
        for tr in self.tracks.values():
            yaw = tr["state"][:, 2]
            ok = np.isfinite(yaw)
            yaw[ok] = np.unwrap(yaw[ok])

    @staticmethod
    def _curve(p: np.ndarray, i: int, u: float) -> np.ndarray:
        """Catmull-Rom through rows p[i] and p[i+1] at u in [0, 1) (exactly p[i] at u = 0); a neighbour row
        that is missing (the drive's end, a track not seen there) is extrapolated from the two inner ones."""
        if u == 0.0:
            return p[i].copy()
        n = len(p)
        p1, p2 = p[i], p[i + 1]
        p0 = p[i - 1] if i >= 1 and np.isfinite(p[i - 1]).all() else 2 * p1 - p2
        p3 = p[i + 2] if i + 2 < n and np.isfinite(p[i + 2]).all() else 2 * p2 - p1
        return 0.5 * (2 * p1 + (p2 - p0) * u + (2 * p0 - 5 * p1 + 4 * p2 - p3) * u ** 2
                      + (3 * p1 - p0 - 3 * p2 + p3) * u ** 3)

    def frame(self, t: float) -> Frame:
        i = min(int(np.floor(t / DT + 1e-9)), self.n - 1)
        u = 0.0 if i == self.n - 1 else max(t / DT - i, 0.0)
        u = 0.0 if u < 1e-9 else u
        pose = self._curve(self.poses, i, u)
        ids, cls, mode, box = [], [], [], []
        for tid, tr in self.tracks.items():
            rows = tr["state"]
            if u == 0.0 and np.isfinite(rows[i]).all():
                s = rows[i]
            elif u > 0.0 and np.isfinite(rows[i:i + 2]).all():
                s = self._curve(rows, i, u)
            else:
                continue
            xy = world_to_ego(s[None, :2], pose).reshape(2)
            ids.append(tid), cls.append(tr["cls"]), mode.append(tr["mode"])
            box.append([xy[0], xy[1], s[2] - pose[2], s[3], s[4]])
        det = (Detections(np.array(ids, np.int64), np.array(cls, np.int64), np.array(mode, np.int64),
                          np.array(box, np.float64).reshape(-1, 5)) if ids else Detections.empty())
        j = min(int(round(t / DT)), self.n - 1)  # the nearest sweep, moved into this pose's ego frame
        pts = self.sweeps[j].copy()
        pts[:, :2] = world_to_ego(ego_to_world(pts[:, :2].astype(np.float64), self.poses[j]), pose)
        return Frame(timestamp=round(t, 9), ego_pose=pose, lidar=pts, detections=det, command="follow")

    def stream(self, hz: float) -> list[Frame]:
        count = int(np.floor((self.n - 1) * DT * hz + 1e-6)) + 1
        return [self.frame(k / hz) for k in range(count)]


@pytest.fixture(scope="module")
def drive():
    return Drive()


def _replay(frames: list[Frame]) -> dict[float, object]:
    """Timestamp -> build() after pushing every frame up to it, through one streaming builder."""
    builder = InputBuilder(CFG)
    out = {}
    for frame in frames:
        builder.push(frame)
        out[round(frame.timestamp, 6)] = builder.build().copy()
    return out


def test_a_15hz_stream_is_resampled_to_the_10hz_recording_of_the_same_drive(drive):
    reference = _replay(drive.stream(10.0))
    resampled = _replay(drive.stream(15.0))
    common = [t for t in sorted(resampled) if t in reference and t >= (CFG.ego_past - 1) * DT]  # every 0.2 s
    assert len(common) >= 15
    for t in common:
        a, b = reference[t], resampled[t]
        # The velocity-bearing inputs: at 15 Hz read as 10 Hz every one was 1.5x too slow (metres off).
        np.testing.assert_allclose(b.feeds["ego_past"], a.feeds["ego_past"], atol=0.02, err_msg=f"t={t}")
        np.testing.assert_array_equal(b.nbr_track_ids, a.nbr_track_ids)
        np.testing.assert_allclose(b.feeds["nbr_past"], a.feeds["nbr_past"], atol=0.05, err_msg=f"t={t}")
        # BEV slots: the nearest 15 Hz sweep (33 ms off at most); static points land where they did.
        occupied_a = a.feeds["bev"][0, 4] > 0  # (F, X, Y) lidar counts
        occupied_b = b.feeds["bev"][0, 4] > 0
        assert (occupied_a == occupied_b).mean() > 0.99, t
        d = b.degradations
        assert d.frames_resampled > 0 and d.timestamp_jitter == 0 and not d.warmup
        assert d.missing_frames == 0 and d.ego_history_gaps == 0
        assert "frames_resampled" in d.informational() and "timestamp_jitter" not in d.degraded()


def test_a_20hz_stream_gives_exactly_the_10hz_predictions_at_the_10hz_frames(drive, tmp_path):
    frames10, frames20 = drive.stream(10.0), drive.stream(20.0)
    bundle = bf.make_bundle(tmp_path)
    with Predictor.from_bundle(bundle, threads=1) as p10, Predictor.from_bundle(bundle, threads=1) as p20:
        by_time = {round(f.timestamp, 6): p10.step(f) for f in frames10}
        checked = 0
        for frame in frames20:
            pred = p20.step(frame)  # never a FrameRateError: every 20 Hz frame gets a prediction
            t = round(frame.timestamp, 6)
            if t in by_time:
                ref = by_time[t]
                np.testing.assert_array_equal(pred.ego.means, ref.ego.means)
                assert [n.agent for n in pred.neighbours] == [n.agent for n in ref.neighbours]
                assert pred.health.degraded == ref.health.degraded
                checked += 1
            assert np.isfinite(pred.ego.means).all() and pred.health.usable
    assert checked == len(frames10)


def _jittered(frames: list[Frame], seed: int, amplitude: float = 0.04) -> list[Frame]:
    rng = np.random.default_rng(seed)
    return [dataclasses.replace(f, timestamp=float(f.timestamp) + float(e))
            for f, e in zip(frames, rng.uniform(-amplitude, amplitude, len(frames)))]


@pytest.mark.parametrize("seed", [0, 1])
def test_a_10hz_clock_jittering_by_40ms_is_snapped_to_the_grid_and_flagged(seed):
    clean = procedural_drive(150, points=300, vehicles=4, image_size=(36, 64))
    jittered = _jittered(clean, seed)
    builder_clean, builder_jit = InputBuilder(CFG), InputBuilder(CFG)
    exact = resampled = 0
    for i, (a, b) in enumerate(zip(clean, jittered)):
        builder_clean.push(a)
        builder_jit.push(b)  # a short gap (down to 20 ms) is never refused
        ref, got = builder_clean.build(), builder_jit.build()
        assert all(np.isfinite(v).all() for v in got.feeds.values())
        if i < CFG.bev_frames:
            continue
        assert got.degradations.timestamp_jitter > 0 and "timestamp_jitter" in got.degradations.degraded()
        assert not got.degradations.pose_glitch  # a jittering clock fakes no acceleration
        if builder_jit.resampling:  # a frame landed on a taken tick (the phase settling): flagged, finite
            resampled += 1
            continue
        for name in ref.feeds:  # snapped: exactly the clean 10 Hz stream's inputs
            np.testing.assert_array_equal(got.feeds[name], ref.feeds[name], err_msg=f"{name} at frame {i}")
        exact += 1
    assert exact >= 100 and exact + resampled == 150 - CFG.bev_frames


def test_clean_10hz_logs_are_unchanged_and_unflagged():
    frames = procedural_drive(40, points=300, vehicles=3, image_size=(36, 64))
    builder = InputBuilder(CFG)
    for f in frames:
        builder.push(f)
        d = builder.build().degradations
        assert d.timestamp_jitter == 0 and d.frames_resampled == 0 and not builder.resampling
    assert builder.tick == 39


def test_an_extra_frame_between_two_ticks_is_resampled_not_refused():
    frames = procedural_drive(40, points=300, vehicles=3, image_size=(36, 64))
    # 20 ms after frame 25, the ego 0.2 m further at its 10 m/s (the content of frame 25 otherwise).
    dup = dataclasses.replace(frames[25], timestamp=frames[25].timestamp + 0.02,
                              ego_pose=frames[25].ego_pose + np.array([0.2, 0.0, 0.0]))
    builder, reference = InputBuilder(CFG), InputBuilder(CFG)
    for i, f in enumerate(frames):
        builder.push(f)
        reference.push(f)
        if i == 25:
            builder.push(dup)  # 20 ms after the previous frame: once a FrameRateError
    got, ref = builder.build(), reference.build()
    assert builder.resampling and got.degradations.frames_resampled == 0  # every step fell on a frame
    for name in ("ego_past", "nbr_past", "nbr_mask"):
        np.testing.assert_allclose(got.feeds[name], ref.feeds[name], atol=1e-9)
