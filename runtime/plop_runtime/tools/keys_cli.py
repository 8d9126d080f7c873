"""``plop-keys``: make an Ed25519 key pair, sign a bundle, verify a bundle's signature.

    plop-keys generate keys/vendor            # keys/vendor.key (private, 0600) + keys/vendor.pub
    plop-keys sign BUNDLE --key keys/vendor.key
    plop-keys verify BUNDLE --trusted keys/vendor.pub [--trusted other.pub]

Parses arguments and calls :mod:`plop_runtime.signing` / :func:`plop_runtime.bundle.load_bundle`.
"""

from __future__ import annotations

import argparse
import sys

from ..errors import PlopError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="plop-keys", description="Ed25519 keys and signatures for PLOP bundles.")
    sub = p.add_subparsers(dest="command", required=True)
    g = sub.add_parser("generate", help="write PREFIX.key (private, mode 0600) and PREFIX.pub (public)")
    g.add_argument("prefix", help="path prefix of the two files, e.g. keys/vendor")
    g.add_argument("--force", action="store_true", help="replace existing files")
    s = sub.add_parser("sign", help="sign BUNDLE/plop.json (writes BUNDLE/plop.sig)")
    s.add_argument("bundle")
    s.add_argument("--key", required=True, help="private key PEM")
    v = sub.add_parser("verify", help="load BUNDLE with its hashes and its signature checked")
    v.add_argument("bundle")
    v.add_argument("--trusted", action="append", required=True, metavar="PUB", help="trusted public key PEM (repeatable)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from .. import signing

    try:
        if args.command == "generate":
            private, public = signing.generate_keypair(args.prefix, overwrite=args.force)
            print(f"private key {private} (keep it off the vehicle)\npublic key  {public} "
                  f"(key id {signing.key_id(signing.load_public_key(public))})")
        elif args.command == "sign":
            print(signing.sign_bundle(args.bundle, args.key))
        else:
            from ..bundle import load_bundle

            bundle = load_bundle(args.bundle, trusted_keys=args.trusted)
            print(f"{bundle.path}: verified, signed by key {bundle.signed_by}")
    except PlopError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
