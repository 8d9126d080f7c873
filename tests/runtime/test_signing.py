"""Bundle signatures: with trusted keys, only a bundle signed by one of them loads.

Hashes catch corruption; these tests are about a consistent rewrite, where the attacker changes
the model and recomputes every hash and the embedded manifest (bundle_factory.reembed), which
hash checks alone cannot see.
"""

from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest

import bundle_factory as bf
from plop_runtime import Predictor
from plop_runtime.bundle import load_bundle
from plop_runtime.errors import SignatureError
from plop_runtime.tools.keys_cli import main as keys_main
from plop_runtime.signing import (SIGNATURE_NAME, generate_keypair, key_id, load_public_key, sign_bundle,
                                  verify_manifest)


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    root = tmp_path_factory.mktemp("keys")
    vendor = generate_keypair(root / "vendor")
    attacker = generate_keypair(root / "attacker")
    return {"vendor": vendor, "attacker": attacker}


@pytest.fixture
def signed(tmp_path, keys):
    return bf.make_bundle(tmp_path, sign_key=keys["vendor"][0])


def test_generated_keys_are_pem_and_the_private_one_is_private(keys, tmp_path):
    private, public = keys["vendor"]
    assert private.read_bytes().startswith(b"-----BEGIN PRIVATE KEY-----")
    assert public.read_bytes().startswith(b"-----BEGIN PUBLIC KEY-----")
    assert stat.S_IMODE(os.stat(private).st_mode) == 0o600
    with pytest.raises(SignatureError, match="already exist"):
        generate_keypair(private.with_suffix(""))
    raw = load_public_key(public)
    assert len(key_id(raw)) == 64 and load_public_key(raw) is raw


def test_a_signed_bundle_loads_with_its_key_and_without_keys(signed, keys):
    b = load_bundle(signed, trusted_keys=[keys["vendor"][1]])
    assert b.signed_by == key_id(load_public_key(keys["vendor"][1]))
    assert load_bundle(signed).signed_by is None  # no keys: hashes only, as before
    # Several trusted keys: any one of them will do.
    assert load_bundle(signed, trusted_keys=[keys["attacker"][1], keys["vendor"][1]]).signed_by == b.signed_by
    with Predictor.from_bundle(signed, trusted_keys=[keys["vendor"][1]]) as p:
        assert p.bundle.signed_by == b.signed_by


def test_signed_at_export_through_the_cli_flag(tmp_path, keys, tiny_checkpoint_path):
    from plop_export.cli import main

    out = tmp_path / "cli-bundle"
    assert main([str(tiny_checkpoint_path), "--out", str(out), "--sign", str(keys["vendor"][0]), "--quiet"]) == 0
    assert (out / SIGNATURE_NAME).is_file()
    assert load_bundle(out, trusted_keys=[keys["vendor"][1]]).signed_by is not None
    assert main([str(tiny_checkpoint_path), "--out", str(tmp_path / "x"), "--sign", str(keys["vendor"][1]),
                 "--quiet"]) == 2  # a public key is not a signing key: refused before the export
    assert not (tmp_path / "x").exists()


def test_unsigned_bundle_is_refused_when_keys_are_given(tmp_path, keys):
    folder = bf.make_bundle(tmp_path)
    with pytest.raises(SignatureError, match=r"is unsigned \(plop.sig is missing\) and trusted keys were given"):
        load_bundle(folder, trusted_keys=[keys["vendor"][1]])
    with pytest.raises(SignatureError, match="unsigned"):
        Predictor.from_bundle(folder, trusted_keys=[keys["vendor"][1]])


def test_wrong_key_is_refused(signed, keys):
    with pytest.raises(SignatureError, match=r"signed by key [0-9a-f]{16}\.\.\., which is not among the trusted keys"):
        load_bundle(signed, trusted_keys=[keys["attacker"][1]])


def test_tampered_bundle_is_refused(signed, keys):
    """A consistent rewrite (other weights, all hashes and the embedded copy recomputed) passes the hash
    checks, and fails the signature."""
    other = bf.make_bundle(signed.parent / "other", seed=1)
    (signed / "model.onnx").write_bytes((other / "model.onnx").read_bytes())
    bf.reembed(signed, bf.manifest(signed))
    load_bundle(signed)  # the hashes alone cannot tell
    with pytest.raises(SignatureError, match="does not match plop.json: the manifest was modified after signing"):
        load_bundle(signed, trusted_keys=[keys["vendor"][1]])


def test_a_one_byte_change_of_plop_json_is_refused(signed, keys):
    text = (signed / "plop.json").read_bytes()
    (signed / "plop.json").write_bytes(text.replace(b'"fp32"', b'"fp32" ', 1))  # same JSON, other bytes
    with pytest.raises(SignatureError, match="does not match plop.json"):
        load_bundle(signed, trusted_keys=[keys["vendor"][1]])


