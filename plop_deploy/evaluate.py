"""Score a checkpoint (or a predictions file) on a dataset split, beside the constant-velocity baseline.

The report holds every metric of ``plop_runtime.metrics`` for ego and neighbours separately, for
the model and for constant velocity, overall and by number of agents in the scene, and a text
table of the headline ones.

Predictions file (what ``plop-predict`` writes and :func:`evaluate_predictions` reads): a JSON list,
one entry per agent and sample, in the style of a nuScenes prediction submission, either bare or
as the ``"predictions"`` list of a ``{"format": "plop-predictions", ...}`` object (plop-predict's form)::

    [{"scene": "scene-0001",          # the scene (drive log) name
      "frame": 42,                    # the frame index in that drive log at which it predicts ("now")
      "agent": "ego" | "17",          # "ego" or the neighbour's track id, as a string
      "probabilities": [K floats],    # mode weights
      "prediction": [K][T][2]},       # mode means at t = dt .. T dt, metres, in the ego frame at "now":
     ...]                             #   ego: positions relative to the ego now (the origin);
                                      #   neighbours: absolute ego-frame positions (NOT relative to
                                      #   the neighbour), i.e. its current position + its offsets.

Modes may come in any order (they are ranked by probability here) and K may differ from the
model's; T must be the dataset's horizon. An entry whose (scene, frame, agent) has no ground
truth in the split is an error. A ground-truth agent without an entry counts as a failure: it is
scored as if predicted to stay where it is (every distance metric) and as missed at every k with a
wrong top mode, and the report counts such agents under "missing".

The file may also be the MCAP ``plop-predict --bag`` writes (or a folder of them): its scene is the one
the bag recorded (``plop-data to-bag``'s drive info), each predicted sweep is matched to the drive
log's frame of the same stamp, and the Autoware paths are put back on the model's time grid in that
frame's ego frame (:func:`plop_runtime.rosbag.predictions.to_ego_frame`). Only the sample frames are
scored; an agent predicted there without ground truth (the bag path predicts every tracked vehicle
of every sweep) is counted under "unscored", not refused.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from plop_runtime.config import PLOPConfig
from plop_runtime.errors import DataError, DataFileError, InputError
from plop_runtime.files import read_regular
from plop_runtime.samples import check_sample_config, config_sample_key, read_json
from plop_runtime.spec import ABLATIONS, ablate

from .checkpoint import load_checkpoint
from .data.dataset import collate, model_inputs
from .loss import LossConfig, plop_loss
from .metrics import TrajectoryEvaluator
from .model import PLOP


def open_split(data_dir: str | Path, split: str, config: PLOPConfig) -> Dataset:
    """The PLOPDataset of ``split`` built for ``config``'s image size, checked to fit ``config``.

    SampleMismatchError (a DataError) when the samples were built with preprocessing
    (``plop_runtime.samples.SAMPLE_GEOMETRY``) that the config does not share.
    """
    from .data.dataset import PLOPDataset

    dataset = PLOPDataset(data_dir, split, config_sample_key(config))
    check_sample_config(dataset.config, config, data_dir)
    return dataset


@torch.no_grad()
def score_dataset(model: PLOP, dataset: Dataset, config: PLOPConfig, *, batch_size: int, num_workers: int = 0,
                  progress: bool = False, desc: str = "eval", loss_config: LossConfig | None = None,
                  ablated: dict[str, TrajectoryEvaluator] | None = None) -> tuple[TrajectoryEvaluator, dict[str, float]]:
    """Run ``model`` over ``dataset``; returns the filled evaluator and the mean losses per sample.

    ``ablated``: evaluators keyed by names of :data:`plop_runtime.spec.ABLATIONS`, each filled with the
    same samples scored with that input replaced by its neutral value (ground truth, masks and strata
    unchanged).
    """
    from tqdm import tqdm

    ablated = {} if ablated is None else ablated
    for name in ablated:
        if name not in ABLATIONS:
            raise InputError(f"unknown ablation {name!r}; choose from {sorted(ABLATIONS)}")
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    evaluator = TrajectoryEvaluator(config)
    totals: dict[str, float] = {}
    seen = 0
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers, collate_fn=collate)
    for batch in tqdm(loader, desc=desc, disable=not progress, leave=False):
        inputs = model_inputs(batch, device)
        outputs = model(**inputs)
        batch = {k: v.to(device) for k, v in batch.items() if isinstance(v, torch.Tensor)}
        losses = plop_loss(outputs, batch, config, loss_config)
        n = len(batch["command"])
        for key, value in losses.items():
            totals[key] = totals.get(key, 0.0) + float(value) * n
        seen += n
        evaluator.add_batch(outputs, batch)
        for name, ev in ablated.items():
            ev.add_batch(model(**ablate(inputs, name)), batch)
    model.train(was_training)
    return evaluator, {k: v / max(seen, 1) for k, v in totals.items()}


def _strict(value: Any) -> Any:
    # NaN (a metric over no agent) becomes null: strict JSON readers refuse NaN tokens.
    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(v) for v in value]
    return None if isinstance(value, float) and value != value else value


def write_report(path: str | Path, report: dict) -> Path:
    """Write a report dict as strict JSON (NaN as null)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_strict(report), indent=2, sort_keys=True, allow_nan=False) + "\n")
    return path


