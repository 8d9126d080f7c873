"""Ed25519 signatures over a bundle's manifest (``plop.sig`` beside ``plop.json``).

What is signed: the exact bytes of ``plop.json``, prefixed by a context string (so a signature
made for a bundle cannot be replayed as a signature of anything else). plop.json records the
sha256 and size of model.onnx and of every external-data file, and model.onnx embeds plop.json:
the signature therefore covers every byte an engine runs. Hashes alone detect corruption; the
signature detects a consistent rewrite (new model, new hashes, new manifest) by anyone who does
not hold the private key.

``plop.sig`` is a small JSON object::

    {"format": "plop-signature", "version": 1, "algorithm": "ed25519",
     "key_id": "<sha256 of the raw 32-byte public key, hex>", "signature": "<base64, 64 bytes>"}

Keys are PEM files (PKCS#8 private key, SubjectPublicKeyInfo public key) as ``plop-keys generate``
writes them. The private key is written unencrypted with mode 0600: keep it on the build machine
(or in a hardware module), never in a vehicle image; the vehicle only needs the public key.

The signer signs only what verifies (:func:`sign_bundle` loads the bundle first: hashes, paths,
embedded manifest), and sets the release version and expiry inside plop.json before signing
(:mod:`plop_runtime.release`: the vehicle's anti-rollback and expiry checks read them).

The Ed25519 arithmetic is PyCA ``cryptography``'s (OpenSSL underneath): a maintained library with
constant-time implementations, rather than anything written here.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterable, Union

from .errors import KeyFileError, SignatureError
from .files import read_regular, write_atomic

SIGNATURE_NAME = "plop.sig"
SIGNATURE_FORMAT = "plop-signature"
SIGNATURE_VERSION = 1
CONTEXT = b"plop-bundle-manifest-signature-v1\x00"
MAX_SIGNATURE_BYTES = 64 * 1024
MAX_KEY_BYTES = 64 * 1024

# What ``trusted_keys`` entries may be: a PEM file path, PEM bytes, 32 raw public-key bytes, or a
# cryptography Ed25519PublicKey.
KeyLike = Union[str, os.PathLike, bytes, Any]


def _crypto():
    try:
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ed25519
    except ImportError:  # pragma: no cover - a core dependency of plop-runtime
        raise SignatureError("bundle signatures need the 'cryptography' package, which is not installed: "
                             "pip install plop-runtime (it is a core dependency)") from None
    return ed25519, serialization, InvalidSignature


def _raw_public(public_key: Any) -> bytes:
    _, serialization, _ = _crypto()
    return public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def key_id(public_key: Any) -> str:
    """sha256 of the raw 32-byte public key, hex: how plop.sig names the key that signed it."""
    return hashlib.sha256(_raw_public(public_key)).hexdigest()


def _read_small(path: Path, limit: int, what: str) -> bytes:
    """A key file's bytes: a regular file (never a FIFO or device: :mod:`plop_runtime.files`) of at most ``limit``."""
    return read_regular(path, what, KeyFileError, SignatureError, limit=limit, limit_error=SignatureError)


def load_public_key(key: KeyLike) -> Any:
    """An Ed25519 public key from a PEM path, PEM bytes, 32 raw bytes or a key object."""
    ed25519, serialization, _ = _crypto()
    if isinstance(key, ed25519.Ed25519PublicKey):
        return key
    if isinstance(key, ed25519.Ed25519PrivateKey):
        return key.public_key()
    if isinstance(key, (str, os.PathLike)):
        data = _read_small(Path(key), MAX_KEY_BYTES, "public key file")
        where = str(key)
    elif isinstance(key, (bytes, bytearray)):
        data, where = bytes(key), "public key bytes"
    else:
        raise SignatureError(f"trusted key must be a PEM file path, PEM bytes, 32 raw bytes or an Ed25519PublicKey, "
                             f"got {type(key).__name__}")
    if len(data) == 32 and not data.startswith(b"-----"):
        return ed25519.Ed25519PublicKey.from_public_bytes(data)
    try:
        loaded = serialization.load_pem_public_key(data)
    except (ValueError, TypeError) as exc:
        raise SignatureError(f"{where}: not a PEM public key ({exc}); make one with plop-keys generate") from None
    if not isinstance(loaded, ed25519.Ed25519PublicKey):
        raise SignatureError(f"{where}: a {type(loaded).__name__}, expected an Ed25519 public key")
    return loaded


