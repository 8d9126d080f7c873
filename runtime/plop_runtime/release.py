"""Anti-rollback and expiry: a release version and an expiry time inside the signed manifest.

What vehicle update systems (Uptane, TUF) check beyond a valid signature: that the software is not
older than what the vehicle already runs (a validly signed old bundle with a known flaw must not
load again) and that its metadata has not expired (a signed bundle kept back by an attacker for
years stops loading). plop.json carries, when signed by ``plop-keys sign`` or ``plop-export
--sign``::

    "release": {"version": 1766000000, "expires": "2027-12-19T10:00:00Z"}

version: a positive integer that grows with every release (the signing tools default to the
signing time in Unix seconds, so that a later signature gets a larger number); expires: UTC time
in ISO 8601 (``...Z``), or null for no expiry. Both are inside the signed bytes, so only the key
holder can set them; they are not part of the manifest embedded in model.onnx (they are set at
signing, after the model is written), and they are trusted only when a signature was checked.

The vehicle keeps a small **state file** it owns (``state_file=``): the version and the plop.json
sha256 of the last bundle it accepted. A bundle with a lower version is refused
(:class:`~plop_runtime.errors.RollbackError`), the same version is accepted only for the same
plop.json (a restart), a higher version is accepted and recorded. The state file is written
atomically (a temporary file in the same folder, fsync, rename, fsync of the folder), so a power
cut leaves the old or the new state, never a torn one; a state file that cannot be read is an
error (fail closed), never an empty state.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import ExpiredBundleError, ReleaseError, ReleaseStateFileError, RollbackError
from .files import read_regular, write_atomic

RELEASE_KEY = "release"
STATE_FORMAT = "plop-release-state"
STATE_VERSION = 1
MAX_RELEASE_VERSION = 2**53  # JSON numbers stay exact below this
MAX_STATE_BYTES = 64 * 1024
DEFAULT_VALID_DAYS = 365.0
TIME_PATTERN = r"^\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}Z$"

# The manifest schema of the field (plop_runtime.bundle.MANIFEST_JSON_SCHEMA reads it).
RELEASE_SCHEMA: dict[str, Any] = {
    "type": "object", "required": ["version", "expires"], "additionalProperties": False,
    "properties": {"version": {"type": "integer", "minimum": 1, "maximum": MAX_RELEASE_VERSION},
                   "expires": {"type": ["string", "null"], "pattern": TIME_PATTERN}},
}


def format_time(seconds: float) -> str:
    """Unix seconds as the manifest's UTC form, e.g. ``2027-12-19T10:00:00Z``."""
    return datetime.datetime.fromtimestamp(int(seconds), datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def parse_time(text: str, where: str = "release.expires") -> float:
    """The manifest's UTC time form as Unix seconds (ReleaseError when malformed)."""
    if not isinstance(text, str) or not re.fullmatch(TIME_PATTERN, text):
        raise ReleaseError(f"{where}: {text!r} is not a UTC time like 2027-12-19T10:00:00Z")
    try:
        moment = datetime.datetime.strptime(text, "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=datetime.timezone.utc)
    except ValueError as exc:
        raise ReleaseError(f"{where}: {text!r} is not a valid date ({exc})") from None
    return moment.timestamp()


def clock(now: float | datetime.datetime | None) -> float:
    """``now`` as Unix seconds (None: this computer's clock). ReleaseError for anything else."""
    if now is None:
        return time.time()
    if isinstance(now, datetime.datetime):
        if now.tzinfo is None:
            raise ReleaseError("now: a datetime without a time zone is ambiguous; give an aware datetime (UTC) or "
                               "Unix seconds")
        return now.timestamp()
    if isinstance(now, bool) or not isinstance(now, (int, float)) or not math.isfinite(now):
        raise ReleaseError(f"now must be Unix seconds (a finite number) or an aware datetime, got {now!r}")
    return float(now)


@dataclass(frozen=True)
class Release:
    """A bundle's release metadata. version: > 0, grows with every release; expires: Unix seconds or None."""

    version: int
    expires: float | None = None

    def __post_init__(self) -> None:
        v = self.version
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= MAX_RELEASE_VERSION:
            raise ReleaseError(f"release version must be an integer in 1..{MAX_RELEASE_VERSION}, got {v!r}")
        if self.expires is not None and (isinstance(self.expires, bool) or not isinstance(self.expires, (int, float))
                                         or not math.isfinite(self.expires)):
            raise ReleaseError(f"release expiry must be Unix seconds or None, got {self.expires!r}")

    @classmethod
    def new(cls, version: int | None = None, valid_days: float | None = DEFAULT_VALID_DAYS,
            now: float | datetime.datetime | None = None) -> "Release":
        """A release signed now: ``version`` (default: the signing time in Unix seconds), expiring
        ``valid_days`` after ``now`` (None: never)."""
        start = clock(now)
        if valid_days is not None and (isinstance(valid_days, bool) or not isinstance(valid_days, (int, float))
                                       or not math.isfinite(valid_days) or valid_days <= 0):
            raise ReleaseError(f"valid_days must be a number of days > 0 (or None for no expiry), got {valid_days!r}")
        expires = None if valid_days is None else float(int(start + valid_days * 86400.0))
        return cls(int(start) if version is None else version, expires)

    def to_manifest(self) -> dict[str, Any]:
        return {"version": self.version, "expires": None if self.expires is None else format_time(self.expires)}

    @classmethod
    def from_manifest(cls, manifest: dict[str, Any]) -> "Release | None":
        """The manifest's release (None when it has none); the field was validated with the schema."""
        entry = manifest.get(RELEASE_KEY)
        if entry is None:
            return None
        expires = entry.get("expires")
        return cls(int(entry["version"]), None if expires is None else parse_time(expires))


def check_expiry(release: Release | None, now: float | datetime.datetime | None, where: str) -> None:
    """ExpiredBundleError when ``release`` expired before ``now`` (nothing to check without an expiry)."""
    if release is None or release.expires is None:
        return
    moment = clock(now)
    if moment > release.expires:
        raise ExpiredBundleError(f"{where}: release {release.version} expired at {format_time(release.expires)} "
                                 f"(now {format_time(moment)}); refused. Install a newer bundle, or check this "
                                 f"computer's clock")


class ReleaseState:
    """The integrator's record of the last accepted release: one JSON file, written atomically."""

    def __init__(self, path: str | os.PathLike) -> None:
        if not isinstance(path, (str, os.PathLike)):
            raise ReleaseError(f"state_file must be a file path, got {type(path).__name__}")
        self.path = Path(path)

    def read(self) -> dict[str, Any] | None:
        """The recorded state, or None when the file does not exist yet (first bundle)."""
        if not self.path.exists() and not self.path.is_symlink():
            return None
        data = read_regular(self.path, "release state file", ReleaseStateFileError, ReleaseError, limit=MAX_STATE_BYTES)
        try:
            state = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError):
            raise ReleaseError(f"release state file {self.path} is not valid JSON; refusing every bundle until it is "
                               f"repaired (it records the last accepted version)") from None
        ok = (isinstance(state, dict) and state.get("format") == STATE_FORMAT and state.get("version") == STATE_VERSION
              and isinstance(state.get("release_version"), int) and not isinstance(state.get("release_version"), bool)
              and isinstance(state.get("manifest_sha256"), str))
        if not ok:
            raise ReleaseError(f"release state file {self.path} is not a {STATE_FORMAT} version {STATE_VERSION} record; "
                               f"refusing every bundle until it is repaired")
        return state

    def check(self, release: Release | None, manifest_sha256: str, where: str) -> None:
        """RollbackError unless ``release`` may be accepted after the recorded one."""
        if release is None:
            raise RollbackError(f"{where} carries no signed release version, and a release state file ({self.path}) "
                                f"was given; sign it with plop-keys sign (or plop-export --sign), which sets one")
        state = self.read()
        if state is None:
            return
        last = state["release_version"]
        if release.version < last:
            raise RollbackError(f"{where} is release {release.version}, older than release {last} this vehicle "
                                f"already accepted ({self.path}); refused (rollback). Install release {last} or newer")
        if release.version == last and manifest_sha256 != state["manifest_sha256"]:
            raise RollbackError(f"{where} is release {release.version}, which this vehicle already accepted with "
                                f"another plop.json (sha256 {state['manifest_sha256'][:16]}..., this one "
                                f"{manifest_sha256[:16]}...); one version number names one release: refused")

    def record(self, release: Release, manifest_sha256: str, key_id: str | None) -> None:
        """Write the accepted release atomically (temporary file, fsync, rename, fsync of the folder)."""
        state = self.read()
        if state is not None and state["release_version"] == release.version:
            return  # the same release again (checked by check()): nothing changes
        record = {"format": STATE_FORMAT, "version": STATE_VERSION, "release_version": release.version,
                  "manifest_sha256": manifest_sha256, "key_id": key_id, "accepted_at": format_time(time.time())}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(self.path, (json.dumps(record, indent=2) + "\n").encode("utf-8"))
