"""The errors of the bag path: every one a :class:`plop_runtime.errors.DataError` (or ConfigError)."""

from __future__ import annotations

from ..errors import ConfigError, DataError

ROSBAG_EXTRA = "pip install 'plop-runtime[rosbag]' (or: pip install rosbags)"


class BagError(DataError):
    """A bag cannot be used as a whole: unreadable, truncated or corrupt, a configured topic missing or of
    another message type, a tf tree without the frames asked for."""


class BagMessageError(BagError):
    """One message of a bag is unusable. ``topic``, ``index`` (0-based, in the topic's log order) and
    ``msgtype`` name it; the message says what was expected and what to do."""

    def __init__(self, message: str, *, topic: str, index: int, msgtype: str) -> None:
        super().__init__(message)
        self.topic, self.index, self.msgtype = topic, index, msgtype


class BagSupportError(BagError, ImportError):
    """The optional ``rosbags`` package (or ``dask`` for a fleet replay) is not installed."""


class TopicsConfigError(ConfigError):
    """A topics file (``--topics topics.yaml``) is malformed or holds an unknown or invalid setting."""


def message_error(topic: str, index: int, msgtype: str, what: str) -> BagMessageError:
    """A BagMessageError whose text starts with the topic, the message's index and its type."""
    return BagMessageError(f"{topic} message {index} ({msgtype}): {what}", topic=topic, index=index, msgtype=msgtype)
