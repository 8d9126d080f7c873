"""Opening the files the runtime and the tools read: regular files only, and never blocking.

A FIFO where a file is expected blocks ``open()`` until some writer appears (forever, in a car);
a character device (``/dev/zero``) never ends; a folder fails with a bare ``IsADirectoryError``.
Every file this project reads (bundle files, signatures, keys, drive logs, sample sets, configs,
checkpoints) is therefore opened by :func:`open_regular`: ``O_NONBLOCK`` (a FIFO opens at once,
with or without a writer), then ``fstat`` on the open descriptor (so the check is about the file
that will be read, not a path that could be swapped after the check), then refused with a typed
error unless it is a regular file. Reads of a regular file are not affected by ``O_NONBLOCK``.

The errors are subclasses of :class:`~plop_runtime.errors.SpecialFileError` that also belong to
the caller's domain (``BundleFileError`` is a ``BundleError``, ``DataFileError`` a ``DataError``,
...): the caller passes the class. :func:`write_atomic` is the one way small state files (the
release state, plop.sig, a re-signed plop.json) are replaced.
"""

from __future__ import annotations

import io
import os
import stat
import tempfile
from pathlib import Path
from typing import BinaryIO

from .errors import PlopError, SpecialFileError

_FLAGS = (os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0) | getattr(os, "O_CLOEXEC", 0)
          | getattr(os, "O_BINARY", 0))


def file_kind(mode: int) -> str:
    """What a stat mode is, in words (for messages)."""
    for test, name in ((stat.S_ISDIR, "folder"), (stat.S_ISFIFO, "FIFO (named pipe)"), (stat.S_ISCHR, "character device"),
                       (stat.S_ISBLK, "block device"), (stat.S_ISSOCK, "socket"), (stat.S_ISREG, "regular file")):
        if test(mode):
            return name
    return f"special file (mode {stat.S_IFMT(mode):o})"


def open_regular(path: str | os.PathLike, what: str, error: type[SpecialFileError] = SpecialFileError,
                 missing: type[PlopError] | None = None) -> BinaryIO:
    """``path`` opened for binary reading, after checking on the open descriptor that it is a regular file.

    Never blocks: the open is non-blocking (a FIFO without a writer opens at once) and nothing is
    read before the check. what: how messages name the file ("plop.sig", "trusted key", ...).
    error: the SpecialFileError subclass raised for a folder, FIFO, device or socket. missing:
    the error raised for a path that does not exist or cannot be opened (default ``error``).
    Symlinks are followed (callers that must refuse a symlink out of a folder check the path first).
    Returns a file object the caller closes (use it in a ``with``).
    """
    missing = missing or error
    path = Path(path)
    try:
        fd = os.open(path, _FLAGS)
    except FileNotFoundError:
        raise missing(f"{what}: {path} does not exist") from None
    except IsADirectoryError:
        raise error(f"{what}: {path} is a folder, not a regular file; give the file itself") from None
    except OSError as exc:
        raise missing(f"{what}: {path} cannot be opened ({exc.strerror or exc})") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise error(f"{what}: {path} is a {file_kind(mode)}, not a regular file; refused without reading it "
                        f"(a FIFO or a device would block or never end): put the real file there")
        return io.open(fd, "rb", closefd=True)
    except BaseException:
        os.close(fd)
        raise


def read_regular(path: str | os.PathLike, what: str, error: type[SpecialFileError] = SpecialFileError,
                 missing: type[PlopError] | None = None, limit: int | None = None,
                 limit_error: type[PlopError] | None = None) -> bytes:
    """The whole content of the regular file ``path`` (see :func:`open_regular`).

    limit: the largest size accepted, checked on the descriptor before anything is read
    (``limit_error``, default ``error``, beyond it); a file that grows while being read past
    its size at open is refused the same way.
    """
    with open_regular(path, what, error, missing) as f:
        size = os.fstat(f.fileno()).st_size
        if limit is not None and size > limit:
            raise (limit_error or error)(f"{what}: {path} is {size} bytes, more than the {limit} accepted; refused "
                                         f"before reading it")
        data = f.read(size + 1 if limit is None else min(size, limit) + 1)
        if limit is not None and len(data) > limit:
            raise (limit_error or error)(f"{what}: {path} grew beyond {limit} bytes while being read; refused")
        if limit is None and len(data) > size:
            data += f.read()
    return data


def read_text(path: str | os.PathLike, what: str, error: type[SpecialFileError] = SpecialFileError,
              missing: type[PlopError] | None = None, limit: int | None = None) -> str:
    """:func:`read_regular` decoded as UTF-8 (``error`` for bytes that are not UTF-8)."""
    data = read_regular(path, what, error, missing, limit)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise (missing or error)(f"{what}: {path} is not UTF-8 text ({exc.reason} at byte {exc.start})") from None


def fsync_dir(folder: str | os.PathLike) -> None:
    """fsync a folder, so that a rename into it survives a power cut (a no-op where folders cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: str | os.PathLike, data: bytes, mode: int = 0o644) -> None:
    """Replace ``path`` with ``data`` in one step: a temporary file in the same folder, written and fsynced,
    renamed over ``path`` (a symlink there is replaced, not followed), then the folder fsynced. A crash
    leaves the old content or the new one, never a torn file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.tmp-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
