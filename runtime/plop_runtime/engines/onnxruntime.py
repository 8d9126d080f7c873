"""ONNX Runtime CPU runner, the default engine.

Session settings for a small car computer: ``intra_op_num_threads = threads``, one inter-op thread,
sequential execution, every graph optimisation (ORT_ENABLE_ALL). Options:

- ``affinity``: CPU ids (0-based, as ``os.sched_setaffinity``) to pin the intra-op worker threads
  to, via the ``session.intra_op_thread_affinities`` entry where this ORT supports it. ORT's worker
  threads are ``threads - 1`` (the calling thread is the first); ``affinity[1:]`` pins them, and
  ``affinity[0]`` is left for the caller to pin itself with ``os.sched_setaffinity``.
- ``spinning``: let idle intra-op threads spin (ORT's default, lowest latency) or sleep (False:
  frees the cores between the 10 Hz ticks for other vehicle software).
- ``cache``: must stay False (the default). An on-disk optimised-graph cache used to live in the
  bundle folder, trusted because of a sidecar that anyone able to write there could recompute:
  a different graph placed there ran while model.onnx and plop.json still verified. It is gone:
  the session is always built from the verified bytes, and the runtime never writes into the
  bundle folder (bundles are read-only on a vehicle). The price is ORT's graph optimisation at
  every start.
- ``io_binding``: bind the outputs to buffers allocated once per shape and reused on every call
  (the arrays returned are then overwritten by the next call: copy what you keep).
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from ..bundle import Bundle
from ..errors import EngineError, EngineUnavailableError
from .base import Runner


def _import_ort():
    try:
        import onnxruntime
    except ImportError as exc:  # pragma: no cover - a core dependency
        raise EngineUnavailableError(f"onnxruntime is not installed ({exc}); pip install plop-runtime") from None
    return onnxruntime


def session_options(threads: int, *, optimise: bool = True, spinning: bool = True, deterministic: bool = False,
                    affinity: list[int] | None = None, external_data: Mapping[str, bytes] | None = None,
                    profile_prefix: str | None = None):
    """The ``onnxruntime.SessionOptions`` of every ONNX Runtime session the project builds (the runner,
    its kernel report's profiling session, the exporter's parity and quantisation checks), so that what
    is verified and profiled is what the car runs: ``threads`` intra-op threads, one inter-op thread,
    sequential execution, every graph optimisation (``optimise=False``: none), warnings off.
    ``affinity``: CPU ids, one per thread (see the module docstring); ``external_data``: tensor files
    by location, served from memory; ``profile_prefix``: turn ORT's profiler on, writing there."""
    ort = _import_ort()
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = (ort.GraphOptimizationLevel.ORT_ENABLE_ALL if optimise
                                   else ort.GraphOptimizationLevel.ORT_DISABLE_ALL)
    so.log_severity_level = 3
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    if deterministic:
        so.use_deterministic_compute = True
    if affinity is not None and threads > 1:
        # ORT numbers logical processors from 1; one entry per worker thread, ';'-separated.
        so.add_session_config_entry("session.intra_op_thread_affinities",
                                    ";".join(str(c + 1) for c in affinity[1:threads]))
    if external_data:
        names = list(external_data)
        buffers = [external_data[n] for n in names]
        so.add_external_initializers_from_files_in_memory(names, buffers, [len(b) for b in buffers])
    if profile_prefix is not None:
        so.enable_profiling = True
        so.profile_file_prefix = profile_prefix
    return so


