"""The Predictor: raw frames in, ranked trajectory mixtures out.

    from plop_runtime import Predictor

    with Predictor.from_bundle("bundle/", engine="onnxruntime", threads=2) as predictor:
        for frame in frames:                       # 10 Hz
            prediction = predictor.step(frame)     # streaming: only the newest frame is rasterised
            target = prediction.target_point(1.0)  # (2,) m, ego frame: what the controller tracks

:meth:`Predictor.step` keeps the BEV ring buffer and track histories between calls (the
preprocessing's ``InputBuilder``); :meth:`Predictor.predict` is stateless: a fresh builder is fed
the given frames, the last one is "now", and the streaming state is left untouched. Each tick is
timed (preprocessing, engine, postprocessing) and carries a :class:`HealthReport`.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .bundle import Bundle, load_bundle
from .config import AGENT_CLASSES
from .engines import Runner, create_runner
from .errors import InputError
from .frames import Frame
from .health import HealthReport
from .outputs import AgentPrediction, OutputDecoder, Prediction, seg_classes
from .stream import InputBuilder


class Predictor:
    """Runs a verified bundle on raw frames. Build it with :meth:`from_bundle`.

    Threading: a Predictor is not thread-safe. :meth:`step` mutates the streaming state, the
    preprocessing reuses its buffers and the runner records its last inference time (and, with
    ``io_binding=True``, reuses its output buffers). Either give each thread its own Predictor
    (each has its own engine session; split the cores, e.g. ``threads=1`` each on a 2-core
    computer), or share one behind a lock held for the whole ``step`` / ``predict`` call. Both are
    tested to give exactly the single-threaded results (tests/runtime/test_concurrency.py).
    """

    def __init__(self, bundle: Bundle, runner: Runner, color: str = "rgb", deadline_ms: float = 100.0) -> None:
        if not deadline_ms > 0:
            raise InputError(f"deadline_ms must be > 0, got {deadline_ms!r}")
        self.bundle = bundle
        self.config = bundle.config
        self.runner = runner
        self.color = color
        self.deadline_ms = float(deadline_ms)
        self._inputs = bundle.input_names
        cfg = self.config
        self._decoder = OutputDecoder(cfg.horizon, cfg.dt, cfg.degree)
        self._origin0 = np.zeros((1, 2))
        self._builder = self._new_builder()  # validates color before the engine is built
        self.runner.activate()

    @classmethod
    def from_bundle(cls, path: str | Path | Bundle, engine: str = "onnxruntime", threads: int = 2,
                    color: str = "rgb", deadline_ms: float = 100.0, **engine_options: Any) -> "Predictor":
        """Load and verify a bundle, build the engine session from its verified bytes.

        engine: a name in ``plop_runtime.engines.ENGINES``; engine_options go to its runner
        (e.g. ``precision_hint="bf16"`` for openvino, ``affinity=[0, 1]`` for onnxruntime).
        color: channel order of the camera frames given ("rgb" or "bgr").
        deadline_ms: the per-tick budget the health report's ``overrun`` is judged against.
        """
        bundle = path if isinstance(path, Bundle) else load_bundle(path)
        runner = create_runner(engine, bundle, threads=threads, **engine_options)
        return cls(bundle, runner, color=color, deadline_ms=deadline_ms)

    @property
    def times(self) -> np.ndarray:
        """The future time grid (T,) s."""
        return self._decoder.times

    @property
    def engine(self) -> str:
        return self.runner.name

    @property
    def frames_seen(self) -> int:
        """Frames given to step() since the start or the last reset()."""
        return self._builder.frames_seen

    def _new_builder(self) -> InputBuilder:
        return InputBuilder(self.config, color=self.color, with_neighbours=self.bundle.has_neighbours)

    # -- public API ------------------------------------------------------------------------------
    def step(self, frame: Frame, command: str | None = None) -> Prediction:
        """Streaming: add the newest frame and predict from it (command defaults to frame.command).

        Raises TimestampError for a frame not newer than the previous one and CommandError for an
        unknown command, in both cases before any state changes.
        """
        start = time.perf_counter()
        cmd = self._command(frame, command)
        self._builder.push(frame)  # TimestampError / InputError leave the builder unchanged
        inputs = self._builder.build(command=cmd)
        return self._run(inputs, cmd, float(frame.timestamp), start)

    def predict(self, frames: Sequence[Frame], command: str | None = None) -> Prediction:
        """Stateless: predict from ``frames`` (oldest first, the last is now) without touching step()'s state."""
        start = time.perf_counter()
        frames = list(frames)
        if not frames:
            raise InputError("predict needs at least one frame (the last one is the current time)")
        cmd = self._command(frames[-1], command)
        builder = self._new_builder()
        for frame in frames:
            builder.push(frame)
        inputs = builder.build(command=cmd)
        return self._run(inputs, cmd, float(frames[-1].timestamp), start)

    def reset(self) -> None:
        """Forget the streaming history (a new drive, or after a clock jump)."""
        self._builder.reset()

    def close(self) -> None:
        self.runner.deactivate()

    def __enter__(self) -> "Predictor":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals -------------------------------------------------------------------------------
    def _command(self, frame: Frame, command: str | None) -> str:
        cmd = frame.command if command is None else command
        self.config.command_index(cmd)  # CommandError naming the known commands
        return cmd

    def _run(self, inputs: Any, command: str, timestamp: float, start: float) -> Prediction:
        t_pre = time.perf_counter()
        feeds = {name: inputs.feeds[name] for name in self._inputs if name in inputs.feeds}
        out = self.runner.infer(feeds)
        t_eng = time.perf_counter()
        engine_s = self.runner.last_inference_time() or (t_eng - t_pre)

        ego = self._decoder.agents(out["ego_coef"][:1], out["ego_sigma"][:1], out["ego_pi"][:1], self._origin0,
                                   ["ego"])[0]
        neighbours = self._neighbours(out, inputs, feeds)
        seg = seg_classes(out["seg_logits"][0]) if "seg_logits" in out else None
        end = time.perf_counter()
        health = HealthReport.build(getattr(inputs, "degradations", None), preprocess_ms=1e3 * (t_pre - start),
                                    engine_ms=1e3 * engine_s, postprocess_ms=1e3 * (end - t_eng),
                                    total_ms=1e3 * (end - start), deadline_ms=self.deadline_ms)
        return Prediction(ego=ego, neighbours=neighbours, seg=seg, health=health, command=command,
                          timestamp=timestamp, times=self._decoder.times)

    def _neighbours(self, out: dict[str, np.ndarray], inputs: Any, feeds: dict[str, np.ndarray]) -> list[AgentPrediction]:
        if "nbr_coef" not in out:
            return []
        ids = np.asarray(getattr(inputs, "nbr_track_ids", np.zeros(0)), np.int64).reshape(-1)
        n = len(ids)
        if n == 0:
            return []
        mask = feeds["nbr_mask"][0] > 0.5  # (N,)
        rows = np.flatnonzero(mask)
        if len(rows) != n:
            rows = np.arange(n)
        origins = np.asarray(getattr(inputs, "nbr_positions", None), np.float64).reshape(n, 2) \
            if getattr(inputs, "nbr_positions", None) is not None else feeds["nbr_past"][0, rows, -1].astype(np.float64)
        classes = [self._class_name(c) for c in getattr(inputs, "nbr_classes", [None] * n)]
        return self._decoder.agents(out["nbr_coef"][0, rows], out["nbr_sigma"][0, rows], out["nbr_pi"][0, rows],
                                    origins, [str(int(i)) for i in ids], [int(i) for i in ids], classes)

    @staticmethod
    def _class_name(value: Any) -> str | None:
        if value is None:
            return None
        if isinstance(value, str):
            return value
        i = int(value)
        return AGENT_CLASSES[i] if 0 <= i < len(AGENT_CLASSES) else str(i)
