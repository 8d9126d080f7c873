"""``plop-verify``: the export's checks again on an existing bundle. Parses arguments and calls
:func:`plop_export.verify.verify_bundle`.

Exit status: 0 when every check passes, 1 when one fails (the table names each), 2 when the
verification cannot run (a missing file, another checkpoint than the bundle's source, ...).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from plop_runtime.errors import PlopError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="plop-verify", description=(
        "Verify a PLOP bundle against its source checkpoint: output parity, accuracy, every branch code the heads "
        "read, the response to each ablated input, on each engine asked for; --layers adds the per-layer INT8 error."))
    p.add_argument("bundle", help="bundle folder (model.onnx + plop.json)")
    p.add_argument("--checkpoint", required=True, help="the checkpoint the bundle was exported from")
    p.add_argument("--data", required=True, help="dataset folder (samples built for the bundle's config)")
    p.add_argument("--split", default="val", help="held-out split to verify on (default val)")
    p.add_argument("--engine", default="onnxruntime", metavar="ENGINES",
                   help="comma-separated engines to verify on (default onnxruntime; e.g. onnxruntime,openvino)")
    p.add_argument("--layers", action="store_true",
                   help="also the per-layer INT8 error (static QDQ bundles; calibration-like samples of --calib-split)")
    p.add_argument("--calib-split", default="train", help="split the per-layer report reads (default train)")
    p.add_argument("--eval-samples", type=int, metavar="N", help="accuracy samples (default: as the export ran)")
    p.add_argument("--branch-samples", type=int, metavar="N",
                   help="samples for the branch codes and the ablations (default: as the export ran)")
    p.add_argument("--threads", type=int, default=2, help="engine threads (default 2)")
    p.add_argument("--trusted-key", action="append", metavar="PUB",
                   help="public key the bundle must be signed by (repeatable)")
    p.add_argument("--json", metavar="J", help="write the full report as JSON")
    p.add_argument("--quiet", action="store_true", help="the table only")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO, format="%(message)s", stream=sys.stderr)
    from .verify import verify_bundle

    engines = tuple(e.strip() for e in args.engine.split(",") if e.strip())
    try:
        report = verify_bundle(args.bundle, args.checkpoint, args.data, split=args.split, engines=engines,
                               layers=args.layers, eval_samples=args.eval_samples, branch_samples=args.branch_samples,
                               calib_split=args.calib_split, threads=args.threads, trusted_keys=args.trusted_key,
                               progress=not args.quiet)
    except PlopError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(report.table())
    if report.layers is not None:
        print()
        print(report.layers.table(limit=None if args.json is None else 20))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(report.to_dict(), f, indent=2, allow_nan=True)
            f.write("\n")
    return 0 if report.passed else 1


if __name__ == "__main__":
    sys.exit(main())