def load_private_key(key: KeyLike) -> Any:
    """An Ed25519 private key from a PEM (PKCS#8) path, PEM bytes or a key object."""
    ed25519, serialization, _ = _crypto()
    if isinstance(key, ed25519.Ed25519PrivateKey):
        return key
    if isinstance(key, (str, os.PathLike)):
        data, where = _read_small(Path(key), MAX_KEY_BYTES, "private key file"), str(key)
    elif isinstance(key, (bytes, bytearray)):
        data, where = bytes(key), "private key bytes"
    else:
        raise SignatureError(f"signing key must be a PEM file path, PEM bytes or an Ed25519PrivateKey, "
                             f"got {type(key).__name__}")
    try:
        loaded = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise SignatureError(f"{where}: not an unencrypted PEM private key ({exc}); make one with "
                             f"plop-keys generate") from None
    if not isinstance(loaded, ed25519.Ed25519PrivateKey):
        raise SignatureError(f"{where}: a {type(loaded).__name__}, expected an Ed25519 private key")
    return loaded


def generate_keypair(prefix: str | Path, overwrite: bool = False) -> tuple[Path, Path]:
    """Write ``<prefix>.key`` (private, PKCS#8 PEM, mode 0600) and ``<prefix>.pub`` (public PEM).

    Refuses to replace existing files (a dangling symlink included) unless ``overwrite``; with
    ``overwrite`` a symlink is replaced, never written through. Each file is written to a
    temporary file in the same folder (the private one created with mode 0600) and moved into
    place, so no half-written key is ever visible. Returns (private path, public path).
    """
    ed25519, serialization, _ = _crypto()
    prefix = Path(prefix)
    private_path, public_path = prefix.with_name(prefix.name + ".key"), prefix.with_name(prefix.name + ".pub")
    if not overwrite:
        existing = [str(p) for p in (private_path, public_path) if p.exists() or p.is_symlink()]
        if existing:
            raise SignatureError(f"{existing} already exist; pass another name or overwrite=True (--force)")
    private = ed25519.Ed25519PrivateKey.generate()
    private_pem = private.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                        serialization.NoEncryption())
    public_pem = private.public_key().public_bytes(serialization.Encoding.PEM,
                                                   serialization.PublicFormat.SubjectPublicKeyInfo)
    try:
        prefix.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SignatureError(f"cannot create the key folder {prefix.parent}: {exc.strerror or exc}") from None
    written: list[Path] = []
    try:
        for path, data in ((private_path, private_pem), (public_path, public_pem)):
            _publish(path, data, overwrite)
            written.append(path)
    except BaseException:
        for path in written:  # never leave a private key without its public half (or the reverse)
            path.unlink(missing_ok=True)
        raise
    return private_path, public_path


def _publish(path: Path, data: bytes, overwrite: bool) -> None:
    """Write ``data`` to a private temporary file beside ``path`` (mode 0600), fsync it, then move it into
    place: ``os.replace`` with ``overwrite`` (a symlink at ``path`` is replaced, not followed), else a
    hard link, which fails when anything (a dangling symlink too) already has the name."""
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.tmp-")
    except OSError as exc:
        raise SignatureError(f"cannot write {path}: {exc.strerror or exc}") from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if overwrite:
            os.replace(tmp, path)
        else:
            os.link(tmp, path)
    except FileExistsError:
        raise SignatureError(f"{path} already exists (a file or a symlink); pass another name or overwrite=True "
                             f"(--force)") from None
    except OSError as exc:
        raise SignatureError(f"cannot write {path}: {exc.strerror or exc}") from None
    finally:
        Path(tmp).unlink(missing_ok=True)


def sign_manifest(manifest_bytes: bytes, private_key: KeyLike) -> dict[str, Any]:
    """The plop.sig record for these exact plop.json bytes."""
    key = load_private_key(private_key)
    signature = key.sign(CONTEXT + bytes(manifest_bytes))
    return {"format": SIGNATURE_FORMAT, "version": SIGNATURE_VERSION, "algorithm": "ed25519",
            "key_id": key_id(key.public_key()), "signature": base64.b64encode(signature).decode("ascii")}