def evaluate(data_dir: str | Path, checkpoint: str | Path, *, split: str = "test", batch_size: int = 16,
             json_out: str | Path | None = None, plot: str | Path | None = None, num_workers: int = 0,
             progress: bool = True, ablate: tuple[str, ...] | list[str] = ()) -> dict[str, Any]:
    """Metrics of ``checkpoint`` on ``split`` of the dataset at ``data_dir``, beside the CV and CA baselines,
    overall, by situation stratum and by number of agents.

    Returns {"checkpoint", "split", "samples", "step", "metrics": TrajectoryEvaluator.summary(),
    "loss": mean losses, "table": text}. json_out: write that report as JSON; plot: a PNG grid of
    predictions (:func:`plop_deploy.plots.plot_samples`) and the per-stratum chart (``<stem>_strata.png``).
    ablate: names of :data:`plop_runtime.spec.ABLATIONS` ("camera", "bev", "neighbours"): the same samples
    scored with each input replaced by its neutral value; the report's "ablations" holds each one's
    metrics and its change against the intact inputs per stratum (:func:`ablation_changes`).
    """
    model, meta = load_checkpoint(checkpoint)
    config = meta["config"]
    dataset = open_split(data_dir, split, config)
    if len(dataset) == 0:
        raise DataError(f"split {split!r} of {data_dir} has no samples; choose another --split")
    ablated = {name: TrajectoryEvaluator(config) for name in ablate}
    evaluator, losses = score_dataset(model, dataset, config, batch_size=batch_size, num_workers=num_workers,
                                      progress=progress, desc=f"eval {split}", ablated=ablated)
    report: dict[str, Any] = {"checkpoint": str(checkpoint), "data": str(data_dir), "split": split,
                              "samples": len(dataset), "step": meta.get("step"), "config": config.name,
                              "metrics": evaluator.summary(), "loss": losses, "table": evaluator.table()}
    if ablate:
        summaries = {name: ev.summary() for name, ev in ablated.items()}
        report["ablations"] = {"inputs": {n: ABLATIONS[n].doc for n in summaries},
                               "metrics": summaries, "changes": ablation_changes(report["metrics"], summaries)}
        report["table"] += "\n\n" + ablation_table(report["ablations"]["changes"])
    if json_out is not None:
        report["json"] = str(write_report(json_out, report))
    if plot is not None:
        from .plots import plot_samples, plot_strata, reliability_path, strata_path

        report["plot"] = str(plot_samples(model, dataset, config, plot))
        report["reliability_plot"] = str(_reliability(report["metrics"], reliability_path(plot)))
        report["strata_plot"] = str(plot_strata(report["metrics"], strata_path(plot)))
    return report


# The figures an ablation is judged by: the top mode (followed by the car) and the best of K.
ABLATION_METRICS = ("confADE", "minADE_{K}")


