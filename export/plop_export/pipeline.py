"""The export pipeline: checkpoint -> prune -> ONNX -> (INT8) -> verify -> (TensorRT plan) -> bundle.

:func:`export_bundle` is the one function ``plop-export`` calls. Each stage logs what it wrote,
its size and its time (logger ``plop_export``); the timings go into the manifest's reports.
Intermediate files live in a temporary folder next to the output and the bundle is written
atomically, so a failed export (parity, accuracy gate, Ctrl-C) leaves any previous bundle intact;
a TensorRT plan is built before that write and goes in with it, hashed like model.onnx.
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import onnx

from plop_deploy.model import PLOP
from plop_runtime.config import PLOPConfig
from plop_runtime.errors import CheckpointError, DataError, ExportError
from plop_runtime.samples import check_sample_config, config_sample_key

from . import bundle as bundle_stage
from . import onnx_export, quantize as quant_stage, tensorrt as trt_stage, verify
from .head_select import select_ego_head
from .prune import prune
from .verify import SampleSource

log = logging.getLogger("plop_export")

PRECISIONS = ("fp32", "int8")
# Export decisions (the head-quantisation policy, the accuracy gate) read the validation split; the
# test split is only reported (reports["accuracy_test"]), so no choice is tuned on it.
HELD_OUT_SPLITS = ("val", "test")


class _Stages:
    """Numbered stage logging with per-stage wall time."""

    def __init__(self, total: int) -> None:
        self.total = total
        self.index = 0
        self.timings: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        self.index += 1
        log.info("[%d/%d] %s ...", self.index, self.total, name)
        start = time.perf_counter()
        yield
        self.timings[name] = round(time.perf_counter() - start, 3)
        log.info("[%d/%d] %s done in %.1f s", self.index, self.total, name, self.timings[name])


def _size(path: Path) -> str:
    n = path.stat().st_size
    return f"{n / 1e6:.2f} MB" if n >= 1e5 else f"{n / 1e3:.1f} kB"


def _select_head(path: Path, out: Path, enabled: bool) -> tuple[Path, dict[str, Any]]:
    """(the graph to ship, what was done): ``path`` rewritten so only the commanded ego head runs
    (:func:`plop_export.head_select.select_ego_head`) and saved at ``out``, or ``path`` itself
    when disabled or when the graph has no per-command heads to select from."""
    if not enabled:
        return path, {"applied": False, "reason": "disabled (--all-heads)"}
    model = onnx.load(str(path))
    selected, info = select_ego_head(model)
    if not info.applied:
        log.info("ego head selection not applied: %s", info.reason)
        return path, info.to_dict()
    onnx.save_model(selected, str(out))
    log.info("ego head selection: the commanded head alone runs (%d heads, %s nodes each)", info.commands,
             "/".join(map(str, info.nodes_per_head)))
    return out, info.to_dict()


def load_source(checkpoint: str | Path | PLOP) -> tuple[PLOP, dict[str, Any]]:
    """The model and its ``source_checkpoint`` manifest entry (a PLOP object is taken as is)."""
    if isinstance(checkpoint, PLOP):
        h = hashlib.sha256()
        for k, v in checkpoint.state_dict().items():
            h.update(k.encode())
            h.update(v.detach().cpu().contiguous().numpy().tobytes())
        return checkpoint.eval(), {"name": None, "sha256": None, "state_dict_sha256": h.hexdigest(),
                                   "note": "in-memory model, no checkpoint file"}
    path = Path(checkpoint)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist; pass the .pt file plop-train wrote")
    from plop_deploy.checkpoint import load_checkpoint

    model, meta = load_checkpoint(path)
    entry = {"name": path.name, "sha256": bundle_stage.sha256_file(path),
             "step": meta.get("step"), "epoch": meta.get("epoch")}
    compressed = meta.get("metrics", {}).get("compress")
    if compressed is not None:  # plop-compress: parameters, multiply-adds and accuracy before / after
        entry["compress"] = compressed
    return model.eval(), entry


def open_samples(data: str | os.PathLike | SampleSource | None, split: str | tuple[str, ...],
                 config: PLOPConfig) -> tuple[SampleSource | None, str | None]:
    """(samples, split name) for a dataset folder, or for samples already opened.

    A folder is opened with ``SampleReader(data, split)``; ``split`` may list several to try in
    order (the first present and non-empty wins). A ``SampleReader`` passed in keeps its own split;
    any other :class:`~plop_export.verify.SampleSource` is taken as the split asked for (the first).
    Samples built for another geometry than ``config`` are a DataError.
    """
    from plop_runtime.samples import SampleReader

    splits = (split,) if isinstance(split, str) else tuple(split)
    if data is None:
        return None, None
    if isinstance(data, SampleReader):
        check_sample_config(data.config, config, data.dataset)
        return data, data.split
    if not isinstance(data, (str, os.PathLike)):
        check_sample_config(data.config, config, type(data).__name__)
        return data, splits[0]
    errors = []
    for name in splits:
        try:
            reader = SampleReader(data, name, image_size=config_sample_key(config))
        except DataError as exc:
            errors.append(str(exc))
            continue
        check_sample_config(reader.config, config, data)
        if len(reader):
            return reader, name
        errors.append(f"split {name!r} is empty")
    raise DataError(f"{data}: no usable {' or '.join(splits)} split ({'; '.join(errors)})")


def export_bundle(checkpoint: str | Path | PLOP, out: str | Path, *, variant: str | None = None,
                  keep: tuple[str, ...] | list[str] | None = None, precision: str = "fp32",
                  recipe: str | None = None, calib_data: str | os.PathLike | SampleSource | None = None, calib_samples: int = 64,
                  calib_method: str = "minmax", activation_type: str = "quint8", activation_symmetric: bool = False,
                  heads: str = "measure",
                  eval_data: str | os.PathLike | SampleSource | None = None, eval_samples: int | None = 200, parity_samples: int = 4,
                  opset: int = onnx_export.DEFAULT_OPSET, exporter: str = "torchscript",
                  max_accuracy_loss: float = 0.02, min_top_mode_agreement: float = verify.MIN_TOP_MODE_AGREEMENT,
                  tensorrt: bool = False, tensorrt_precision: str | None = None, progress: bool = True,
                  sign_key: Any = None, select_head: bool = True, release: Any = None) -> Path:
    """Export ``checkpoint`` to a deployment bundle folder ``out``; returns the folder.

    variant / keep: "full" | "no-seg" | "ego-only" or a custom list of outputs (default full).
    precision "int8" with recipe "static-qdq" (needs ``calib_data``: a dataset folder, train split
    read, or a SampleSource) or "dynamic" (no calibration).
    eval_data: dataset (or SampleSource) for the accuracy check and the head policy: its val split,
    else test; defaults to ``calib_data``'s. A dataset folder's test split, when the gate read val,
    is scored too and only reported. Without held-out data the accuracy check is skipped and the
    manifest says so. max_accuracy_loss: relative minADE / confADE loss allowed (0.02 = 2 %);
    min_top_mode_agreement: share of agents whose top mode must not change (0.97).
    sign_key: Ed25519 private key (PEM path) to sign the bundle with (plop.sig; see plop_runtime.signing).
    release: the signed release version and expiry (plop_runtime.release.Release; with sign_key only).
    select_head: ship the graph in which only the commanded ego head runs (plop_export.head_select;
    recorded in reports.ego_head_selection); False keeps the one-hot over all four heads.
    tensorrt: also build a TensorRT plan where an NVIDIA GPU is present, shipped in the bundle
    (files.tensorrt_plan, hashed; see plop_export.tensorrt); tensorrt_precision: its precision,
    default the bundle's own (fp32 or int8), or tf32 / fp16 / bf16 for an FP32 bundle.
    Raises ParityError (FP32 graph disagrees), AccuracyGateError, CheckpointError, DataError,
    ConfigError, ExportError.
    """
    if precision not in PRECISIONS:
        raise ExportError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
    if precision == "int8":
        recipe = recipe or ("static-qdq" if calib_data is not None else None)
        if recipe is None:
            raise ExportError("INT8 needs a recipe: static-qdq with calibration data (--int8 --calib DATA) or "
                              "the dynamic recipe without (--int8-dynamic)")
        if recipe not in quant_stage.RECIPES:
            raise ExportError(f"unknown quantisation recipe {recipe!r}; choose one of {sorted(quant_stage.RECIPES)}")
    elif recipe is not None:
        raise ExportError(f"recipe {recipe!r} given for an fp32 export; add --int8 or drop the recipe")
    if max_accuracy_loss < 0:
        raise ExportError(f"max_accuracy_loss must be >= 0, got {max_accuracy_loss}")
    if tensorrt:
        trt_stage.check_precision(precision, tensorrt_precision)  # an impossible plan fails before the export
    elif tensorrt_precision is not None:
        raise ExportError(f"tensorrt_precision {tensorrt_precision!r} given without tensorrt; add --tensorrt")
    if sign_key is not None:  # a bad key fails now, not after the export
        from plop_runtime.signing import load_private_key

        sign_key = load_private_key(sign_key)
    export_cfg = onnx_export.OnnxExportConfig(opset=opset, exporter=exporter)
    quant_cfg = (quant_stage.QuantConfig(recipe=recipe, calib_method=calib_method, calib_samples=calib_samples,
                                         activation_type=activation_type,
                                         activation_symmetric=activation_symmetric, heads=heads)
                 if precision == "int8" else None)
    out = Path(out).absolute()
    stages = _Stages(total=6 + (precision == "int8") + bool(tensorrt))
    start = time.perf_counter()

    with stages.stage("load checkpoint"):
        model, source = load_source(checkpoint)
        config = model.config
        calib, _ = open_samples(calib_data, "train", config) if recipe == "static-qdq" else (None, None)
        explicit_eval = eval_data is not None
        try:
            held_out, split = open_samples(eval_data if explicit_eval else calib_data, HELD_OUT_SPLITS, config)
        except DataError:
            if explicit_eval:
                raise
            held_out, split = None, None
        log.info("model %s (%s parameters), checkpoint %s", config.name, f"{model.num_parameters():,}",
                 source["name"] or "in memory")

    with stages.stage("prune"):
        pruned = prune(model, variant, keep)
        log.info("variant %s keeps %s, inputs %s\n%s", pruned.variant, list(pruned.outputs), list(pruned.inputs),
                 pruned.report.table())

    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f".{out.name}.work-", dir=out.parent) as work:
        work = Path(work)
        fp32_path = work / "model.fp32.onnx"
        with stages.stage("ONNX export"):
            onnx_export.export_onnx(pruned, fp32_path, export_cfg)
            log.info("wrote %s (%s, opset %d, %s exporter)", fp32_path.name, _size(fp32_path), opset, exporter)

        # The graph the FP32 bundle ships: only the commanded ego head runs (head_select). Quantisation
        # reads the plain graph (its calibration and node choices know nothing of If bodies) and the
        # quantised graph gets the same rewrite; each shipped graph is the one verified below.
        fp32_ship, head_selection = _select_head(fp32_path, work / "model.fp32.select.onnx", select_head)
        with stages.stage("FP32 parity"):
            feeds, cases = verify.parity_feeds(pruned, held_out, count=parity_samples)
            parity_fp32 = verify.check_parity(pruned, fp32_ship, feeds, precision="fp32", cases=cases)
            log.info("%s", parity_fp32.table())
        reports: dict[str, Any] = {"prune": pruned.report.to_dict(), "parity": {"fp32": parity_fp32.to_dict()},
                                   "ego_head_selection": head_selection}

        final_path, quantization = fp32_ship, None
        plain_path = fp32_path  # the same graph with the one-hot over all heads (the TensorRT plan's source)
        if quant_cfg is not None:
            with stages.stage(f"INT8 quantisation ({recipe})"):
                int8_path = work / "model.int8.onnx"
                score = None
                if held_out is not None:
                    eval_feeds, _ = quant_stage.sample_feeds(held_out, max(parity_samples, 8))
                    score = quant_stage.output_error(fp32_path, eval_feeds)
                result = quant_stage.quantize(fp32_path, int8_path, quant_cfg, calib=calib, score=score, progress=progress)
                quantization = result.to_dict()
                plain_path = int8_path
                final_path, reports["ego_head_selection"] = _select_head(int8_path, work / "model.int8.select.onnx",
                                                                         select_head)
                log.info("wrote %s (%s, from %s fp32); %d nodes kept in float; heads: %s", int8_path.name,
                         _size(int8_path), _size(fp32_path), len(result.nodes_excluded), result.head_decision)
                parity_int8 = verify.check_parity(pruned, final_path, feeds, precision="int8", cases=cases)
                reports["parity"]["int8"] = parity_int8.to_dict()
                log.info("%s", parity_int8.table())

        with stages.stage("accuracy"):
            if held_out is None:
                reason = ("no held-out data: pass --eval-data DATA (test or val split)" if calib_data is None else
                          f"{calib_data} has no test or val split")
                reports["accuracy"] = {"skipped": reason}
                log.warning("accuracy check skipped: %s", reason)
            else:
                accuracy = verify.evaluate_accuracy(pruned, final_path, held_out, split=split, max_samples=eval_samples,
                                                    max_accuracy_loss=max_accuracy_loss,
                                                    min_top_mode_agreement=min_top_mode_agreement, progress=progress)
                reports["accuracy"] = accuracy.to_dict()
                reports["accuracy"]["metrics"] = verify.METRICS_NOTE
                log.info("%s", accuracy.table())
                test_source = eval_data if explicit_eval else calib_data
                if split != "test" and isinstance(test_source, (str, Path)):
                    try:
                        test_set, _ = open_samples(test_source, "test", config)
                    except DataError:
                        test_set = None
                    if test_set is not None:
                        reported = verify.evaluate_accuracy(pruned, final_path, test_set, split="test",
                                                            max_samples=eval_samples,
                                                            max_accuracy_loss=max_accuracy_loss,
                                                            min_top_mode_agreement=min_top_mode_agreement,
                                                            progress=progress)
                        reports["accuracy_test"] = {**reported.to_dict(), "gated": False}
                        log.info("reported only, not gated: %s", reported.table())
                accuracy.gate(precision=precision, recipe=recipe, calib_method=calib_method)

        extra_files, plan_info = {}, None
        if tensorrt:
            with stages.stage("TensorRT"):
                # From the one-hot form: the same function, and TensorRT's support of ONNX If on the
                # head selection is not verified here (no GPU); on a GPU the heads cost next to nothing.
                plan = trt_stage.build_plan_file(plain_path, work, config=config, inputs=pruned.inputs,
                                                 bundle_precision=precision, precision=tensorrt_precision)
                reports["tensorrt"] = plan.to_dict()
                if plan.built:
                    extra_files, plan_info = {trt_stage.trt.PLAN_KEY: plan.path}, plan.info.to_dict()
                    log.info("built %s (%s, %s)", plan.path.name, _size(plan.path), plan.reason)
                else:
                    log.warning("%s", plan.reason)

        with stages.stage("bundle"):
            reports["timings_s"] = dict(stages.timings)
            manifest = bundle_stage.build_manifest(
                config=config, variant=pruned.variant, outputs=pruned.outputs, inputs=pruned.inputs,
                precision=precision, quantization=quantization, source_checkpoint=source, reports=reports,
                opset=opset, exporter=exporter)
            if plan_info is not None:
                manifest[trt_stage.trt.MANIFEST_KEY] = plan_info
            manifest["reports"]["kernels_observed"] = verify.observe_kernels(final_path, manifest, feeds[0])
            log.info("kernels on this CPU: %s", verify.kernels_line(manifest["reports"]["kernels_observed"]))
            bundle_stage.write_bundle(out, final_path, manifest, sign_key=sign_key, extra_files=extra_files,
                                      release=release)
            log.info("wrote %s: %s (%s), %s%s", out, bundle_stage.MODEL_NAME, _size(out / bundle_stage.MODEL_NAME),
                     bundle_stage.MANIFEST_NAME, "".join(f", {p.name}" for p in extra_files.values()))

    log.info("export finished in %.1f s: %s", time.perf_counter() - start, out)
    return out
