"""``plop-keys``: make an Ed25519 key pair, sign a bundle, verify a bundle's signature.

    plop-keys generate keys/vendor            # keys/vendor.key (private, 0600) + keys/vendor.pub
    plop-keys sign BUNDLE --key keys/vendor.key [--release-version N] [--valid-days D | --no-expiry]
    plop-keys verify BUNDLE --trusted keys/vendor.pub [--trusted other.pub] [--state-file S]

``sign`` verifies the bundle first (only what verifies is signed) and writes the release version
(default: the signing time in Unix seconds) and expiry (default: 365 days) into plop.json before
signing it (:mod:`plop_runtime.release`).

Parses arguments and calls :mod:`plop_runtime.signing` / :func:`plop_runtime.bundle.load_bundle`.
"""

from __future__ import annotations

import argparse
import sys

from ..errors import PlopError
from ..release import DEFAULT_VALID_DAYS


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="plop-keys", description="Ed25519 keys and signatures for PLOP bundles.")
    sub = p.add_subparsers(dest="command", required=True)
    g = sub.add_parser("generate", help="write PREFIX.key (private, mode 0600) and PREFIX.pub (public)")
    g.add_argument("prefix", help="path prefix of the two files, e.g. keys/vendor")
    g.add_argument("--force", action="store_true", help="replace existing files")
    s = sub.add_parser("sign", help="sign BUNDLE/plop.json (writes BUNDLE/plop.sig)")
    s.add_argument("bundle")
    s.add_argument("--key", required=True, help="private key PEM")
    add_release_arguments(s)
    v = sub.add_parser("verify", help="load BUNDLE with its hashes and its signature checked")
    v.add_argument("bundle")
    v.add_argument("--trusted", action="append", required=True, metavar="PUB", help="trusted public key PEM (repeatable)")
    v.add_argument("--state-file", default=None, help="release state file: refuse a release older than the one it "
                   "records, record this one when accepted")
    return p


def add_release_arguments(p: argparse.ArgumentParser) -> None:
    """--release-version / --valid-days / --no-expiry (shared with plop-export --sign)."""
    p.add_argument("--release-version", type=int, default=None, metavar="N",
                   help="monotonic release version written into the signed plop.json (default: the signing time in "
                        "Unix seconds); a vehicle with a release state file refuses any lower version")
    expiry = p.add_mutually_exclusive_group()
    expiry.add_argument("--valid-days", type=float, default=DEFAULT_VALID_DAYS, metavar="D",
                        help=f"the signed release expires D days after signing (default {DEFAULT_VALID_DAYS:g})")
    expiry.add_argument("--no-expiry", action="store_true", help="sign a release that never expires")


def release_from_args(args: argparse.Namespace):
    """The Release the release arguments ask for (signed now)."""
    from ..release import Release

    return Release.new(args.release_version, None if args.no_expiry else args.valid_days)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from .. import signing

    try:
        if args.command == "generate":
            private, public = signing.generate_keypair(args.prefix, overwrite=args.force)
            print(f"private key {private} (keep it off the vehicle)\npublic key  {public} "
                  f"(key id {signing.key_id(signing.load_public_key(public))})")
        elif args.command == "sign":
            release = release_from_args(args)
            path = signing.sign_bundle(args.bundle, args.key, release=release)
            print(f"{path} (release {release.version}, "
                  f"{'no expiry' if release.expires is None else 'expires ' + release.to_manifest()['expires']})")
        else:
            from ..bundle import load_bundle

            bundle = load_bundle(args.bundle, trusted_keys=args.trusted, state_file=args.state_file)
            release = bundle.release
            print(f"{bundle.path}: verified, signed by key {bundle.signed_by}"
                  + (f", release {release.version}" if release is not None else ", no release version"))
    except PlopError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