def ablation_changes(intact: dict, ablated: dict[str, dict]) -> dict:
    """Relative change (ablated / intact - 1) of :data:`ABLATION_METRICS`, per ablation, agent kind and
    stratum ("all" plus each ``by_stratum`` entry): {ablation: {who: {stratum: {metric: change}}}}."""
    k = intact["ks"][-1]
    metrics = [m.format(K=k) for m in ABLATION_METRICS]
    out: dict = {}
    for name, summ in ablated.items():
        for who in ("ego", "nbr"):
            strata = {"all": (intact[who]["model"], summ[who]["model"])}
            for stratum, sources in intact[who].get("by_stratum", {}).items():
                other = summ[who].get("by_stratum", {}).get(stratum)
                if other is not None:
                    strata[stratum] = (sources["model"], other["model"])
            out.setdefault(name, {})[who] = {
                stratum: {"count": a.get("count"), **{m: _change(a.get(m), b.get(m)) for m in metrics}}
                for stratum, (a, b) in strata.items()}
    return out


def _change(before: float | None, after: float | None) -> float:
    if before is None or after is None or not before == before or not after == after or before == 0:
        return float("nan")
    return after / before - 1.0


def ablation_table(changes: dict) -> str:
    """Text tables of :func:`ablation_changes`: one per agent kind, rows = strata, a column per ablation and
    metric, values in percent (+ = worse without that input)."""
    from .metrics import format_table

    parts = []
    for who in ("ego", "nbr"):
        columns: dict[str, dict[str, float]] = {}
        rows: list[str] = []
        for name, per_who in changes.items():
            for stratum, values in per_who.get(who, {}).items():
                if stratum not in rows:
                    rows.append(stratum)
                for metric, value in values.items():
                    if metric != "count":
                        columns.setdefault(f"{name} {metric} %", {})[stratum] = 100.0 * value
        if columns:
            parts.append(format_table(columns, rows, row_head="stratum", digits=1,
                                      title=f"{'Ego' if who == 'ego' else 'Neighbours'}: change without each input "
                                            "(%, + = worse; each input set to its neutral value)"))
    return "\n\n".join(parts)


def _reliability(metrics: dict, out: Path) -> Path:
    from .plots import plot_reliability

    return plot_reliability({who: metrics[who]["calibration"] for who in ("ego", "nbr")}, out)


TRACK_ID_FIELD = "nbr_track_id"  # (N,) int64 per sample, -1 where no neighbour: matches "agent" entries
SITUATION_FIELD = "situation"  # uint8 per sample, the strata bits (plop_deploy.data.situations); absent in old sets
_TRUTH_FIELDS = ("ego_past", "ego_future", "ego_future_mask", "nbr_past", "nbr_mask", "nbr_future",
                 "nbr_future_mask", "scene", "frame", "command")


def _scene_names(data_dir: Path, split: str) -> list[str]:
    meta_path = data_dir / "dataset.json"
    try:
        return list(read_json(meta_path, "dataset.json")["splits"][split])
    except (KeyError, TypeError) as exc:
        raise DataError(f"{meta_path}: cannot read the scene list of split {split!r} ({exc}); "
                        "rebuild with `plop-data build`") from None


