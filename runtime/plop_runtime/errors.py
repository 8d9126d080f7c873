"""One exception root for the whole project.

Every failure a user can cause is a subclass of :class:`PlopError`; the message says what was
expected, what was found and what to do. The toolchain (plop_deploy, plop_export) raises these too,
so vehicle software and scripts catch one type.
"""

from __future__ import annotations


class PlopError(Exception):
    """Root of every error this project raises on purpose."""


class SpecialFileError(PlopError):
    """A path that must be a regular file is a FIFO, a device, a socket or a folder (plop_runtime.files).

    Raised as one of the subclasses below, so that it is also the error of the domain the file
    belongs to (a bundle, a key, a dataset, a checkpoint, a config)."""


class ConfigError(PlopError, ValueError):
    """A configuration value is out of range or inconsistent."""


class ConfigFileError(ConfigError, SpecialFileError):
    """A configuration file is not a regular file."""


class InputError(PlopError, ValueError):
    """A runtime input (image, sweep, detections, poses, command, timestamp) is unusable."""


class CommandError(InputError):
    """The navigation command is not one of the model's commands."""


class TimestampError(InputError):
    """A frame is not newer than the previous one."""


class FrameRateError(TimestampError):
    """The stream's timestamps cannot be placed on the model's time grid (see plop_runtime.tracks)."""


class BundleError(PlopError):
    """A deployment bundle cannot be used."""


class BundleNotFoundError(BundleError, FileNotFoundError):
    """The bundle folder or one of its files is missing."""


class ManifestError(BundleError):
    """plop.json is missing a field, malformed, or disagrees with the model it sits beside."""


class SchemaVersionError(BundleError):
    """The bundle was written by a newer schema than this runtime knows."""


class IntegrityError(BundleError):
    """A file's sha256 does not match the one recorded in the manifest."""


class UnsafePathError(BundleError):
    """A file reference points outside the bundle folder (absolute, '..', or a symlink out)."""


class ModelFormatError(BundleError):
    """The ONNX file is truncated, garbage, or not the graph the manifest describes."""


class OutputContractError(ModelFormatError):
    """The graph's outputs (names, shapes, dtypes) differ from what plop.json declares."""


class ProbeValueError(OutputContractError):
    """The load-time probe inference gave non-finite or invalid values (NaN weights, sigma <= 0, ...)."""


class SignatureError(BundleError):
    """Trusted keys were given and the bundle is unsigned, signed by another key, or its signature fails."""


class BundleFileError(UnsafePathError, SpecialFileError):
    """A bundle file (plop.json, plop.sig, model.onnx, external data) is not a regular file."""


class ReleaseError(BundleError):
    """The signed release metadata (plop.json ``release``: version, expiry) refuses this bundle."""


class RollbackError(ReleaseError):
    """The bundle's release version is older than (or reuses) the last one this vehicle accepted."""


class ExpiredBundleError(ReleaseError):
    """The bundle's signed expiry time has passed."""


class ReleaseStateFileError(ReleaseError, SpecialFileError):
    """The release state file is not a regular file."""


class ResourceLimitError(BundleError):
    """A bundle file or a configuration size is beyond the runtime's bounds (refused before allocating)."""


class KeyFileError(SignatureError, SpecialFileError):
    """A key file (trusted public key, signing key) is not a regular file."""


class EngineError(PlopError):
    """An inference engine failed to load or run."""


class EngineUnavailableError(EngineError, ImportError):
    """The requested engine is unknown or its package is not installed."""


class FeedError(EngineError, ValueError):
    """Feeds given to an engine do not match the declared inputs (names, dtypes, shapes)."""


class DataError(PlopError):
    """A dataset directory, drive log or sample shard is missing, partial or malformed."""


class DataFileError(DataError, SpecialFileError):
    """A drive-log or sample file (or dataset.json) is not a regular file."""


class SampleMismatchError(DataError):
    """Samples on disk were built with preprocessing a model config does not share."""


class CheckpointError(PlopError):
    """A checkpoint cannot be loaded."""


class CheckpointFileError(CheckpointError, SpecialFileError):
    """The checkpoint path is not a regular file."""


class CheckpointFormatError(CheckpointError):
    """The checkpoint has an unknown format version or unexpected content."""


class CheckpointCorruptError(CheckpointError):
    """The checkpoint file is truncated or not a checkpoint at all."""


class UnsafeCheckpointError(CheckpointError):
    """The checkpoint holds objects that would need code execution to load."""


class ConfigMismatchError(CheckpointError):
    """The checkpoint's weights do not fit the configuration it carries (or the one asked for)."""


class SourceMismatchError(CheckpointError):
    """The checkpoint given is not the one a bundle's manifest says it was exported from."""


class ExportError(PlopError):
    """An export stage failed."""


class ParityError(ExportError):
    """The exported model disagrees with the source model beyond tolerance."""


class AccuracyGateError(ExportError):
    """The exported model loses more accuracy than allowed."""


class VerificationError(ExportError):
    """A graph fails a check of the verifier beyond accuracy: a branch code departs from the float
    model's, or its response to an ablated input does not follow the float model's."""


class SelfCheckError(EngineError):
    """The bundle's reference inputs, run at load on this engine and CPU, leave the tolerance the export verified
    (an ISA or engine that computes the INT8 arithmetic differently). ``engine``, ``isa``, and per failing output
    its ``figures`` and ``tolerance``."""

    def __init__(self, message: str, *, engine: str = "", isa: str = "", figures: dict | None = None,
                 tolerance: dict | None = None) -> None:
        super().__init__(message)
        self.engine, self.isa, self.figures, self.tolerance = engine, isa, figures or {}, tolerance or {}

    def __reduce__(self):  # across processes (plop-bench measures each case in a worker) with its fields
        return (_rebuild_self_check_error, (str(self), self.engine, self.isa, self.figures, self.tolerance))


class EngineNotVerifiedError(EngineError):
    """The engine asked for failed the bundle's verification at export (plop.json ``engines``)."""


def _rebuild_self_check_error(message: str, engine: str, isa: str, figures: dict, tolerance: dict) -> SelfCheckError:
    return SelfCheckError(message, engine=engine, isa=isa, figures=figures, tolerance=tolerance)
