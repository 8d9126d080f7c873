"""The export pipeline: checkpoint -> prune -> ONNX -> (INT8) -> verify -> (TensorRT plan) -> bundle.

:func:`export_bundle` is the one function ``plop-export`` calls; what it builds is decided by one
:class:`ExportConfig` (saved in the manifest), and each step is a small stage function. The verify
stage is the verifier of ``plop-verify`` (:func:`plop_export.verify.verify_graph`). Each stage logs
what it wrote, its size and its time (logger ``plop_export``); the timings go into the manifest's
reports.
Intermediate files live in a temporary folder next to the output and the bundle is written
atomically, so a failed export (parity, accuracy gate, Ctrl-C) leaves any previous bundle intact;
a TensorRT plan is built before that write and goes in with it, hashed like model.onnx.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import os
import tempfile
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Iterator

import onnx

from plop_deploy.model import PLOP
from plop_runtime.config import PLOPConfig
from plop_runtime.cpu import cpu_isa
from plop_runtime.errors import (AccuracyGateError, CheckpointError, ConfigError, DataError, ExportError,
                                 VerificationError)
from plop_runtime.verdicts import ENGINES_KEY
from plop_runtime.samples import check_sample_config, config_sample_key

from . import bundle as bundle_stage
from . import onnx_export, quantize as quant_stage, references, tensorrt as trt_stage, verify
from .head_select import select_ego_head
from .onnx_export import DEFAULT_OPSET, OnnxExportConfig
from .prune import prune
from .quantize import RECIPES, QuantConfig
from .verify import MIN_TOP_MODE_AGREEMENT, SampleSource, VerifyConfig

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
        self.total = max(self.total, self.index)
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


EXPORT_CONFIG_VERSION = 1


@dataclass(frozen=True)
class ExportConfig:
    """Everything that decides what ``plop-export`` builds, one frozen, versioned object.

    variant / keep: "full" | "no-seg" | "ego-only" or a custom list of outputs (default full).
    precision "fp32" or "int8" (then ``quant`` is the recipe: static QDQ or dynamic).
    select_head: ship the graph in which only the commanded ego head runs (plop_export.head_select);
    False keeps the one-hot over all four heads. tensorrt / tensorrt_precision: also build a TensorRT
    plan (see plop_export.tensorrt). The data, the output folder, the signing key and the progress
    bars are arguments of :func:`export_bundle`, not settings of the artefact.
    """

    variant: str | None = None
    keep: tuple[str, ...] | None = None
    precision: str = "fp32"
    onnx: OnnxExportConfig = field(default_factory=OnnxExportConfig)
    quant: QuantConfig | None = None
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    select_head: bool = True
    tensorrt: bool = False
    tensorrt_precision: str | None = None
    recipe_search: bool = True
    int8_if_faster: bool = False
    version: int = EXPORT_CONFIG_VERSION

    def __post_init__(self) -> None:
        if self.version != EXPORT_CONFIG_VERSION:
            raise ConfigError(f"export config version {self.version} is not the {EXPORT_CONFIG_VERSION} this "
                              "plop-export reads; upgrade plop-deploy")
        if self.keep is not None and not isinstance(self.keep, tuple):
            object.__setattr__(self, "keep", tuple(self.keep))
        if self.precision not in PRECISIONS:
            raise ExportError(f"precision must be one of {list(PRECISIONS)}, got {self.precision!r}")
        if self.precision == "int8" and self.quant is None:
            raise ExportError("INT8 needs a recipe: static-qdq with calibration data (--int8 --calib DATA) or "
                              "the dynamic recipe without (--int8-dynamic)")
        if self.precision == "fp32" and self.quant is not None:
            raise ExportError(f"recipe {self.quant.recipe!r} given for an fp32 export; add --int8 or drop the recipe")
        if self.tensorrt:
            trt_stage.check_precision(self.precision, self.tensorrt_precision)  # an impossible plan fails first
        elif self.tensorrt_precision is not None:
            raise ExportError(f"tensorrt_precision {self.tensorrt_precision!r} given without tensorrt; add --tensorrt")

    @classmethod
    def from_options(cls, *, variant: str | None = None, keep: tuple[str, ...] | list[str] | None = None,
                     precision: str = "fp32", recipe: str | None = None, calib_data: Any = None,
                     calib_samples: int = 64, calib_method: str = "minmax", activation_type: str = "quint8",
                     activation_symmetric: bool = False, heads: str = "measure", reduce_range: bool = False,
                     weight_type: str = "qint8", float_layers: tuple[str, ...] | list[str] = (),
                     eval_samples: int | None = 200,
                     parity_samples: int = 4, opset: int = DEFAULT_OPSET, exporter: str = "torchscript",
                     max_accuracy_loss: float = 0.02,
                     min_top_mode_agreement: float = MIN_TOP_MODE_AGREEMENT, tensorrt: bool = False,
                     tensorrt_precision: str | None = None, select_head: bool = True,
                     report_only: tuple[str, ...] | list[str] = (), engines: tuple[str, ...] | list[str] | None = None,
                     exclude_failing_engines: bool = False, recipe_search: bool = True,
                     int8_if_faster: bool = False) -> "ExportConfig":
        """The config of ``plop-export``'s flat options (:func:`export_bundle`'s keyword form). An INT8
        export without a recipe takes static-qdq when ``calib_data`` is given."""
        if precision == "int8":
            recipe = recipe or ("static-qdq" if calib_data is not None else None)
            if recipe is not None and recipe not in RECIPES:
                raise ExportError(f"unknown quantisation recipe {recipe!r}; choose one of {sorted(RECIPES)}")
        elif recipe is not None and precision in PRECISIONS:
            raise ExportError(f"recipe {recipe!r} given for an fp32 export; add --int8 or drop the recipe")
        checks = VerifyConfig(parity_samples=parity_samples, eval_samples=eval_samples,
                              max_accuracy_loss=max_accuracy_loss, min_top_mode_agreement=min_top_mode_agreement,
                              report_only=tuple(report_only), exclude_failing_engines=exclude_failing_engines,
                              **({"engines": tuple(engines)} if engines else {}))
        quant = (QuantConfig(recipe=recipe, calib_method=calib_method, calib_samples=calib_samples,
                                         activation_type=activation_type, activation_symmetric=activation_symmetric,
                                         heads=heads, reduce_range=reduce_range, weight_type=weight_type,
                                         float_layers=tuple(float_layers))
                 if precision == "int8" and recipe is not None else None)
        return cls(variant=variant, keep=tuple(keep) if keep else None, precision=precision,
                   onnx=OnnxExportConfig(opset=opset, exporter=exporter), quant=quant, verify=checks,
                   select_head=select_head, tensorrt=tensorrt, tensorrt_precision=tensorrt_precision,
                   recipe_search=recipe_search, int8_if_faster=int8_if_faster)

    def to_dict(self) -> dict[str, Any]:
        """JSON form (the manifest's ``export_config``); :meth:`from_dict` reads it back."""
        return {"version": self.version, "variant": self.variant, "keep": list(self.keep) if self.keep else None,
                "precision": self.precision, "onnx": asdict(self.onnx),
                "quant": asdict(self.quant) if self.quant is not None else None, "verify": asdict(self.verify),
                "select_head": self.select_head, "tensorrt": self.tensorrt,
                "tensorrt_precision": self.tensorrt_precision, "recipe_search": self.recipe_search,
                "int8_if_faster": self.int8_if_faster}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "ExportConfig":
        """The config :meth:`to_dict` wrote; ConfigError naming what does not fit."""
        if not isinstance(data, dict):
            raise ConfigError(f"an export config is a JSON object, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"export config: unknown fields {unknown}; this plop-export knows {sorted(known)}")
        try:
            parts = dict(data)
            parts["onnx"] = OnnxExportConfig(**parts.get("onnx", {}))
            parts["quant"] = QuantConfig(**parts["quant"]) if parts.get("quant") else None
            parts["verify"] = VerifyConfig(**parts.get("verify", {}))
        except TypeError as exc:
            raise ConfigError(f"export config: {exc}") from None
        return cls(**parts)


@dataclass
class _Sources:
    """What the export reads: the model, its manifest entry, calibration and held-out samples."""

    model: PLOP
    source: dict[str, Any]
    calib: SampleSource | None
    held_out: SampleSource | None
    split: str | None
    test_source: Any  # a dataset folder whose test split is scored and only reported (when the gate read val)


def export_bundle(checkpoint: str | Path | PLOP, out: str | Path, config: ExportConfig | None = None, *,
                  calib_data: str | os.PathLike | SampleSource | None = None,
                  eval_data: str | os.PathLike | SampleSource | None = None, progress: bool = True,
                  sign_key: Any = None, release: Any = None, **options: Any) -> Path:
    """Export ``checkpoint`` to a deployment bundle folder ``out``; returns the folder.

    config: an :class:`ExportConfig`, or its flat options as keywords (variant, keep, precision,
    recipe, calib_samples, calib_method, activation_type, activation_symmetric, heads, eval_samples,
    parity_samples, opset, exporter, max_accuracy_loss, min_top_mode_agreement, tensorrt,
    tensorrt_precision, select_head, report_only, engines (verified on; default every installed CPU
    engine), exclude_failing_engines: :meth:`ExportConfig.from_options`), not both.
    calib_data: calibration samples of the static-qdq recipe (a dataset folder, train split read,
    or a SampleSource). eval_data: dataset (or SampleSource) for the accuracy check and the head
    policy: its val split, else test; defaults to ``calib_data``'s. A dataset folder's test split,
    when the gate read val, is scored too and only reported. Without held-out data the accuracy
    check is skipped and the manifest says so.
    sign_key: Ed25519 private key (PEM path) to sign the bundle with (plop.sig; see plop_runtime.signing).
    release: the signed release version and expiry (plop_runtime.release.Release; with sign_key only).
    Raises ParityError (FP32 graph disagrees), AccuracyGateError, CheckpointError, DataError,
    ConfigError, ExportError.
    """
    if config is None:
        config = ExportConfig.from_options(calib_data=calib_data, **options)
    elif options:
        raise ExportError(f"give an ExportConfig or its options ({sorted(options)}), not both")
    if sign_key is not None:  # a bad key fails now, not after the export
        from plop_runtime.signing import load_private_key

        sign_key = load_private_key(sign_key)
    out = Path(out).absolute()
    stages = _Stages(total=7 + (config.precision == "int8") + bool(config.tensorrt))
    start = time.perf_counter()

    with stages.stage("load checkpoint"):
        sources = _load(checkpoint, config, calib_data, eval_data)
    with stages.stage("prune"):
        pruned = prune(sources.model, config.variant, config.keep)
        log.info("variant %s keeps %s, inputs %s\n%s", pruned.variant, list(pruned.outputs), list(pruned.inputs),
                 pruned.report.table())

    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f".{out.name}.work-", dir=out.parent) as work:
        work = Path(work)
        fp32_path = work / "model.fp32.onnx"
        with stages.stage("ONNX export"):
            _export_onnx(pruned, fp32_path, config.onnx)
        # The graph the FP32 bundle ships: only the commanded ego head runs (head_select). Quantisation
        # reads the plain graph (its calibration and node choices know nothing of If bodies) and the
        # quantised graph gets the same rewrite; each shipped graph is the one verified below.
        fp32_ship, head_selection = _select_head(fp32_path, work / "model.fp32.select.onnx", config.select_head)
        with stages.stage("FP32 parity"):
            feeds, cases = verify.parity_feeds(pruned, sources.held_out, count=config.verify.parity_samples)
            parity_fp32 = verify.check_parity(pruned, fp32_ship, feeds, precision="fp32", cases=cases)
            log.info("%s", parity_fp32.table())
        reports: dict[str, Any] = {"prune": pruned.report.to_dict(), "parity": {"fp32": parity_fp32.to_dict()},
                                   "ego_head_selection": head_selection, "ego_head_selection_fp32": head_selection}

        config, final_path, plain_path, quantization, verdicts = _search(
            config, stages, fp32_ship, fp32_path, work, sources, pruned, feeds, cases, reports, progress, calib_data)
        with stages.stage("self-check references"):
            reference = work / references.FILE_NAME
            allowed = tuple(e for e, v in verdicts.items() if v["allowed"]) if verdicts else config.verify.engines
            self_check = references.build_references(
                pruned, verify.graph_bundle(final_path, pruned, precision=config.precision), feeds, allowed,
                reference)

        extra_files, plan_info = {references.FILE_KEY: reference}, None
        if config.tensorrt:
            with stages.stage("TensorRT"):
                trt_files, plan_info = _tensorrt(plain_path, work, config, pruned, reports)
            extra_files.update(trt_files)

        with stages.stage("bundle"):
            for scratch in ("_verify_report", "ego_head_selection_fp32"):  # the search's working notes
                reports.pop(scratch, None)
            reports["timings_s"] = dict(stages.timings)
            manifest = bundle_stage.build_manifest(
                config=pruned.config, variant=pruned.variant, outputs=pruned.outputs, inputs=pruned.inputs,
                precision=config.precision, quantization=quantization, source_checkpoint=sources.source,
                reports=reports, opset=config.onnx.opset, exporter=config.onnx.exporter,
                export_config=config.to_dict())
            if plan_info is not None:
                manifest[trt_stage.trt.MANIFEST_KEY] = plan_info
            if verdicts:
                manifest[ENGINES_KEY] = verdicts
            manifest[references.SELF_CHECK_KEY] = self_check
            manifest["reports"]["kernels_observed"] = verify.observe_kernels(final_path, manifest, feeds[0])
            log.info("kernels on this CPU: %s", verify.kernels_line(manifest["reports"]["kernels_observed"]))
            bundle_stage.write_bundle(out, final_path, manifest, sign_key=sign_key, extra_files=extra_files,
                                      release=release)
            log.info("wrote %s: %s (%s), %s%s", out, bundle_stage.MODEL_NAME, _size(out / bundle_stage.MODEL_NAME),
                     bundle_stage.MANIFEST_NAME, "".join(f", {p.name}" for p in extra_files.values()))

    log.info("export finished in %.1f s: %s", time.perf_counter() - start, out)
    return out


def _search(config: ExportConfig, stages: _Stages, fp32_ship: Path, fp32_path: Path, work: Path, sources: _Sources,
            pruned, feeds, cases, reports: dict[str, Any], progress: bool, calib_data: Any):
    """Quantise (INT8) and verify, trying the recipes of this CPU's search in order
    (:func:`plop_export.quantize.search_variants`) until one passes every gate on every engine verified.

    Returns (the config that built the bundle, the graph to ship, the same with every head, the manifest's
    quantization entry with the search record, plop.json's ``engines``). An FP32 export, or
    ``recipe_search=False``, makes one attempt. The last attempt's gate error is raised, with what each
    recipe tried measured.
    """
    if config.quant is None:
        with stages.stage("verify"):
            return config, fp32_ship, fp32_path, None, _verify(sources, pruned, fp32_ship, config, reports, progress,
                                                               calib_data)
    isa = cpu_isa()
    variants = quant_stage.search_variants(config.quant, isa) if config.recipe_search else [("as given", config.quant)]
    tried: list[dict[str, Any]] = []
    for i, (name, quant) in enumerate(variants):
        attempt = dataclasses.replace(config, quant=quant) if quant is not None else dataclasses.replace(
            config, precision="fp32", quant=None)
        start = time.perf_counter()
        try:
            if quant is not None:
                with stages.stage(f"INT8 quantisation ({quant.recipe}, {name})"):
                    final_path, plain_path, quantization = _quantise(fp32_path, work, attempt, sources, pruned, feeds,
                                                                     cases, reports, progress)
            else:
                final_path, plain_path, quantization = fp32_ship, fp32_path, None
                reports["parity"].pop("int8", None)
            with stages.stage("verify"):
                verdicts = _verify(sources, pruned, final_path, attempt, reports, progress, calib_data)
        except (AccuracyGateError, VerificationError) as exc:
            tried.append({"recipe": name, "passed": False, "seconds": round(time.perf_counter() - start, 1),
                          "measured": _measured(getattr(exc, "report", None)), "error": str(exc)[:1500]})
            if i == len(variants) - 1:
                summary = "; ".join(f"{t['recipe']}: {t['error'][:200]}" for t in tried)
                raise type(exc)(f"{exc}\nno recipe of the {isa} search passed on {', '.join(config.verify.engines)} "
                                f"({len(tried)} tried: {summary})") from None
            log.warning("recipe %r fails the gate on this %s CPU (%s); trying %r", name, isa, str(exc)[:300],
                        variants[i + 1][0])
            continue
        tried.append({"recipe": name, "passed": True, "seconds": round(time.perf_counter() - start, 1),
                      "measured": _measured(reports.get("_verify_report"))})
        reports.pop("_verify_report", None)
        allowed = tuple(e for e, v in verdicts.items() if v["allowed"]) or config.verify.engines
        why = (f"the first recipe of the {isa} search that passed every gate on "
               f"{', '.join(e for e, v in verdicts.items() if v['allowed']) or 'the engines verified'}"
               if config.recipe_search else "recipe search disabled (--no-recipe-search)")
        if not sources.held_out:
            why += " (output parity only: no held-out data to check accuracy, branches and sensitivity)"
        if quantization is not None:
            speed = _int8_speed(fp32_ship, final_path, pruned, attempt.precision, allowed)
            quantization["speed_vs_fp32"] = speed
            if config.int8_if_faster and not speed["int8_faster"]:
                log.warning("INT8 is not faster than FP32 on this %s CPU (%s): the bundle ships FP32 "
                            "(--int8-if-faster)", isa, speed["summary"])
                attempt = dataclasses.replace(config, precision="fp32", quant=None)
                final_path, plain_path, quantization = fp32_ship, fp32_path, None
                reports["parity"].pop("int8", None)
                reports["ego_head_selection"] = reports.get("ego_head_selection_fp32", reports["ego_head_selection"])
                with stages.stage("verify (FP32)"):
                    verdicts = _verify(sources, pruned, final_path, attempt, reports, progress, calib_data)
                reports.pop("_verify_report", None)
                tried.append({"recipe": "fp32", "passed": True, "why": f"INT8 not faster: {speed['summary']}"})
                why = (f"recipe {name!r} held, but INT8 is not faster than FP32 on the fastest verified engine of this "
                       f"{isa} CPU ({speed['summary']}): FP32 ships (--int8-if-faster)")
                name = "fp32"
        elif config.quant is not None:
            reports["ego_head_selection"] = reports.get("ego_head_selection_fp32", reports["ego_head_selection"])
            why = f"no INT8 recipe of the {isa} search held on every engine; FP32 is the search's last resort"
            log.warning("no INT8 recipe held on this %s CPU: the bundle ships FP32 (tried %s)", isa,
                        ", ".join(t["recipe"] for t in tried[:-1]))
        record = {"isa": isa, "engines": list(config.verify.engines), "enabled": config.recipe_search,
                  "order": [n for n, _ in variants], "tried": tried, "chosen": name, "why": why}
        reports["recipe_search"] = record
        if quantization is not None:
            quantization["search"] = record
        return attempt, final_path, plain_path, quantization, verdicts
    raise AssertionError("unreachable: the search has at least one recipe")


def _measured(report) -> dict[str, Any]:
    """What one attempt of the search measured, per engine: the gated losses and agreement, the worst branch,
    the failed checks (a VerifyReport; {} when there is none)."""
    if report is None:
        return {}
    out: dict[str, Any] = {}
    for engine, section in report.engines.items():
        acc = section.get("accuracy") or {}
        branches = section.get("branches") or {}
        worst = max(branches.items(), key=lambda kv: kv[1].get("max_rel_error", 0.0), default=None)
        out[engine] = {"relative_loss": acc.get("relative_loss"), "top_mode_agreement": acc.get("top_mode_agreement"),
                       "worst_branch": {"name": worst[0], "max_rel_error": worst[1].get("max_rel_error")} if worst else None,
                       "failed": [f"{c.check} {c.item}: {c.detail}"[:300] for c in report.checks
                                  if c.engine == engine and not c.passed][:10]}
    return out


def _int8_speed(fp32_path: Path, int8_path: Path, pruned, precision: str, engines: tuple[str, ...],
                runs: int = 15) -> dict[str, Any]:
    """The INT8 graph's engine latency against the FP32 graph's on each engine, on this CPU (median of
    ``runs`` after a warm-up, both timed in turn): on an AVX2 CPU without VNNI ONNX Runtime runs INT8
    convolutions slower than FP32 ones (measured 0.85x on the main job's graph, OpenVINO 2.36x faster), so
    whether INT8 pays is measured where the export runs, recorded, and said when it does not."""
    from plop_runtime.cpu import engine_isa
    from plop_runtime.engines import create_runner
    from plop_runtime.engines.auto import trial_feeds
    from plop_runtime.errors import PlopError

    per: dict[str, Any] = {}
    for engine in engines:
        times = {}
        try:
            for label, path, prec in (("fp32", fp32_path, "fp32"), ("int8", int8_path, precision)):
                bundle = verify.graph_bundle(path, pruned, precision=prec)
                feeds = trial_feeds(bundle)
                with create_runner(engine, bundle, threads=2, self_check="off", verified_only=False) as runner:
                    for _ in range(3):
                        runner.infer(feeds, check=False)
                    samples = []
                    for _ in range(runs):
                        runner.infer(feeds, check=False)
                        samples.append(runner.last_inference_time())
                times[label] = 1e3 * float(sorted(samples)[len(samples) // 2])
        except PlopError as exc:
            per[engine] = {"skipped": str(exc)[:200]}
            continue
        per[engine] = {"isa": engine_isa(engine), "fp32_ms": round(times["fp32"], 3), "int8_ms": round(times["int8"], 3),
                       "speedup": round(times["fp32"] / times["int8"], 2)}
    timed = {e: v for e, v in per.items() if "speedup" in v}
    best_int8 = min((v["int8_ms"] for v in timed.values()), default=None)
    best_fp32 = min((v["fp32_ms"] for v in timed.values()), default=None)
    faster = best_int8 is None or best_int8 < best_fp32
    summary = ", ".join(f"{e} {v['int8_ms']:.2f} ms INT8 vs {v['fp32_ms']:.2f} ms FP32 ({v['speedup']}x)"
                        for e, v in timed.items())
    for engine, v in timed.items():
        if v["speedup"] < 1.0:
            log.warning("INT8 runs %.2fx the FP32 speed on %s on this %s CPU (%.2f ms against %.2f ms)", v["speedup"],
                        engine, v["isa"], v["int8_ms"], v["fp32_ms"])
    return {"engines": per, "int8_faster": faster, "summary": summary,
            "method": f"median of {runs} engine-only inferences after 3, batch 1, 2 threads, at export"}


def _load(checkpoint: str | Path | PLOP, config: ExportConfig, calib_data: Any, eval_data: Any) -> _Sources:
    """The model and the samples the export reads (calibration: train split; held out: val, else test)."""
    model, source = load_source(checkpoint)
    model_config = model.config
    recipe = config.quant.recipe if config.quant is not None else None
    calib, _ = open_samples(calib_data, "train", model_config) if recipe == "static-qdq" else (None, None)
    explicit_eval = eval_data is not None
    try:
        held_out, split = open_samples(eval_data if explicit_eval else calib_data, HELD_OUT_SPLITS, model_config)
    except DataError:
        if explicit_eval:
            raise
        held_out, split = None, None
    log.info("model %s (%s parameters), checkpoint %s", model_config.name, f"{model.num_parameters():,}",
             source["name"] or "in memory")
    return _Sources(model=model, source=source, calib=calib, held_out=held_out, split=split,
                    test_source=eval_data if explicit_eval else calib_data)


def _export_onnx(pruned, path: Path, config: onnx_export.OnnxExportConfig) -> None:
    onnx_export.export_onnx(pruned, path, config)
    log.info("wrote %s (%s, opset %d, %s exporter)", path.name, _size(path), config.opset, config.exporter)


def _quantise(fp32_path: Path, work: Path, config: ExportConfig, sources: _Sources, pruned, feeds, cases,
              reports: dict[str, Any], progress: bool) -> tuple[Path, Path, dict]:
    """(the graph to ship, the same with the one-hot over all heads, the manifest's quantization entry);
    the INT8 parity goes into ``reports``."""
    int8_path = work / "model.int8.onnx"
    score = None
    if sources.held_out is not None:
        eval_feeds, _ = quant_stage.sample_feeds(sources.held_out, max(config.verify.parity_samples, 8))
        score = quant_stage.output_error(fp32_path, eval_feeds)
    result = quant_stage.quantize(fp32_path, int8_path, config.quant, calib=sources.calib, score=score,
                                  progress=progress)
    final_path, reports["ego_head_selection"] = _select_head(int8_path, work / "model.int8.select.onnx",
                                                             config.select_head)
    log.info("wrote %s (%s, from %s fp32); %d nodes kept in float; heads: %s", int8_path.name,
             _size(int8_path), _size(fp32_path), len(result.nodes_excluded), result.head_decision)
    parity_int8 = verify.check_parity(pruned, final_path, feeds, precision="int8", cases=cases)
    reports["parity"]["int8"] = parity_int8.to_dict()
    log.info("%s", parity_int8.table())
    return final_path, int8_path, result.to_dict()


def _verify(sources: _Sources, pruned, final_path: Path, config: ExportConfig, reports: dict[str, Any],
            progress: bool, calib_data: Any) -> dict[str, dict]:
    """The verifier of plop-verify (:func:`plop_export.verify.verify_graph`) on the graph to ship, on the
    held-out split, on every engine of ``config.verify.engines``: accuracy (gated; where the gate read val,
    the dataset's test split is scored and only reported), every branch code and every ablation response.
    Returns plop.json's ``engines`` (empty without held-out data: nothing was verified). Raises
    AccuracyGateError or VerificationError when a check fails (:func:`_judge_engines`)."""
    checks = ("parity", "accuracy", "branches", "sensitivity")  # parity: on every engine (Polygraphy's covered ORT)
    if sources.held_out is None:
        reason = ("no held-out data: pass --eval-data DATA (test or val split)" if calib_data is None else
                  f"{calib_data} has no test or val split")
        for key in checks[1:]:
            reports[key] = {"skipped": reason}
        log.warning("accuracy, branch and sensitivity checks skipped: %s; every engine checked for output parity "
                    "only", reason)
        checks = ("parity",)
    test_set = None
    if sources.split != "test" and isinstance(sources.test_source, (str, Path)):
        try:
            test_set, _ = open_samples(sources.test_source, "test", pruned.config)
        except DataError:
            test_set = None
    bundle = verify.graph_bundle(final_path, pruned, precision=config.precision)
    report = verify.verify_graph(sources.model, pruned, bundle, sources.held_out, split=sources.split,
                                 config=config.verify, engines=config.verify.engines, checks=checks,
                                 test_samples=test_set, progress=progress)
    first = report.engines[config.verify.engines[0]]
    if "accuracy" in first:
        reports["accuracy"] = first["accuracy"]
        reports["branches"], reports["sensitivity"] = first["branches"], first["sensitivity"]
    if "accuracy_test" in first:
        reports["accuracy_test"] = first["accuracy_test"]
    reports["verification"] = {"engines": list(config.verify.engines), "passed": report.passed,
                               "checks": [c.to_dict() for c in report.checks], "timings_s": report.timings_s}
    if len(config.verify.engines) > 1:
        reports["verification"]["per_engine"] = report.engines
    log.info("%s", report.table())
    reports["_verify_report"] = report  # for the search's record; taken out before the manifest is written
    return _judge_engines(report, config)


def _judge_engines(report, config: ExportConfig) -> dict[str, dict]:
    """plop.json's ``engines`` from the verification; raises (every failure named) unless every engine
    passed, or ``exclude_failing_engines`` was asked for and at least one did (the others are then
    recorded as not allowed, and the runtime refuses them)."""
    verify_config, quant = config.verify, config.quant
    verdicts = report.engine_verdicts(verify_config.report_only)
    refused = [e for e, v in verdicts.items() if not v["allowed"]]
    if refused and (not verify_config.exclude_failing_engines or len(refused) == len(verdicts)):
        hint = ("" if len(refused) == len(verdicts) else
                f" (fails on {', '.join(refused)} only: --exclude-failing-engines ships the bundle for "
                f"{', '.join(e for e in verdicts if e not in refused)} alone, recorded as refused on the others)")
        try:
            report.raise_if_failed(recipe=quant.recipe if quant else None,
                                   calib_method=quant.calib_method if quant else None,
                                   report_only=verify_config.report_only)
        except (AccuracyGateError, VerificationError) as exc:
            error = type(exc)(f"{exc}{hint}")
            error.report = report  # the search records what this attempt measured
            raise error from None
    for engine in refused:
        log.warning("engine %s refused for this bundle (%s): the runtime will not run it", engine,
                    verdicts[engine]["reason"])
    return verdicts


def _tensorrt(plain_path: Path, work: Path, config: ExportConfig, pruned, reports: dict[str, Any]):
    """(extra bundle files, the manifest's tensorrt entry or None)."""
    # From the one-hot form: the same function, and TensorRT's support of ONNX If on the head
    # selection is not verified here (no GPU); on a GPU the heads cost next to nothing.
    plan = trt_stage.build_plan_file(plain_path, work, config=pruned.config, inputs=pruned.inputs,
                                     bundle_precision=config.precision, precision=config.tensorrt_precision)
    reports["tensorrt"] = plan.to_dict()
    if not plan.built:
        log.warning("%s", plan.reason)
        return {}, None
    log.info("built %s (%s, %s)", plan.path.name, _size(plan.path), plan.reason)
    return {trt_stage.trt.PLAN_KEY: plan.path}, plan.info.to_dict()