def test_re_signed_by_an_attacker_is_refused(signed, keys):
    other = bf.make_bundle(signed.parent / "other", seed=1)
    (signed / "model.onnx").write_bytes((other / "model.onnx").read_bytes())
    bf.reembed(signed, bf.manifest(signed))
    sign_bundle(signed, keys["attacker"][0])  # a valid signature, by the wrong key
    assert load_bundle(signed, trusted_keys=[keys["attacker"][1]]).signed_by is not None
    with pytest.raises(SignatureError, match="not among the trusted keys"):
        load_bundle(signed, trusted_keys=[keys["vendor"][1]])
    # Relabelling the attacker's signature with the vendor's key id does not help either.
    record = json.loads((signed / SIGNATURE_NAME).read_text())
    record["key_id"] = key_id(load_public_key(keys["vendor"][1]))
    (signed / SIGNATURE_NAME).write_text(json.dumps(record))
    with pytest.raises(SignatureError, match="does not match plop.json"):
        load_bundle(signed, trusted_keys=[keys["vendor"][1]])


@pytest.mark.parametrize("content, match", [
    (b"", "not valid JSON"), (b"\xff\xfe", "not valid JSON"), (b"[1, 2]", "not a plop signature"),
    (b'{"format": "plop-signature", "version": 2, "algorithm": "ed25519"}', "version 2"),
    (b'{"format": "plop-signature", "version": 1, "algorithm": "rsa"}', "algorithm 'rsa'"),
    (b'{"format": "plop-signature", "version": 1, "algorithm": "ed25519", "key_id": 5, "signature": "x"}',
     "string fields"),
    (b"[" * 60000, "not valid JSON"),
    (b"x" * (65 * 1024), "more than the 65536 this loader accepts"),
])
def test_malformed_signature_files_are_signature_errors(signed, keys, content, match):
    (signed / SIGNATURE_NAME).write_bytes(content)
    with pytest.raises(SignatureError, match=match):
        load_bundle(signed, trusted_keys=[keys["vendor"][1]])


def test_signature_symlinked_out_of_the_bundle_is_refused(signed, keys, tmp_path):
    from plop_runtime.errors import UnsafePathError

    outside = tmp_path / "elsewhere.sig"
    (signed / SIGNATURE_NAME).rename(outside)
    os.symlink(outside, signed / SIGNATURE_NAME)
    with pytest.raises(UnsafePathError, match="outside the bundle folder"):
        load_bundle(signed, trusted_keys=[keys["vendor"][1]])


@pytest.mark.parametrize("trusted, match", [([], "trusted_keys is empty"), ([b"not a key"], "not a PEM public key"),
                                            ([42], "must be a PEM file path"), (7, "must be a list")])
def test_bad_trusted_key_lists_are_signature_errors(signed, trusted, match):
    with pytest.raises(SignatureError, match=match):
        load_bundle(signed, trusted_keys=trusted)


def test_a_public_key_cannot_sign(signed, keys):
    with pytest.raises(SignatureError, match="not an unencrypted PEM private key"):
        sign_bundle(signed, keys["vendor"][1])


def test_verify_manifest_binds_the_exact_bytes(keys):
    from plop_runtime.signing import sign_manifest

    record = json.dumps(sign_manifest(b"abc", keys["vendor"][0])).encode()
    assert verify_manifest(b"abc", record, [keys["vendor"][1]])
    with pytest.raises(SignatureError, match="does not match"):
        verify_manifest(b"abd", record, [keys["vendor"][1]])


def test_plop_keys_cli(tmp_path, keys, capsys):
    assert keys_main(["generate", str(tmp_path / "k")]) == 0
    assert (tmp_path / "k.key").is_file() and (tmp_path / "k.pub").is_file()
    assert keys_main(["generate", str(tmp_path / "k")]) == 2  # refuses to overwrite
    folder = bf.make_bundle(tmp_path)
    assert keys_main(["sign", str(folder), "--key", str(tmp_path / "k.key")]) == 0
    assert keys_main(["verify", str(folder), "--trusted", str(tmp_path / "k.pub")]) == 0
    assert "verified, signed by key" in capsys.readouterr().out
    assert keys_main(["verify", str(folder), "--trusted", str(keys["vendor"][1])]) == 2
    assert "not among the trusted keys" in capsys.readouterr().err


def test_signed_prediction_matches_unsigned(signed, keys, tmp_path):
    from plop_runtime.tools.replay import procedural_drive

    frames = procedural_drive(3, points=300, vehicles=2, image_size=(36, 64))
    with Predictor.from_bundle(signed, trusted_keys=[keys["vendor"][1]], threads=1) as a, \
            Predictor.from_bundle(bf.make_bundle(tmp_path / "u"), threads=1) as b:
        np.testing.assert_array_equal(a.predict(frames).ego.means, b.predict(frames).ego.means)


