"""Synthetic drive logs: one procedural scene per log, with lidar, camera, segmentation and tracks.

Scene ``i`` of seed ``S`` is a pure function of (S, i): its random numbers come from
``numpy.random.SeedSequence([S, i])`` (one child stream each for the layout, the traffic and the
sensor noise), so a scene does not depend on how many scenes were asked for or on ``workers``.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
from tqdm import tqdm

from plop_runtime.errors import ConfigError, DataError
from plop_runtime.frames import Detections, Frame
from plop_runtime.geometry import world_to_ego, wrap_angle
from plop_runtime.logs import DriveLogWriter

from . import palette as pal
from .roads import LAYOUTS, Layout, Solids, build_layout
from .sensors import Camera, Lidar, to_ego
from .traffic import DETECTION_RANGE, DT, Traffic

log = logging.getLogger(__name__)

# Version 2 (issue 24): the situations only the sensors reveal are staged around the ego and made visible:
# a light on its route turns yellow or red while it approaches (or turns green while it waits), a queue
# stands at a red line, its leader brakes hard, a pedestrian crosses in front; signal heads are larger
# and hang over the lane too; the ego starts before a mid-block light as it does before a junction; the
# drive log carries the ego's ground truth (truth.npz). Version 1 had none of this.
GENERATOR_VERSION = 2
# Scene-level staging (version 2): how often each situation is set up around the ego.
SIGNAL_STAGING = {"turns_red": 0.35, "red": 0.25, "turns_green": 0.25, "as_is": 0.15}
QUEUE_CARS = (0, 4)  # cars placed standing at a red line ahead of the ego (uniform integer range)
LEAD_BRAKE_P = 0.45
PED_CROSS_P = 0.25
WARMUP_STEPS = 80  # 8 s of traffic before the first frame, so queues and gaps look lived-in
SOURCE = "synthetic"
_LAMP = {"red": pal.LAMP_RED, "yellow": pal.LAMP_YELLOW, "green": pal.LAMP_GREEN}


@dataclass
class SimFrame:
    """One simulated tick: what the log records, plus ground truth for checks.

    lidar (M, 4) float32 ego frame; image (H, W, 3) RGB uint8; label (H, W) uint8 SEG_CLASSES ids;
    solids: every box the sensors saw, in the ego frame; ego_lane / ego_s: where the ego is on the lane graph.
    """

    index: int
    timestamp: float
    pose: np.ndarray  # (3,) world [x, y, yaw]
    command: str
    lidar: np.ndarray
    detections: Detections
    image: np.ndarray | None
    label: np.ndarray | None
    solids: Solids
    ego_lane: int
    ego_s: float
    truth: dict[str, float]  # Traffic.ego_truth: the ego's situation (the log's truth table)


@dataclass
class Scene:
    """A simulated scene: its layout and traffic (both advance while :attr:`frames` is consumed)."""

    scene_id: str
    layout: Layout
    traffic: Traffic
    camera: Camera
    lidar: Lidar
    frames: Iterator[SimFrame]
    staged: dict  # stage_situations: what was set up around the ego


def scene_id(seed: int, index: int) -> str:
    return f"synth-s{seed}-{index:04d}"


def _check(seed: int, scenes: int | None, frames: int, camera_size: tuple[int, int], workers: int = 1) -> None:
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    if scenes is not None and (not isinstance(scenes, (int, np.integer)) or scenes < 0):
        raise ConfigError(f"scenes must be a non-negative integer, got {scenes!r}")
    if not isinstance(frames, (int, np.integer)) or frames < 1:
        raise ConfigError(f"frames must be an integer >= 1, got {frames!r}")
    if len(tuple(camera_size)) != 2 or min(int(v) for v in camera_size) < 16:
        raise ConfigError(f"camera_size must be (width, height) with both >= 16 pixels, got {camera_size!r}")
    if not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ConfigError(f"workers must be an integer >= 1, got {workers!r}")


def simulate_scene(seed: int, index: int, frames: int = 200, camera_size: tuple[int, int] = (640, 360), *,
                   layout: str | None = None, render: bool = True) -> Scene:
    """Build scene ``index`` of ``seed``; iterate ``.frames`` to run it (``frames`` ticks at 10 Hz).

    ``layout`` forces a layout kind (one of :data:`roads.LAYOUTS`) instead of the random pick;
    ``render=False`` skips the camera (image and label are None).
    """
    _check(seed, None, frames, camera_size)
    rng_layout, rng_traffic, rng_sensor, rng_stage = (
        np.random.default_rng(s) for s in np.random.SeedSequence([int(seed), int(index)]).spawn(4))
    kinds = sorted(LAYOUTS)
    pick = kinds[int(rng_layout.integers(len(kinds)))]
    lay = build_layout(layout or pick, rng_layout)
    traffic = Traffic(lay, rng_traffic)
    traffic.populate()
    for _ in range(WARMUP_STEPS):
        traffic.step()
    traffic.place_ego(frames)
    staged = stage_situations(traffic, rng_stage, frames)
    camera = Camera(int(camera_size[0]), int(camera_size[1]))
    lidar = Lidar()
    return Scene(scene_id(seed, index), lay, traffic, camera, lidar,
                 _run(lay, traffic, camera, lidar, rng_sensor, frames, render), staged)


def stage_situations(traffic: Traffic, rng: np.random.Generator, frames: int) -> dict:
    """Set up, around the placed ego, the situations only its sensors reveal (generator version 2): the
    light on its route (:data:`SIGNAL_STAGING`, with a standing queue when it shows red), its leader's
    hard braking (:data:`LEAD_BRAKE_P`) and a pedestrian crossing ahead (:data:`PED_CROSS_P`) at a time
    inside the scene. Decisions come from ``rng`` (the scene's own staging stream); returns them."""
    kinds = list(SIGNAL_STAGING)
    kind = kinds[int(rng.choice(len(kinds), p=list(SIGNAL_STAGING.values())))]
    queue = int(rng.integers(QUEUE_CARS[0], QUEUE_CARS[1]))
    signal = traffic.stage_signal(kind)
    staged: dict = {"signal": signal, "queue": traffic.stage_queue(queue) if signal == "red" else 0, "events": []}
    span = frames * DT
    for kind, p, lo, hi in (("lead_brake", LEAD_BRAKE_P, 1.5, span - 5.0), ("ped_cross", PED_CROSS_P, 1.5, span - 6.0)):
        if rng.random() < p and hi > lo:
            t = traffic.t + float(rng.uniform(lo, hi))
            traffic.schedule(t, kind)
            staged["events"].append({"kind": kind, "t": round(t - traffic.t, 2)})
    return staged


def _run(lay: Layout, traffic: Traffic, camera: Camera, lidar: Lidar, rng: np.random.Generator, frames: int,
         render: bool) -> Iterator[SimFrame]:
    colours = lay.solids.colour.copy()
    for f in range(frames):
        for i, signal, group in lay.lamps:
            colours[i] = pal.colour("lamp", _LAMP[signal.state(group, traffic.t)])
        static = Solids(lay.solids.box, colours, lay.solids.cls, lay.solids.intensity)
        world = Solids.concat([static, traffic.vehicle_solids(), traffic.peds.solids(), traffic.crosser_solids()])
        pose = traffic.ego_pose()
        ego_frame = to_ego(world, pose)
        sweep = lidar.sweep(ego_frame, rng)
        image = label = None
        if render:
            image, label = camera.render(lay, world, pose)
        ego = traffic.vehicles[traffic.ego_id]
        command = traffic.ego_command()
        yield SimFrame(f, round(f * DT, 6), pose, command, sweep, _detections(traffic, pose), image, label,
                       ego_frame, ego.lane, ego.s, traffic.ego_truth())
        traffic.step()


def _detections(traffic: Traffic, pose: np.ndarray) -> Detections:
    ws = [w for w in traffic.others() if np.hypot(w.x - pose[0], w.y - pose[1]) <= DETECTION_RANGE]
    ws.sort(key=lambda w: w.id)
    if not ws:
        return Detections.empty()
    xy = world_to_ego(np.array([[w.x, w.y] for w in ws]), pose)
    yaw = wrap_angle(np.array([w.yaw for w in ws]) - pose[2])
    box = np.column_stack([xy, yaw, [w.length for w in ws], [w.width for w in ws]])
    return Detections(np.array([w.id for w in ws], np.int64), np.array([w.cls for w in ws], np.int64),
                      np.array([w.state for w in ws], np.int64), box)


def _prepare(folder: Path) -> None:
    if folder.exists():
        if (folder / "log.json").is_file() or not any(folder.iterdir()):
            shutil.rmtree(folder)  # an earlier log of the same scene id: replaced whole, no stale frames left
        else:
            raise DataError(f"{folder} exists and is not a drive log; move it away or choose another --out")


def write_scene(out: str | Path, seed: int, index: int, frames: int = 200,
                camera_size: tuple[int, int] = (640, 360)) -> Path:
    """Simulate scene ``index`` of ``seed`` and write it to ``out/logs/<scene_id>/``; returns that folder."""
    scene = simulate_scene(seed, index, frames, camera_size)
    folder = Path(out) / "logs" / scene.scene_id
    _prepare(folder)
    writer = DriveLogWriter(folder, scene.scene_id, SOURCE, scene.camera.intrinsics, hz=1.0 / DT)
    for fr in scene.frames:
        writer.add(Frame(fr.timestamp, fr.pose, fr.lidar, fr.detections, fr.image, fr.command), seg=fr.label,
                   truth=fr.truth)
    writer.close()
    junction = scene.layout.junctions[0].control if scene.layout.junctions else None
    meta = {"generator": "plop_deploy.data.synth", "version": GENERATOR_VERSION, "seed": int(seed), "index": int(index),
            "layout": scene.layout.kind, "junction_control": junction, "speed_limit": round(scene.layout.speed_limit, 3),
            "staged": scene.staged,
            "lidar": {"mount_z": scene.lidar.mount_z, "rings_deg": list(scene.lidar.rings_deg),
                      "azimuth_step_deg": scene.lidar.azimuth_step_deg, "max_range": scene.lidar.max_range,
                      "noise": scene.lidar.noise, "min_z": scene.lidar.min_z}}
    (folder / "synth.json").write_text(json.dumps(meta, indent=2) + "\n")
    return folder


def _write_one(args: tuple) -> Path:
    return write_scene(*args)


def synthesize(out: str | Path, scenes: int, seed: int, *, frames: int = 200, camera_size: tuple[int, int] = (640, 360),
               progress: bool = True, workers: int = 1) -> list[Path]:
    """Write ``scenes`` synthetic drive logs to ``out/logs/synth-s{seed}-{i:04d}/``; returns the folders in order.

    Each log: ``frames`` frames at 10 Hz (200 = 20 s), camera ``camera_size`` = (width, height) with
    a segmentation label per frame, lidar, detections, ego poses and commands (see
    :mod:`plop_runtime.logs`), plus ``synth.json`` (generator version, seed, layout). Writes neither
    dataset.json nor samples.
    """
    _check(seed, scenes, frames, camera_size, workers)
    out = Path(out)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    jobs = [(out, int(seed), i, int(frames), (int(camera_size[0]), int(camera_size[1]))) for i in range(int(scenes))]
    t0 = time.perf_counter()
    bar = tqdm(total=len(jobs), desc="synth scenes", unit="scene", disable=not progress)
    folders: list[Path] = []
    try:
        if workers == 1 or len(jobs) <= 1:
            for job in jobs:
                folders.append(_write_one(job))
                bar.update()
        else:
            with ProcessPoolExecutor(max_workers=int(workers)) as pool:
                for folder in pool.map(_write_one, jobs):
                    folders.append(folder)
                    bar.update()
    finally:
        bar.close()
    size = sum(p.stat().st_size for f in folders for p in f.rglob("*") if p.is_file())
    dt = time.perf_counter() - t0
    log.info("synth: %d scenes x %d frames in %.1f s (%.2f s/scene), %.1f MB under %s", len(folders), frames, dt,
             dt / max(1, len(folders)), size / 1e6, out / "logs")
    return folders
