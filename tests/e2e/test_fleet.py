"""Fleet replay on a real Dask LocalCluster on loopback (1-2 worker processes, bounded in time, shut down here).

Drives are mapped over the workers, each loading the bundle once; the results are the serial run's at the
same thread count, and a drive that fails is reported by name while the others complete.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest

pytest.importorskip("distributed")

RUNTIME_TESTS = str(Path(__file__).resolve().parents[1] / "runtime")
TIMEOUT_S = 300


@pytest.fixture(scope="module")
def fleet_data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    sys.path.insert(0, RUNTIME_TESTS)
    import bundle_factory

    from plop_deploy.data.build import build_samples
    from plop_deploy.data.synth import synthesize

    if not bundle_factory._has_plop_export():
        pytest.skip("plop_export is not importable: no bundle")
    root = tmp_path_factory.mktemp("fleet")
    synthesize(root / "data", 3, 11, frames=64, camera_size=(224, 128), progress=False)
    build_samples(root / "data", "tiny", splits=(0.0, 0.0, 1.0), progress=False)
    return {"root": root, "data": root / "data", "bundle": bundle_factory.make_bundle(root, variant="full")}


def test_fleet_replay_matches_serial_and_names_the_failed_drive(fleet_data: dict[str, Path], tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    from plop_runtime.tools.fleet import replay_fleet
    from plop_runtime.tools.predict_cli import main as predict_main
    from plop_runtime.tools.predict_cli import predict_dataset

    data = tmp_path / "data"
    shutil.copytree(fleet_data["data"], data)
    serial = predict_dataset(fleet_data["bundle"], data, split="test", threads=1, progress=False)
    scenes = sorted({e["scene"] for e in serial["predictions"]})
    assert len(scenes) == 3
    broken = scenes[1]
    (data / "logs" / broken / "lidar" / "000030.npy").unlink()  # the drive fails 30 frames in

    result = replay_fleet(fleet_data["bundle"], data=data, out=tmp_path / "fleet.json", split="test", threads=1,
                          workers=2, progress=False, timeout_s=TIMEOUT_S)
    assert [d.name for d in result.drives] == scenes and result.workers == 2
    assert [d.name for d in result.failed] == [broken]
    assert "lidar sweep 000030.npy is missing" in result.failed[0].error
    assert f"FAILED {broken}: DataError" in result.summary()
    # One bundle load per worker process, whatever number of drives it was given.
    assert all(d.loads == 1 for d in result.drives if d.ok)
    written = json.loads((tmp_path / "fleet.json").read_text())
    expected = [e for e in serial["predictions"] if e["scene"] != broken]
    assert written["predictions"] == expected  # bit for bit the serial entries of the drives that completed
    assert {k: v for k, v in written.items() if k != "predictions"} == {
        k: v for k, v in serial.items() if k != "predictions"}

    # The command line, on a local cluster of one worker: the failed drive alone, then with it repaired.
    for other in scenes:
        if other != broken:
            shutil.rmtree(data / "logs" / other)
    assert predict_main([str(fleet_data["bundle"]), "--data", str(data), "--workers", "1", "--out",
                         str(tmp_path / "cli.json"), "--no-progress"]) == 1
    assert "replayed 0 of 1 drives on 1 worker(s)" in (out := capsys.readouterr().out) and f"FAILED {broken}" in out
    shutil.copy(fleet_data["data"] / "logs" / broken / "lidar" / "000030.npy", data / "logs" / broken / "lidar")
    assert predict_main([str(fleet_data["bundle"]), "--data", str(data), "--workers", "1", "--out",
                         str(tmp_path / "cli.json"), "--no-progress"]) == 0
    assert "replayed 1 of 1 drives on 1 worker(s)" in capsys.readouterr().out
    assert json.loads((tmp_path / "cli.json").read_text())["predictions"] == [
        e for e in serial["predictions"] if e["scene"] == broken]


def test_fleet_replay_of_bags(fleet_data: dict[str, Path], tmp_path: Path) -> None:
    """Bags over the cluster: each worker writes its MCAP, with the serial replay's predictions."""
    pytest.importorskip("rosbags")
    from distributed import Client, LocalCluster

    from plop_deploy.data.to_bag import dataset_to_bags
    from plop_runtime import Predictor
    from plop_runtime.rosbag.predictions import read_prediction_bag
    from plop_runtime.rosbag.replay import replay_bag
    from plop_runtime.tools.fleet import FleetError, replay_fleet

    from plop_deploy.data.synth import synthesize

    synthesize(tmp_path / "short", 2, 12, frames=24, camera_size=(224, 128), progress=False)
    dataset_to_bags(tmp_path / "short", tmp_path / "bags", progress=False)
    bags = sorted(p for p in (tmp_path / "bags").iterdir() if p.is_dir())
    bags.append(tmp_path / "missing-bag")
    cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None)
    try:
        with Client(cluster, timeout=60) as client:
            result = replay_fleet(fleet_data["bundle"], bags=bags, out=tmp_path / "out", threads=1, client=client,
                                  progress=False, timeout_s=TIMEOUT_S)
    finally:
        cluster.close()
    assert [d.name for d in result.failed] == ["missing-bag"] and "not found" in result.failed[0].error
    with Predictor.from_bundle(fleet_data["bundle"], threads=1) as predictor:
        for bag in bags[:2]:
            serial = tmp_path / f"serial-{bag.name}.mcap"
            replay_bag(predictor, bag, serial)
            _, a = read_prediction_bag(serial)
            _, b = read_prediction_bag(tmp_path / "out" / f"{bag.name}.predictions.mcap")
            assert [s.stamp_ns for s in a] == [s.stamp_ns for s in b] and len(a) == 24
            for x, y in zip(a, b):
                assert [g.agent for g in x.agents] == [g.agent for g in y.agents]
                for g, h in zip(x.agents, y.agents):
                    assert (g.xy == h.xy).all() and (g.probabilities == h.probabilities).all()
    with pytest.raises(FleetError, match="give the scheduler's address"):
        replay_fleet(fleet_data["bundle"], bags=bags, out=tmp_path / "x", scheduler="localhost")