# --- a verification is bound to the key set it was made with (issue 26, class 2) ------------------

def test_a_bundle_verified_for_other_keys_is_verified_again_or_refused(signed, keys):
    vendor, attacker = keys["vendor"][1], keys["attacker"][1]
    vendor_id, attacker_id = key_id(load_public_key(vendor)), key_id(load_public_key(attacker))
    by_vendor = load_bundle(signed, trusted_keys=[vendor])
    assert by_vendor.trusted_key_ids == frozenset({vendor_id})
    # Verified for the vendor's key: with only the attacker's key trusted it must not load.
    with pytest.raises(SignatureError, match="not among the trusted keys"):
        Predictor.from_bundle(by_vendor, trusted_keys=[attacker])
    with Predictor.from_bundle(by_vendor, trusted_keys=[vendor], threads=1) as p:
        assert p.bundle is by_vendor  # the same key set: nothing to do again
    with Predictor.from_bundle(by_vendor, trusted_keys=[attacker, vendor], threads=1) as p:
        assert p.bundle.trusted_key_ids == frozenset({vendor_id, attacker_id}) and p.bundle.signed_by == vendor_id
    unchecked = load_bundle(signed)  # hashes only
    assert unchecked.trusted_key_ids is None
    with Predictor.from_bundle(unchecked, trusted_keys=[vendor], threads=1) as p:
        assert p.bundle.signed_by == vendor_id  # verified again from the folder


def test_a_bundle_signed_by_an_attacker_and_verified_for_his_key_is_refused_for_the_vendors(signed, keys):
    sign_bundle(signed, keys["attacker"][0])
    by_attacker = load_bundle(signed, trusted_keys=[keys["attacker"][1]])
    with pytest.raises(SignatureError, match="not among the trusted keys"):
        Predictor.from_bundle(by_attacker, trusted_keys=[keys["vendor"][1]])


def test_a_bundle_object_whose_folder_changed_since_is_refused(signed, keys, tmp_path):
    loaded = load_bundle(signed)
    other = bf.make_bundle(tmp_path / "other", seed=1, sign_key=keys["vendor"][0])
    for name in ("model.onnx", "plop.json", SIGNATURE_NAME):
        (signed / name).write_bytes((other / name).read_bytes())
    with pytest.raises(SignatureError, match="now holds another bundle"):
        Predictor.from_bundle(loaded, trusted_keys=[keys["vendor"][1]])


# --- the signer signs only what verifies (issue 26, class 3) ----------------------------------------

def test_signing_refuses_a_bundle_whose_files_no_longer_match_its_manifest(tmp_path, keys, capsys):
    from plop_runtime.errors import IntegrityError, ManifestError

    folder = bf.make_bundle(tmp_path)
    other = bf.make_bundle(tmp_path / "other", seed=1)
    (folder / "model.onnx").write_bytes((other / "model.onnx").read_bytes())  # hashes in plop.json now wrong
    with pytest.raises(IntegrityError, match="model.onnx: (size|sha256) mismatch"):
        sign_bundle(folder, keys["vendor"][0])
    assert not (folder / SIGNATURE_NAME).exists()
    assert keys_main(["sign", str(folder), "--key", str(keys["vendor"][0])]) == 2
    assert "mismatch" in capsys.readouterr().err and not (folder / SIGNATURE_NAME).exists()
    bf.rehash(folder)  # consistent hashes, but the model embeds another model's manifest: still refused
    manifest = bf.manifest(folder)
    manifest["config"]["sigma_min"] = 0.5
    bf.save(folder, manifest)
    with pytest.raises(ManifestError, match="manifest from another model"):
        sign_bundle(folder, keys["vendor"][0])
    assert not (folder / SIGNATURE_NAME).exists()


def test_key_generation_over_a_dangling_symlink_is_a_typed_error(tmp_path, capsys):
    target = tmp_path / "elsewhere" / "stolen.key"
    os.symlink(target, tmp_path / "k.key")  # dangling: the target does not exist
    with pytest.raises(SignatureError, match=r"already exist"):
        generate_keypair(tmp_path / "k")
    assert keys_main(["generate", str(tmp_path / "k")]) == 2
    err = capsys.readouterr().err
    assert "already exist" in err and "Traceback" not in err
    assert not (tmp_path / "k.pub").exists()
    # --force replaces the link itself: the private key is never written through it.
    assert keys_main(["generate", str(tmp_path / "k"), "--force"]) == 0
    assert not (tmp_path / "k.key").is_symlink() and not target.exists()
    assert stat.S_IMODE(os.stat(tmp_path / "k.key").st_mode) == 0o600
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary file left
