"""``plop-export``: checkpoint to deployment bundle. Parses arguments and calls :func:`export_bundle`."""

from __future__ import annotations

import argparse
import logging
import sys
import warnings

from plop_runtime.engines.tensorrt import PRECISIONS as TENSORRT_PRECISIONS
from plop_runtime.errors import PlopError
from plop_runtime.spec import OUTPUT_NAMES
from plop_runtime.tools.keys_cli import add_release_arguments, release_from_args

from .onnx_export import DEFAULT_OPSET, EXPORTERS
from .quantize import ACTIVATION_TYPES, CALIB_METHODS, HEAD_POLICIES, WEIGHT_TYPES


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="plop-export", description="Prune, export, quantise, verify and bundle a PLOP checkpoint.")
    p.add_argument("checkpoint", help="checkpoint file written by plop-train")
    p.add_argument("--out", required=True, help="bundle folder to write (replaced atomically if it exists)")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--ego-only", action="store_const", dest="variant", const="ego-only",
                       help="ego trajectories only (no segmentation, no neighbours)")
    which.add_argument("--no-seg", action="store_const", dest="variant", const="no-seg",
                       help="trajectories only (no segmentation decoder)")
    which.add_argument("--keep", metavar="OUTPUTS", help=f"comma-separated outputs to keep, from {','.join(OUTPUT_NAMES)}")
    q = p.add_mutually_exclusive_group()
    q.add_argument("--int8", action="store_true", help="static INT8 (QDQ), calibrated on --calib DATA")
    q.add_argument("--int8-dynamic", action="store_true", help="dynamic INT8, no calibration data needed")
    p.add_argument("--calib", metavar="DATA", help="dataset folder for calibration (train split)")
    p.add_argument("--calib-samples", type=int, default=64, metavar="N", help="calibration samples (default 64)")
    p.add_argument("--calib-method", choices=CALIB_METHODS, default="minmax")
    p.add_argument("--activation-type", choices=ACTIVATION_TYPES, default="quint8",
                   help="INT8 activation type (default quint8: integer convolutions on OpenVINO and ONNX Runtime on "
                        "every ISA measured; qint8 with a zero point falls back to float on OpenVINO)")
    p.add_argument("--activation-symmetric", action="store_true",
                   help="symmetric activation ranges (zero point 0 / 128); default asymmetric")
    p.add_argument("--reduce-range", action="store_true",
                   help="7-bit weights (for x86 CPUs without VNNI, whose u8 x s8 products saturate 16-bit sums)")
    p.add_argument("--weight-type", choices=WEIGHT_TYPES, default="qint8",
                   help="INT8 weight type (default qint8; quint8: ONNX Runtime's exact but slower U8U8 kernels)")
    p.add_argument("--float-layers", metavar="PATTERNS", default="",
                   help="comma-separated module paths whose layers stay in float (e.g. image_encoder.,bev_encoder.convs.0)")
    p.add_argument("--no-recipe-search", action="store_true",
                   help="ship the recipe as given or fail; by default, when it fails a gate on an engine, the export "
                        "tries the next recipe of this CPU's ISA-class search (reduced-range weights, ...) and "
                        "records what each measured")
    p.add_argument("--int8-if-faster", action="store_true",
                   help="ship INT8 only where it is measured faster than FP32 on the fastest verified engine of this "
                        "CPU, else FP32 (e.g. ONNX Runtime alone on an AVX2 CPU without VNNI); the timings are "
                        "recorded either way")
    p.add_argument("--heads", choices=HEAD_POLICIES, default="measure",
                   help="output heads: their last layers in float, int8, or measure both and choose (default); float-all: "
                        "every head layer after the branch codes in float (a few MFLOPs; what the AVX2 search picks)")
    p.add_argument("--all-heads", action="store_true",
                   help="keep the PyTorch form of the ego heads (all four command heads run, a one-hot picks one); "
                        "by default only the commanded head runs (ONNX If), 0.6-0.8 ms less per inference at the "
                        "paper preset")
    p.add_argument("--opset", type=int, default=DEFAULT_OPSET)
    p.add_argument("--exporter", choices=EXPORTERS, default="torchscript")
    p.add_argument("--max-accuracy-loss", type=float, default=2.0, metavar="PCT",
                   help="largest relative minADE / confADE loss allowed, percent (default 2)")
    p.add_argument("--min-top-mode-agreement", type=float, default=97.0, metavar="PCT",
                   help="share of agents whose followed trajectory the exported graph must keep, percent (default "
                        "97): the same highest-pi mode, or another the float model weighted within 0.01 of it "
                        "(a tie), or one whose mean stays within 0.25 m ADE")
    p.add_argument("--eval-data", metavar="DATA", help="dataset for the accuracy gate (val split, else test; the "
                                                       "test split is then only reported); "
                                                       "default: the --calib dataset")
    p.add_argument("--eval-samples", type=int, default=200, metavar="N")
    p.add_argument("--report-only", metavar="CHECKS", default="",
                   help="verifier checks to measure and record without refusing the bundle, comma-separated, from "
                        "accuracy,branches,sensitivity (for a checkpoint that is not trained yet)")
    p.add_argument("--engine", metavar="ENGINES", default="",
                   help="engines to verify the bundle on, comma-separated (default: every installed CPU engine, "
                        "onnxruntime,openvino: engine='auto' may pick any of them in the car)")
    p.add_argument("--exclude-failing-engines", action="store_true",
                   help="an engine that fails the verification is recorded in plop.json as not allowed for this bundle "
                        "(the runtime refuses it, engine='auto' never picks it) instead of failing the export; at least "
                        "one engine must pass")
    p.add_argument("--tensorrt", action="store_true",
                   help="also build a TensorRT plan and ship it in the bundle (needs an NVIDIA GPU; skipped elsewhere)")
    p.add_argument("--tensorrt-precision", choices=TENSORRT_PRECISIONS, default=None,
                   help="precision of the TensorRT plan (default: the bundle's own, fp32 or int8)")
    p.add_argument("--sign", metavar="KEY", help="Ed25519 private key (PEM, from plop-keys generate) to sign the "
                                            "bundle with (writes plop.sig and the release version / expiry below)")
    add_release_arguments(p)
    talk = p.add_mutually_exclusive_group()
    talk.add_argument("--quiet", action="store_true", help="warnings and errors only")
    talk.add_argument("--verbose", action="store_true",
                      help="show everything: every warning (the known-harmless exporter messages too), the "
                           "exporters' own progress output and debug logs")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, format="%(message)s", stream=sys.stderr)
    if args.verbose:
        logging.getLogger("plop_export").setLevel(logging.DEBUG)  # read by onnx_export.verbose_enabled
        warnings.simplefilter("default")  # DeprecationWarnings too, once per place
    from .pipeline import export_bundle

    precision = "int8" if (args.int8 or args.int8_dynamic) else "fp32"
    recipe = "static-qdq" if args.int8 else "dynamic" if args.int8_dynamic else None
    try:
        if args.int8 and not args.calib:
            raise PlopError("--int8 needs calibration data: --calib DATA (or use --int8-dynamic)")
        if not args.sign and (args.release_version is not None or args.no_expiry):
            raise PlopError("--release-version / --no-expiry need --sign KEY: a release version proves nothing "
                            "outside a signed plop.json")
        release = release_from_args(args) if args.sign else None
        out = export_bundle(
            args.checkpoint, args.out, variant=args.variant,
            keep=[k.strip() for k in args.keep.split(",") if k.strip()] if args.keep else None,
            precision=precision, recipe=recipe, calib_data=args.calib, calib_samples=args.calib_samples,
            calib_method=args.calib_method, activation_type=args.activation_type,
            activation_symmetric=args.activation_symmetric, heads=args.heads,
            eval_data=args.eval_data, eval_samples=args.eval_samples, opset=args.opset, exporter=args.exporter,
            max_accuracy_loss=args.max_accuracy_loss / 100.0,
            min_top_mode_agreement=args.min_top_mode_agreement / 100.0, tensorrt=args.tensorrt,
            tensorrt_precision=args.tensorrt_precision, progress=not args.quiet,
            sign_key=args.sign, select_head=not args.all_heads, release=release,
            report_only=tuple(c.strip() for c in args.report_only.split(",") if c.strip()),
            engines=tuple(e.strip() for e in args.engine.split(",") if e.strip()) or None,
            exclude_failing_engines=args.exclude_failing_engines, recipe_search=not args.no_recipe_search,
            int8_if_faster=args.int8_if_faster,
            reduce_range=args.reduce_range, weight_type=args.weight_type,
            float_layers=tuple(f.strip() for f in args.float_layers.split(",") if f.strip()))
    except PlopError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if precision == "int8":
        import json

        shipped = json.loads((out / "plop.json").read_text())
        if shipped["precision"] != "int8":
            search = shipped["reports"].get("recipe_search", {})
            print(f"note: --int8 was asked for and the bundle ships {shipped['precision']}: {search.get('why')}",
                  file=sys.stderr)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