def _ground_truth(data_dir: str | Path, split: str) -> tuple[PLOPConfig, dict[tuple[str, int, str], dict], bool]:
    """(config, truth, has neighbour ids); truth maps (scene, frame, agent) -> {"future" (T, 2) relative
    to the agent now, "mask" (T,), "past" (P, 2) absolute ego frame, "group": agents in the scene}."""
    from plop_runtime.samples import SampleReader

    data_dir = Path(data_dir)
    # Any sample set of the dataset holds the same futures; the image size does not matter here.
    sets = sorted(p.name for p in (data_dir / "samples").glob("*") if (p / "config.json").is_file())
    reader = SampleReader(data_dir, split, sets[0] if sets else None)
    names = _scene_names(data_dir, split)
    has_ids = TRACK_ID_FIELD in reader.fields
    fields = list(_TRUTH_FIELDS) + ([TRACK_ID_FIELD] if has_ids else []) + (
        [SITUATION_FIELD] if SITUATION_FIELD in reader.fields else [])
    table: dict[tuple[str, int, str], dict] = {}
    for batch in reader.iter_batches(256, fields):
        for b in range(len(batch["frame"])):
            scene, frame = names[int(batch["scene"][b])], int(batch["frame"][b])
            present = batch["nbr_mask"][b] > 0.5  # (N,)
            group = 1 + int(present.sum())
            table[(scene, frame, "ego")] = {"future": batch["ego_future"][b].astype(np.float64),
                                            "mask": batch["ego_future_mask"][b].astype(np.float64),
                                            "past": batch["ego_past"][b].astype(np.float64), "group": group,
                                            "command": int(batch["command"][b]),
                                            "situation": (int(batch[SITUATION_FIELD][b]) if SITUATION_FIELD in batch
                                                          else None)}
            for j in np.flatnonzero(present) if has_ids else ():
                table[(scene, frame, str(int(batch[TRACK_ID_FIELD][b, j])))] = {
                    "future": batch["nbr_future"][b, j].astype(np.float64),
                    "mask": batch["nbr_future_mask"][b, j].astype(np.float64),
                    "past": batch["nbr_past"][b, j].astype(np.float64), "group": group}
    return reader.config, table, has_ids


def _add_truth(evaluator: TrajectoryEvaluator, key: tuple[str, int, str], gt: dict, pred: np.ndarray,
               prob: np.ndarray, *, failed: bool) -> None:
    """Score one agent; pred (K, T, 2) relative to its current position."""
    origin = gt["past"][-1]  # ego: (0, 0); neighbour: its current ego-frame position
    ego = key[2] == "ego"
    situation = gt.get("situation") if ego else None
    evaluator.add_agents("ego" if ego else "nbr", pred[None], prob[None], gt["future"][None], gt["mask"][None],
                         (gt["past"] - origin)[None], np.array([gt["group"]]), failed=np.array([failed]),
                         commands=np.array([gt["command"]]) if ego else None,
                         situations=None if situation is None else np.array([situation]))


def evaluate_predictions(predictions_json: str | Path, data_dir: str | Path, split: str = "test",
                         reliability_plot: str | Path | None = None) -> dict[str, Any]:
    """Score a predictions file (layout in the module docstring) against ``split`` of ``data_dir``.

    Returns {"predictions", "split", "entries", "missing": {"ego", "nbr", "policy"}, "metrics", "table"}
    with the constant-velocity baseline computed on the same agents (agents without a prediction
    included, as failures). reliability_plot: write the reliability diagram of the weights there.
    """
    path = Path(predictions_json)
    if not path.exists() and not path.is_symlink():
        raise DataError(f"predictions file {path} not found")
    unscored = None
    if path.suffix == ".mcap" or path.is_dir():
        config, truth, has_ids = _ground_truth(data_dir, split)
        entries, unscored = _bag_entries(path, Path(data_dir), truth, config)
    else:
        try:
            entries = json.loads(read_regular(path, "predictions file", DataFileError, DataError))
        except (ValueError, RecursionError) as exc:
            raise DataError(f"predictions file {path} is not valid JSON: {exc}") from None
        if isinstance(entries, dict) and entries.get("format") == "plop-predictions":
            entries = entries.get("predictions")  # the plop-predict wrapper: bundle, engine, then the entries
        if not isinstance(entries, list):
            raise DataError(f"predictions file {path} must hold a JSON list of entries (or a plop-predictions object), "
                            f"found {type(entries).__name__}")
        config, truth, has_ids = _ground_truth(data_dir, split)
    evaluator = TrajectoryEvaluator(config)
    scored: set[tuple[str, int, str]] = set()
    for i, entry in enumerate(entries):
        try:
            key = (str(entry["scene"]), int(entry["frame"]), str(entry["agent"]))
            prob = np.asarray(entry["probabilities"], np.float64)  # (K,)
            pred = np.asarray(entry["prediction"], np.float64)  # (K, T, 2)
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"{path} entry {i}: expected keys scene, frame, agent, probabilities, prediction "
                            f"({exc})") from None
        if key not in truth and key[2] != "ego" and not has_ids:
            raise DataError(f"{path} entry {i}: neighbour predictions need the samples' {TRACK_ID_FIELD!r} field, "
                            "which this sample set lacks; rebuild the samples with a plop-deploy that stores it")
        if key not in truth:
            raise DataError(f"{path} entry {i}: no ground truth for scene {key[0]!r} frame {key[1]} agent "
                            f"{key[2]!r} in split {split!r}")
        if key in scored:
            raise DataError(f"{path} entry {i}: duplicate prediction for {key}")
        gt = truth[key]
        horizon = len(gt["future"])
        if pred.ndim != 3 or pred.shape[1:] != (horizon, 2) or prob.shape != pred.shape[:1]:
            raise InputError(f"{path} entry {i}: expected prediction [K][{horizon}][2] and probabilities [K], "
                             f"got {list(pred.shape)} and {list(prob.shape)}")
        scored.add(key)
        _add_truth(evaluator, key, gt, pred - gt["past"][-1], prob, failed=False)
    missing = [k for k, v in truth.items() if k not in scored and v["mask"].any()]
    num_modes = max((len(e["probabilities"]) for e in entries[:1]), default=1)
    for key in missing:
        # No prediction: stationary modes (the agent's current position), uniform weights, a failure.
        gt = truth[key]
        _add_truth(evaluator, key, gt, np.zeros((num_modes, len(gt["future"]), 2)), np.full(num_modes, 1.0 / num_modes),
                   failed=True)
    report: dict[str, Any] = {
        "predictions": str(path), "data": str(data_dir), "split": split, "entries": len(entries),
        "missing": {"ego": sum(k[2] == "ego" for k in missing), "nbr": sum(k[2] != "ego" for k in missing),
                    "policy": "scored as stationary and counted as missed"},
        "metrics": evaluator.summary(), "table": evaluator.table(model_name="pred")}
    if unscored is not None:
        report["unscored"] = unscored
    if reliability_plot is not None:
        report["reliability_plot"] = str(_reliability(report["metrics"], Path(reliability_plot)))
    return report


