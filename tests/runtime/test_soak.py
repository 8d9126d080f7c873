"""Soak: the streaming runtime run for many ticks keeps memory, descriptors and threads flat.

The default suite runs a short soak (a few hundred steps, no timing assertion, RSS growth after
warm-up bounded) and proves the measurement catches a leak. The long soak (20,000 steps, the
documented command ``plop-soak BUNDLE --steps 20000``) is marked ``soak``:
``pytest -m soak tests/runtime/test_soak.py -s``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from plop_runtime.errors import ConfigError
from plop_runtime.tools.soak import SoakSettings, cycled, main, process_stats, run_soak


import test_bundle as bundles  # noqa: E402 (tests/runtime/conftest.py puts this folder on sys.path)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return bundles.make_bundle(tmp_path_factory.mktemp("soak"))


def test_process_stats_are_read():
    s = process_stats()
    assert s["rss_mb"] > 10 and s["threads"] >= 1 and (s["fds"] is None or s["fds"] >= 3)
    blob = np.ones(64 * 2**20 // 8)  # 64 MiB, touched
    assert process_stats()["rss_mb"] - s["rss_mb"] > 48
    del blob


def test_cycled_laps_are_one_continuous_drive():
    from plop_runtime.tools.replay import procedural_drive

    frames = procedural_drive(5, points=100, vehicles=2, image_size=(8, 8))  # 10 m/s along x
    out = list(cycled(frames, 17))
    times = np.array([f.timestamp for f in out])
    assert len(out) == 17 and np.all(np.diff(times) > 0)
    np.testing.assert_allclose(np.diff(times), 0.1, atol=1e-9)  # one drive without a gap at the wraps
    poses = np.array([f.ego_pose for f in out])
    np.testing.assert_allclose(poses[:, 0], np.arange(17) * 1.0, atol=1e-9)  # carried on, never sent back
    assert out[5].lidar is frames[0].lidar  # the drive's sensor data repeats
    ids = [f.detections.track_id.tolist() for f in out]
    assert ids[4] == [0, 1] and ids[5] == [2, 3] and ids[10] == [4, 5]  # each lap's vehicles are new tracks


def test_lap_joins_raise_no_pose_glitch_where_the_drive_ends_faster_than_it_starts():
    import dataclasses

    from plop_runtime.config import PLOPConfig
    from plop_runtime.stream import InputBuilder
    from plop_runtime.tools.replay import procedural_drive

    frames, pose = [], np.zeros(3)
    for i, frame in enumerate(procedural_drive(30, points=100, vehicles=2, image_size=(8, 8))):
        frames.append(dataclasses.replace(frame, ego_pose=pose.copy()))
        speed = 2.0 + 12.0 * i / 29  # 2 -> 14 m/s while turning at 0.2 rad/s
        pose += [speed * 0.1 * np.cos(pose[2]), speed * 0.1 * np.sin(pose[2]), 0.02]
    builder = InputBuilder(PLOPConfig.preset("tiny"))
    laps = list(cycled(frames, 400))
    for frame in laps:
        builder.push(frame)
        assert builder.last_pose_glitch == "", (frame.timestamp, builder.last_pose_glitch)
    assert len(laps) == 400 and builder.frames_seen == 400  # one history from start to end


def test_short_soak_memory_bounded(folder):
    report = run_soak(SoakSettings(str(folder), steps=300, report_every=50, warmup=100, threads=1), progress=False)
    s = report["summary"]
    assert [r["step"] for r in report["intervals"]] == [50, 100, 150, 200, 250, 300]
    assert s["steps"] == 300 and s["warmup_steps"] == 100 and s["frames_cycled"] == 40
    assert s["rss_growth_mb"] < 32, s  # a leak of 100 kB per tick would already be 20 MiB here
    assert s["fds_end"] <= s["fds_start"] and s["threads_end"] <= s["threads_start"], s
    # Dropping the 2 vehicles beyond N = 10 is informational (not counted), and so are the new tracks
    # of each lap. The laps are one drive (cycled): no pose_glitch at the 7 wraps, no warm-up again.
    assert s["degraded_flags"] == {} and s["degraded_ticks"] == 0, s
    assert s["flat"] is (s["rss_growth_mb"] <= 16.0)
    print(f"\nshort soak: {s}")


def test_a_leak_is_reported_as_not_flat(folder, monkeypatch):
    from plop_runtime.predictor import Predictor

    kept = []
    real_step = Predictor.step

    def leaky_step(self, frame, command=None):
        kept.append(np.ones(2**18))  # 2 MiB per tick, touched
        return real_step(self, frame, command)

    monkeypatch.setattr(Predictor, "step", leaky_step)
    report = run_soak(SoakSettings(str(folder), steps=90, report_every=30, warmup=30, cycle=25, threads=1),
                      progress=False)
    # 120 MiB leaked after the baseline; part may land in heap memory already resident.
    assert report["summary"]["rss_growth_mb"] > 48 and report["summary"]["flat"] is False


def test_cli_with_drive_logs_and_json(folder, tmp_path, capsys):
    from plop_runtime.logs import DriveLogWriter
    from plop_runtime.tools.replay import procedural_drive

    writer = DriveLogWriter(tmp_path / "data" / "logs" / "drive", scene="drive", source="test", camera={"fov_deg": 70})
    for frame in procedural_drive(24, points=2000, vehicles=4, image_size=(90, 160)):
        writer.add(frame)
    writer.close()
    out = tmp_path / "soak.json"
    code = main([str(folder), "--data", str(tmp_path / "data"), "--steps", "60", "--report-every", "20",
                 "--warmup", "10", "--threads", "1", "--json", str(out), "--no-progress"])
    printed = capsys.readouterr().out
    assert code in (0, 1)
    report = json.loads(out.read_text())
    assert report["settings"]["data"] == str(tmp_path / "data") and report["summary"]["frames_cycled"] == 24
    assert code == (0 if report["summary"]["flat"] else 1)
    assert printed.count("step ") >= 3 and "60 steps in" in printed and "RSS" in printed


def test_cli_errors(folder, tmp_path, capsys):
    assert main([str(tmp_path / "nope"), "--steps", "5", "--warmup", "0", "--no-progress"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main([str(folder), "--steps", "0"]) == 2
    assert "steps must be >= 1" in capsys.readouterr().err
    with pytest.raises(ConfigError, match=r"warmup must be in 0..steps-1 \(9\), got 10"):
        SoakSettings(str(folder), steps=10, warmup=10)


@pytest.mark.soak
def test_long_soak(folder):
    """The documented soak: 20,000 steps at full speed; memory, descriptors and threads flat."""
    report = run_soak(SoakSettings(str(folder), steps=20000, report_every=1000), progress=True,
                      on_report=lambda r: print(r, flush=True))
    s = report["summary"]
    print(s)
    assert s["flat"], s
    assert "pose_glitch" not in s["degraded_flags"], s  # the lap joins are no teleports
