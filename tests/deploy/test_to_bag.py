"""``plop-data to-bag``: a drive-log dataset as ROS 2 bags, and the round trip bag <-> drive log.

The same synthetic drives are replayed from their drive logs and from their bags (MCAP with raw
images, sqlite3 with the logs' JPEGs): the frames the bag reader makes are the logs' own (sweeps,
images, commands, ids, classes and states identical; poses and boxes to float64 rounding), and the
predictions and scores of ``plop-predict --data`` and ``plop-predict --bag`` agree within the
tolerance the README states.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")

from plop_runtime.errors import DataError  # noqa: E402
from plop_runtime.geometry import wrap_angle  # noqa: E402
from plop_runtime.logs import DriveLog, list_logs  # noqa: E402
from plop_runtime.rosbag.reader import BagReader  # noqa: E402
from plop_runtime.rosbag.topics import BagTopics  # noqa: E402

RUNTIME_TESTS = str(Path(__file__).resolve().parents[1] / "runtime")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from plop_deploy.data.build import build_samples
    from plop_deploy.data.synth import synthesize

    root = tmp_path_factory.mktemp("drives")
    synthesize(root, 2, 7, frames=75, camera_size=(224, 128), progress=False)
    build_samples(root, "tiny", splits=(0.0, 0.0, 1.0), progress=False)  # both scenes in the test split
    return root


@pytest.fixture(scope="module")
def bags(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from plop_deploy.cli import data_main

    out = {}
    for storage, image in (("mcap", "raw"), ("sqlite3", "jpeg")):
        folder = tmp_path_factory.mktemp(f"bags-{storage}")
        assert data_main(["to-bag", "--data", str(dataset), "--out", str(folder), "--storage", storage,
                          "--image", image, "--no-progress"]) == 0
        out[storage] = folder
    return out


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_frames_are_the_drive_logs_frames(dataset: Path, bags: dict[str, Path], storage: str) -> None:
    logs = [DriveLog.open(p) for p in list_logs(dataset)]
    topics = BagTopics(camera=BagTopics().camera + ("/compressed" if storage == "sqlite3" else ""))
    for log in logs:
        folder = bags[storage] / log.scene
        assert (folder / "metadata.yaml").is_file() and (folder / f"{log.scene}.{'mcap' if storage == 'mcap' else 'db3'}").is_file()
        with BagReader(folder, topics) as reader:
            items = list(reader.frames())
            assert reader.scene == log.scene
        assert [i.sweep for i in items] == list(range(log.num_frames))
        for item in items:
            a, b = item.frame, log.frame(item.sweep)
            assert a.timestamp == b.timestamp and a.command == b.command
            np.testing.assert_allclose(a.ego_pose, b.ego_pose, atol=1e-12)
            np.testing.assert_array_equal(a.lidar, b.lidar)
            np.testing.assert_array_equal(a.image, b.image)
            da, db = a.detections, b.detections
            for name in ("track_id", "cls", "state"):
                np.testing.assert_array_equal(getattr(da, name), getattr(db, name))
            # positions through the map-frame round trip: equal but for 1e-13 m on coordinates that are 0 (a float64
            # residue), sizes exact
            np.testing.assert_allclose(da.box[:, [0, 1]], db.box[:, [0, 1]], rtol=0, atol=1e-9)
            np.testing.assert_array_equal(da.box[:, [3, 4]], db.box[:, [3, 4]])
            np.testing.assert_allclose(wrap_angle(da.box[:, 2] - db.box[:, 2]), 0.0, atol=1e-9)


def test_round_trip_gives_the_same_predictions_and_scores(dataset: Path, bags: dict[str, Path],
                                                          tmp_path: Path) -> None:
    """plop-predict on the drive logs and on their bags, scored by plop-eval: the same within the README's
    tolerance (matched modes within 5 cm, probabilities within 1e-3, every metric within 0.5 %)."""
    sys.path.insert(0, RUNTIME_TESTS)
    import bundle_factory

    from plop_deploy.cli import eval_main
    from plop_deploy.evaluate import _bag_entries, _ground_truth
    from plop_runtime.tools.predict_cli import main as predict_main

    if not bundle_factory._has_plop_export():
        pytest.skip("plop_export is not importable: no bundle")
    bundle = bundle_factory.make_bundle(tmp_path, variant="full")
    pred_json, pred_bags = tmp_path / "pred.json", tmp_path / "mcaps"
    assert predict_main([str(bundle), "--data", str(dataset), "--threads", "1", "--out", str(pred_json),
                         "--no-progress"]) == 0
    scenes = sorted(p for p in bags["mcap"].iterdir() if p.is_dir())
    assert predict_main([str(bundle), "--bag", *map(str, scenes), "--threads", "1", "--out", str(pred_bags),
                         "--no-progress"]) == 0
    assert sorted(p.name for p in pred_bags.iterdir()) == [f"{p.name}.predictions.mcap" for p in scenes]

    entries = json.loads(pred_json.read_text())["predictions"]
    config, truth, _ = _ground_truth(dataset, "test")
    from_bags, unscored = _bag_entries(pred_bags, dataset, truth, config)
    assert unscored == 0 and len(from_bags) == len(entries) > 10
    by_key = {(e["scene"], e["frame"], e["agent"]): e for e in from_bags}
    for e in entries:
        other = by_key[(e["scene"], e["frame"], e["agent"])]
        a, b = np.asarray(e["prediction"]), np.asarray(other["prediction"])  # (K, T, 2)
        matched = np.abs(a[:, None] - b[None]).max(axis=(2, 3)).min(axis=1)  # each mode's nearest in the other
        assert matched.max() < 0.05, e["agent"]
        np.testing.assert_allclose(np.sort(e["probabilities"]), np.sort(other["probabilities"]), atol=1e-3)

    reports = {}
    for name, source in (("json", pred_json), ("mcap", pred_bags)):
        out = tmp_path / f"eval_{name}.json"
        assert eval_main(["--data", str(dataset), "--predictions", str(source), "--json", str(out)]) == 0
        reports[name] = json.loads(out.read_text())
    for who in ("ego", "nbr"):
        a, b = reports["json"]["metrics"][who]["model"], reports["mcap"]["metrics"][who]["model"]
        assert a["count"] == b["count"] > 0
        for metric in ("minADE_12", "minFDE_12", "confADE", "confFDE", "weightFDE", "minADE_1"):
            assert b[metric] == pytest.approx(a[metric], rel=5e-3, abs=1e-4), (who, metric)
    assert reports["mcap"]["unscored"] == 0 and reports["json"]["missing"] == reports["mcap"]["missing"]


def test_to_bag_refuses_what_it_cannot_write(tmp_path: Path, dataset: Path) -> None:
    from plop_deploy.cli import data_main
    from plop_deploy.data.to_bag import log_to_bag

    assert data_main(["to-bag", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "b"), "--no-progress"]) == 2
    log = DriveLog.open(list_logs(dataset)[0])
    with pytest.raises(DataError, match="must name camera, objects and command topics"):
        log_to_bag(log, tmp_path / "b" / "x", BagTopics(camera=""))
    with pytest.raises(DataError, match=r"storage 'rosbag1': expected one of \('mcap', 'sqlite3'\)"):
        log_to_bag(log, tmp_path / "b" / "x", storage="rosbag1")
    assert not (tmp_path / "b" / "x").exists() and not list((tmp_path / "b").glob(".*"))