class OnnxRuntimeRunner(Runner):
    """ONNX Runtime on CPU. See the module docstring for the options."""

    name = "onnxruntime"

    def __init__(self, bundle: Bundle, threads: int = 2, affinity: list[int] | tuple[int, ...] | None = None,
                 spinning: bool = True, cache: bool = False, io_binding: bool = False,
                 deterministic: bool = False) -> None:
        super().__init__(bundle, threads)
        self.ort = _import_ort()
        if affinity is not None and (len(affinity) < threads or any(int(c) < 0 for c in affinity)):
            raise EngineError(f"affinity needs {threads} non-negative CPU ids (one per thread), got {list(affinity)}")
        self.affinity = None if affinity is None else [int(c) for c in affinity]
        self.spinning = bool(spinning)
        if cache not in (False, None):
            raise EngineError(f"cache={cache!r}: the on-disk optimised-graph cache was removed (a graph placed in "
                              "it ran unverified); sessions are built from the verified bundle bytes, drop the option")
        self.cache = False
        self.io_binding = bool(io_binding)
        self.deterministic = bool(deterministic)
        self.session = None
        self._binding = None
        self._out_buffers: dict[tuple[str, tuple[int, ...]], np.ndarray] = {}

    # -- options ---------------------------------------------------------------------------------
    def _options(self, optimise: bool, profile_prefix: str | None = None):
        return session_options(self.threads, optimise=optimise, spinning=self.spinning,
                               deterministic=self.deterministic, affinity=self.affinity,
                               external_data=self.bundle.external_data, profile_prefix=profile_prefix)

    # -- lifecycle -------------------------------------------------------------------------------
    def activate_impl(self) -> None:
        ort = self.ort
        try:
            self.session = ort.InferenceSession(self.bundle.model_bytes, sess_options=self._options(optimise=True),
                                                providers=["CPUExecutionProvider"])
        except Exception as exc:  # ORT raises its own exception types for bad graphs
            raise EngineError(f"onnxruntime could not load bundle {self.bundle.path} ({self.bundle.sha256[:12]}): "
                              f"{exc}") from exc
        graph_inputs = {i.name for i in self.session.get_inputs()}
        graph_outputs = [o.name for o in self.session.get_outputs()]
        if graph_inputs != set(self.bundle.input_names) or set(graph_outputs) != set(self.bundle.output_names):
            raise EngineError(f"model.onnx has inputs {sorted(graph_inputs)} and outputs {graph_outputs}, the manifest "
                              f"declares {list(self.bundle.input_names)} and {list(self.bundle.output_names)}")
        self._output_names = list(self.bundle.output_names)
        if self.io_binding:
            self._binding = self.session.io_binding()

    def probe_impl(self, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        # Without the output binding: bound buffers would impose the manifest's shapes on the graph.
        try:
            return dict(zip(self._output_names, self.session.run(self._output_names, dict(feeds))))
        except Exception as exc:
            raise EngineError(f"onnxruntime probe inference failed: {exc}") from exc

    def deactivate_impl(self) -> None:
        self.session = None
        self._binding = None
        self._out_buffers.clear()

    # -- inference -------------------------------------------------------------------------------
    def _output_shape(self, spec, sizes: dict[str, int]) -> tuple[int, ...]:
        return tuple(d if isinstance(d, int) else sizes[str(d)] for d in spec.shape)

    def infer_impl(self, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        try:
            if self._binding is None:
                values = self.session.run(self._output_names, dict(feeds))
                return dict(zip(self._output_names, values))
            sizes = {}
            for spec in self.input_specs:
                for dim, size in zip(spec.shape, feeds[spec.name].shape):
                    if not isinstance(dim, int):
                        sizes[str(dim)] = size
            binding = self._binding
            binding.clear_binding_inputs()
            binding.clear_binding_outputs()
            for name, value in feeds.items():
                binding.bind_cpu_input(name, np.ascontiguousarray(value))
            result = {}
            for spec in self.output_specs:
                shape = self._output_shape(spec, sizes)
                key = (spec.name, shape)
                buf = self._out_buffers.get(key)
                if buf is None:
                    buf = self._out_buffers[key] = np.empty(shape, np.dtype(spec.dtype))
                binding.bind_output(spec.name, "cpu", 0, buf.dtype, list(shape), buf.ctypes.data)
                result[spec.name] = buf
            self.session.run_with_iobinding(binding)
            return result
        except Exception as exc:
            raise EngineError(f"onnxruntime inference failed: {exc}") from exc

    def kernel_report(self, feeds: Mapping[str, np.ndarray] | None = None) -> dict[str, Any]:
        """What ONNX Runtime runs for this bundle: a profiling session with this runner's own options, a few
        inferences on ``feeds`` (needed), the kernel of every node (:func:`plop_runtime.tools.engine_kernels.ort_report`)."""
        from ..tools.engine_kernels import bundle_expectations, ort_report

        if feeds is None:
            raise EngineError("the onnxruntime kernel report profiles a few inferences: pass feeds")
        return ort_report(self.bundle.model_bytes, feeds, threads=self.threads,
                          options=lambda prefix: self._options(optimise=True, profile_prefix=prefix),
                          **bundle_expectations(self.bundle, self.name))

    def describe(self) -> dict[str, Any]:
        return {"engine": self.name, "version": self.ort.__version__, "threads": self.threads,
                "affinity": self.affinity, "spinning": self.spinning, "io_binding": self.io_binding}
