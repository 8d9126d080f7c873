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

Every public entry point validates its arguments (a wrong type or value is an ``InputError``
naming the argument, never an AttributeError or TypeError from deep inside); the engine's
outputs are checked on every tick (:func:`plop_runtime.outputs.check_outputs`) and what fails
is flagged, never returned as healthy.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from .bundle import Bundle, check_release_expiry, load_bundle, release_state
from .config import AGENT_CLASSES
from .engines import Runner, create_runner
from .errors import CommandError, FeedError, InputError, SignatureError
from .frames import Frame
from .health import HealthReport
from .outputs import AgentPrediction, OutputDecoder, Prediction, check_outputs, seg_classes
from .plausibility import PoseLimits
from .stream import InputBuilder, ModelInputs

MAX_PREDICT_FRAMES = 10_000  # frames one stateless predict() call replays


class Predictor:
    """Runs a verified bundle on raw frames. Build it with :meth:`from_bundle`.

    Threading: a Predictor is not thread-safe. :meth:`step` mutates the streaming state, the
    preprocessing reuses its buffers and the runner records its last inference time (and, with
    ``io_binding=True``, reuses its output buffers). Either give each thread its own Predictor
    (each has its own engine session; split the cores, e.g. ``threads=1`` each on a 2-core
    computer), or share one behind a lock held for the whole ``step`` / ``predict`` call. Both are
    tested to give exactly the single-threaded results (tests/runtime/test_concurrency.py).
    """

    def __init__(self, bundle: Bundle, runner: Runner, color: str = "rgb", deadline_ms: float = 100.0,
                 pose_limits: PoseLimits | None = None) -> None:
        if not isinstance(bundle, Bundle):
            raise InputError(f"bundle must be a plop_runtime.bundle.Bundle (from load_bundle), got {type(bundle).__name__}")
        if not isinstance(runner, Runner):
            raise InputError(f"runner must be a plop_runtime.engines.Runner, got {type(runner).__name__}")
        if (isinstance(deadline_ms, bool) or not isinstance(deadline_ms, (int, float))
                or not math.isfinite(deadline_ms) or not deadline_ms > 0):
            raise InputError(f"deadline_ms must be a finite number of milliseconds > 0, got {deadline_ms!r}")
        self.bundle = bundle
        self.pose_limits = pose_limits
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
                    color: str = "rgb", deadline_ms: float = 100.0, trusted_keys: Iterable[Any] | None = None,
                    pose_limits: PoseLimits | None = None, state_file: str | os.PathLike | None = None,
                    now: Any = None, **engine_options: Any) -> "Predictor":
        """Load and verify a bundle, build the engine session from its verified bytes.

        engine: a name in ``plop_runtime.engines.ENGINES``; engine_options go to its runner
        (e.g. ``precision_hint="bf16"`` for openvino, ``affinity=[0, 1]`` for onnxruntime).
        color: channel order of the camera frames given ("rgb" or "bgr").
        deadline_ms: the per-tick budget the health report's ``overrun`` is judged against.
        trusted_keys: Ed25519 public keys; when given, an unsigned or wrongly signed bundle is a
        SignatureError (see :func:`plop_runtime.bundle.load_bundle`). A Bundle passed in was
        verified against the key set it carries (``trusted_key_ids``); with any other key set it
        is verified again from its folder (and must be the same bundle there), never trusted as is.
        pose_limits: the ego-motion bounds behind the ``pose_glitch`` flag (default PoseLimits()).
        state_file / now: the release checks (:mod:`plop_runtime.release`, with trusted_keys): a
        bundle older than the last one accepted is a RollbackError, one past its signed expiry
        at ``now`` (default this computer's clock) an ExpiredBundleError; the state file records
        this bundle only once the engine has accepted it (the probe inference passed).
        """
        if isinstance(path, Bundle):
            bundle = cls._verified_for(path, trusted_keys, now)
        elif isinstance(path, (str, os.PathLike)):
            bundle = load_bundle(path, trusted_keys=trusted_keys, now=now)
        else:
            raise InputError(f"path must be a bundle folder (str or Path) or a Bundle, got {type(path).__name__}")
        if not isinstance(engine, str):
            raise InputError(f"engine must be an engine name (str), got {type(engine).__name__}")
        state = None
        if state_file is not None:
            state = release_state(state_file, bundle)
            state.check(bundle.release, bundle.manifest_sha256, f"bundle {bundle.path}")
        runner = create_runner(engine, bundle, threads=threads, **engine_options)
        predictor = cls(bundle, runner, color=color, deadline_ms=deadline_ms, pose_limits=pose_limits)
        if state is not None:
            try:
                state.record(bundle.release, bundle.manifest_sha256, bundle.signed_by)
            except BaseException:
                predictor.close()
                raise
        return predictor

    @staticmethod
    def _verified_for(bundle: Bundle, trusted_keys: Iterable[Any] | None, now: Any) -> Bundle:
        """``bundle`` if it was verified against exactly ``trusted_keys`` (or none are asked for); else the
        same bundle verified again from its folder with these keys (SignatureError when it fails or the
        folder now holds another bundle)."""
        if trusted_keys is None:
            return bundle
        from .signing import trusted_key_ids

        wanted = frozenset(trusted_key_ids(trusted_keys))
        if bundle.trusted_key_ids == wanted:
            check_release_expiry(bundle, now)
            return bundle
        again = load_bundle(bundle.path, trusted_keys=trusted_keys, now=now)
        if again.manifest_sha256 != bundle.manifest_sha256 or again.sha256 != bundle.sha256:
            raise SignatureError(f"the Bundle given was loaded from {bundle.path}, which now holds another bundle "
                                 f"(plop.json sha256 {again.manifest_sha256[:16]}..., the Bundle's "
                                 f"{bundle.manifest_sha256[:16] or 'unknown'}...); load it again with these "
                                 f"trusted_keys")
        return again

    @property
    def times(self) -> np.ndarray:
        """The future time grid (T,) s."""
        return self._decoder.times

    @property
    def engine(self) -> str:
        return self.runner.name

    @property
    def frames_seen(self) -> int:
        """Frames in the current history: since the start, the last reset() or the last pose glitch."""
        return self._builder.frames_seen

    def _new_builder(self) -> InputBuilder:
        return InputBuilder(self.config, color=self.color, with_neighbours=self.bundle.has_neighbours,
                            pose_limits=self.pose_limits)

    # -- public API ------------------------------------------------------------------------------
    def step(self, frame: Frame, command: str | None = None) -> Prediction:
        """Streaming: add the newest frame and predict from it (command defaults to frame.command).

        Raises TimestampError for a frame not newer than the previous one and CommandError for an
        unknown command, in both cases before any state changes.
        """
        start = time.perf_counter()
        cmd = self._command(frame, command, "frame")
        self._builder.push(frame)  # TimestampError / InputError leave the builder unchanged
        inputs = self._builder.build(command=cmd)
        return self._run(inputs, cmd, float(frame.timestamp), start)

    def predict(self, frames: Sequence[Frame], command: str | None = None) -> Prediction:
        """Stateless: predict from ``frames`` (oldest first, the last is now) without touching step()'s state."""
        start = time.perf_counter()
        if isinstance(frames, Frame) or not isinstance(frames, (list, tuple)):
            raise InputError(f"predict takes a list of Frames (oldest first), got {type(frames).__name__}; for one "
                             f"frame pass [frame], or use step(frame) to stream")
        if not frames:
            raise InputError("predict needs at least one frame (the last one is the current time)")
        if len(frames) > MAX_PREDICT_FRAMES:
            raise InputError(f"predict got {len(frames)} frames, more than {MAX_PREDICT_FRAMES}; only the last "
                             f"{self._builder._forget_after} ticks matter, pass those")
        for i, frame in enumerate(frames):
            if not isinstance(frame, Frame):
                raise InputError(f"frames[{i}] must be a plop_runtime.Frame, got {type(frame).__name__}")
        cmd = self._command(frames[-1], command, "frames[-1]")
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
    def _command(self, frame: Frame, command: str | None, what: str) -> str:
        if not isinstance(frame, Frame):
            raise InputError(f"{what} must be a plop_runtime.Frame, got {type(frame).__name__}")
        cmd = frame.command if command is None else command
        if not isinstance(cmd, str):
            raise CommandError(f"unknown command {cmd!r} (a {type(cmd).__name__}, not a string); expected one of "
                               f"{list(self.config.commands)}")
        self.config.command_index(cmd)  # CommandError naming the known commands
        return cmd

    def _run(self, inputs: ModelInputs, command: str, timestamp: float, start: float) -> Prediction:
        t_pre = time.perf_counter()
        feeds = {name: inputs.feeds[name] for name in self._inputs if name in inputs.feeds}
        out = self.runner.infer(feeds)  # names, dtypes and shapes checked against plop.json
        t_eng = time.perf_counter()
        engine_s = self.runner.last_inference_time() or (t_eng - t_pre)

        ego_bad, ego_problems = check_outputs(out["ego_coef"][:1], out["ego_sigma"][:1], out["ego_pi"][:1])
        nbr, nbr_bad, nbr_problems = self._neighbours(out, inputs)
        # The ego and the kept neighbours ranked and sampled in one vectorised call.
        coef, sigma, pi, origins = out["ego_coef"][:1], out["ego_sigma"][:1], out["ego_pi"][:1], self._origin0
        names, track_ids, classes = ["ego"], [None], [None]
        if nbr is not None:
            coef, sigma, pi = (np.concatenate([coef, nbr[0]]), np.concatenate([sigma, nbr[1]]),
                               np.concatenate([pi, nbr[2]]))
            origins = np.concatenate([origins, nbr[3]])
            names, track_ids, classes = names + nbr[4], track_ids + nbr[5], classes + nbr[6]
        agents = self._decoder.agents(coef, sigma, pi, origins, names, track_ids, classes)
        ego, neighbours = agents[0], agents[1:]
        seg = seg_classes(out["seg_logits"][0]) if "seg_logits" in out else None
        end = time.perf_counter()
        problems = [f"ego: {p}" for p in ego_problems] + [f"neighbours: {p}" for p in nbr_problems]
        health = HealthReport.build(inputs.degradations, preprocess_ms=1e3 * (t_pre - start),
                                    engine_ms=1e3 * engine_s, postprocess_ms=1e3 * (end - t_eng),
                                    total_ms=1e3 * (end - start), deadline_ms=self.deadline_ms,
                                    output_flags={"ego_output_invalid": int(ego_bad[0]), "nbr_output_invalid": nbr_bad},
                                    output_problems=problems)
        return Prediction(ego=ego, neighbours=neighbours, seg=seg, health=health, command=command,
                          timestamp=timestamp, times=self._decoder.times)

    def _neighbours(self, out: dict[str, np.ndarray], inputs: ModelInputs) -> tuple[tuple | None, int, list[str]]:
        """The real neighbours' raw outputs (feed rows 0..n-1), those failing the output checks dropped.

        Returns ((coef, sigma, pi, origins, names, track ids, classes) of the kept rows, or None
        when there are none; the number dropped as invalid; problems). Raises FeedError when the
        selection and the feeds disagree (an internal inconsistency, never papered over).
        """
        if "nbr_coef" not in out:
            return None, 0, []
        ids = inputs.nbr_track_ids
        n = len(ids)
        if n == 0:
            return None, 0, []
        mask = inputs.feeds["nbr_mask"][0] > 0.5  # (N,)
        rows = np.flatnonzero(mask)
        if not np.array_equal(rows, np.arange(n)):
            raise FeedError(f"the neighbour selection ({n} track ids) disagrees with nbr_mask (rows {rows.tolist()} "
                            f"set); the preprocessing must put the n real neighbours in rows 0..n-1")
        if inputs.nbr_positions.shape != (n, 2) or inputs.nbr_classes.shape != (n,):
            raise FeedError(f"neighbour positions {inputs.nbr_positions.shape} / classes {inputs.nbr_classes.shape} "
                            f"disagree with the {n} track ids selected")
        coef, sigma, pi = out["nbr_coef"][0, :n], out["nbr_sigma"][0, :n], out["nbr_pi"][0, :n]
        bad, problems = check_outputs(coef, sigma, pi)
        nbad = int(bad.sum())
        if nbad == n:
            return None, nbad, problems
        if nbad:
            keep = np.flatnonzero(~bad)
            coef, sigma, pi, ids = coef[keep], sigma[keep], pi[keep], ids[keep]
            positions, cls = inputs.nbr_positions[keep], inputs.nbr_classes[keep]
        else:
            positions, cls = inputs.nbr_positions, inputs.nbr_classes
        track_ids = ids.tolist()
        return ((coef, sigma, pi, positions, [str(i) for i in track_ids], track_ids,
                 [AGENT_CLASSES[c] for c in cls.tolist()]), nbad, problems)