def _bag_entries(path: Path, data_dir: Path, truth: dict[tuple[str, int, str], dict], config: PLOPConfig
                 ) -> tuple[list[dict[str, Any]], int]:
    """Predictions entries (the JSON form) from a predictions MCAP or a folder of them, at the frames with
    ground truth; and how many agents predicted there had none."""
    from plop_runtime.logs import DriveLog
    from plop_runtime.rosbag.predictions import read_prediction_bag, to_ego_frame

    files = sorted(path.glob("*.mcap")) if path.is_dir() else [path]
    if not files:
        raise DataError(f"{path} holds no .mcap predictions file")
    scored_frames = {(scene, frame) for scene, frame, _ in truth}
    horizon = next(iter(truth.values()))["future"].shape[0] if truth else config.horizon
    times = config.dt * np.arange(1, horizon + 1, dtype=np.float64)  # (T,) the scored grid
    entries: list[dict[str, Any]] = []
    unscored = 0
    for file in files:
        info, sweeps = read_prediction_bag(file)
        scene = str(info.get("scene"))
        folder = data_dir / "logs" / scene
        if not (folder / "log.json").is_file():
            raise DataError(f"{file}: its scene {scene!r} has no drive log under {data_dir}/logs; score it against "
                            "the dataset the bag was made from (plop-data to-bag)")
        stamps = np.round(DriveLog.open(folder).timestamp * 1e9).astype(np.int64)  # (F,) ns
        for sweep in sweeps:
            i = int(np.searchsorted(stamps, sweep.stamp_ns))
            frame = next((j for j in (i - 1, i) if 0 <= j < len(stamps) and abs(stamps[j] - sweep.stamp_ns) <= 1000),
                         None)  # the same stamp, to a microsecond
            if frame is None or (scene, frame) not in scored_frames:
                continue
            for agent, probabilities, xy in to_ego_frame(sweep, times, f"{file} at {sweep.stamp_ns} ns"):
                if (scene, frame, agent) not in truth:
                    unscored += 1
                    continue
                entries.append({"scene": scene, "frame": frame, "agent": agent, "probabilities": probabilities,
                                "prediction": xy})
    return entries, unscored
