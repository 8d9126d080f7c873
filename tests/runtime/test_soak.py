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


def test_cycled_timestamps_always_increase():
    from plop_runtime.tools.replay import procedural_drive

    frames = procedural_drive(5, points=100, vehicles=2, image_size=(8, 8))
    out = list(cycled(frames, 17))
    times = np.array([f.timestamp for f in out])
    assert len(out) == 17 and np.all(np.diff(times) > 0)
    np.testing.assert_allclose(np.diff(times), 0.1, atol=1e-9)  # one drive without a gap at the wraps
    assert out[5].ego_pose is frames[0].ego_pose  # the drive repeats


def test_short_soak_memory_bounded(folder):
    report = run_soak(SoakSettings(str(folder), steps=300, report_every=50, warmup=100, threads=1), progress=False)
    s = report["summary"]
    assert [r["step"] for r in report["intervals"]] == [50, 100, 150, 200, 250, 300]
    assert s["steps"] == 300 and s["warmup_steps"] == 100 and s["frames_cycled"] == 40
    assert s["rss_growth_mb"] < 32, s  # a leak of 100 kB per tick would already be 20 MiB here
    assert s["fds_end"] <= s["fds_start"] and s["threads_end"] <= s["threads_start"], s
    # Dropping the 2 vehicles beyond N = 10 is informational (not counted). The 40-frame loop puts the
    # car back at its start at every wrap: a pose jump the runtime flags (pose_glitch) and answers with
    # a new history (warm-up from that tick on, 19 ticks); 5 wraps fall after the warm-up.
    assert s["degraded_flags"] == {"pose_glitch": 5, "warmup": 95} and s["degraded_ticks"] == 95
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