def sign_bundle(folder: str | Path, private_key: KeyLike, release: Any = None) -> Path:
    """Sign ``folder``/plop.json after verifying the bundle: write ``folder``/plop.sig atomically. Returns its path.

    Only what verifies is signed: the bundle is loaded first (:func:`plop_runtime.bundle.load_bundle`
    without keys: every file's size and sha256, the path checks, the manifest embedded in model.onnx),
    so a folder whose files no longer match its manifest is refused (IntegrityError and the other
    BundleErrors) instead of being signed, and the signature covers the exact plop.json bytes that
    were verified. release: a :class:`plop_runtime.release.Release` (version, expiry) written into
    plop.json's ``release`` before signing (plop.json is replaced atomically); None keeps the one it
    has.
    """
    from .bundle import MAX_MANIFEST_BYTES, load_bundle, parse_manifest
    from .errors import BundleFileError, BundleNotFoundError

    folder = Path(folder)
    manifest = folder / "plop.json"
    if manifest.is_symlink():
        raise SignatureError(f"{manifest} is a symlink; sign the folder plop-export wrote (real files only)")
    key = load_private_key(private_key)  # a bad key fails before anything is read or written
    bundle = load_bundle(folder)
    data = read_regular(manifest, "plop.json", BundleFileError, BundleNotFoundError, limit=MAX_MANIFEST_BYTES)
    if hashlib.sha256(data).hexdigest() != bundle.manifest_sha256:
        raise SignatureError(f"{manifest} changed while the bundle was being verified; sign it again")
    if release is not None:
        from .release import RELEASE_KEY, Release

        if not isinstance(release, Release):
            raise SignatureError(f"release must be a plop_runtime.release.Release, got {type(release).__name__}")
        content = dict(bundle.manifest)
        content[RELEASE_KEY] = release.to_manifest()
        data = (json.dumps(content, indent=2, allow_nan=False) + "\n").encode("utf-8")
        parse_manifest(data, str(manifest))  # the schema holds for what is about to be signed
        write_atomic(manifest, data)
    write_atomic(folder / SIGNATURE_NAME, (json.dumps(sign_manifest(data, key), indent=2) + "\n").encode("utf-8"))
    return folder / SIGNATURE_NAME


def trusted_key_ids(trusted_keys: Iterable[KeyLike]) -> dict[str, Any]:
    """key id -> public key for every trusted key (at least one)."""
    if isinstance(trusted_keys, (str, os.PathLike, bytes, bytearray)):
        trusted_keys = [trusted_keys]
    try:
        keys = [load_public_key(k) for k in trusted_keys]
    except TypeError:
        raise SignatureError(f"trusted_keys must be a list of public keys, got {type(trusted_keys).__name__}") from None
    if not keys:
        raise SignatureError("trusted_keys is empty: give at least one public key, or None to skip signature checks")
    return {key_id(k): k for k in keys}


def verify_manifest(manifest_bytes: bytes, signature_bytes: bytes | None, trusted_keys: Iterable[KeyLike],
                    where: str = "bundle") -> str:
    """Check ``signature_bytes`` (plop.sig content) signs ``manifest_bytes`` with a trusted key.

    Returns the key id that signed. Raises SignatureError: unsigned, unreadable signature file,
    signed by an untrusted key, or a signature that does not verify (the manifest changed).
    """
    _, _, invalid_signature = _crypto()
    keys = trusted_key_ids(trusted_keys)
    if signature_bytes is None:
        raise SignatureError(f"{where} is unsigned ({SIGNATURE_NAME} is missing) and trusted keys were given; "
                             f"sign it at export (plop-export --sign KEY) or with plop-keys sign")
    try:
        record = json.loads(signature_bytes.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        raise SignatureError(f"{where}: {SIGNATURE_NAME} is not valid JSON; re-sign the bundle") from None
    if not isinstance(record, dict) or record.get("format") != SIGNATURE_FORMAT:
        raise SignatureError(f"{where}: {SIGNATURE_NAME} is not a plop signature (format "
                             f"{record.get('format') if isinstance(record, dict) else type(record).__name__!r})")
    if record.get("version") != SIGNATURE_VERSION or record.get("algorithm") != "ed25519":
        raise SignatureError(f"{where}: {SIGNATURE_NAME} has version {record.get('version')!r} / algorithm "
                             f"{record.get('algorithm')!r}; this plop-runtime verifies version {SIGNATURE_VERSION} ed25519")
    kid, sig_text = record.get("key_id"), record.get("signature")
    if not isinstance(kid, str) or not isinstance(sig_text, str):
        raise SignatureError(f"{where}: {SIGNATURE_NAME} needs string fields key_id and signature")
    key = keys.get(kid)
    if key is None:
        raise SignatureError(f"{where} is signed by key {kid[:16]}..., which is not among the trusted keys "
                             f"{[k[:16] for k in keys]}; refused (re-signed by someone else, or the wrong key list)")
    try:
        signature = base64.b64decode(sig_text, validate=True)
    except (binascii.Error, ValueError):
        raise SignatureError(f"{where}: {SIGNATURE_NAME} signature is not base64") from None
    try:
        key.verify(signature, CONTEXT + bytes(manifest_bytes))
    except invalid_signature:
        raise SignatureError(f"{where}: the signature by trusted key {kid[:16]}... does not match plop.json: the "
                             f"manifest was modified after signing; refused, re-export or re-copy the bundle") from None
    return kid
