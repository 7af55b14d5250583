"""Files that survive: atomic writes and safe reads, for every layer of the package.

Writes go to a temporary sibling of the target (same folder, a name starting with a
dot and ending in ``.tmp``), are flushed to disk, and then replace the target in one
``os.replace``. An interrupted or failed write (an exception, Ctrl-C, a full disk)
removes the temporary file and leaves the file it would have replaced as it was;
a reader never sees half a file. New files get the permissions of an ordinary
``open(path, "w")`` (``0o666`` less the umask); a replaced file keeps its mode.

- :func:`atomic_write`: a context manager yielding the temporary file's handle;
- :func:`write_bytes_atomic`, :func:`write_text_atomic`, :func:`write_json_atomic`;
- :func:`save_figure_atomic`: a matplotlib figure (the format from the file's suffix);
- :func:`read_npz`: every array of a ``.npz`` archive, or a
  :class:`~gpfactors.errors.BadFileError` naming the file (missing, a folder, not a zip
  archive, truncated, corrupted, holding pickled objects) — never a ``zipfile``
  traceback, and pickles are never loaded;
- :func:`check_file`: the same one-line errors for a path that must be a readable file.

Nothing here imports the rest of gpfactors but its exceptions.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import IO, Iterator

import numpy as np

from gpfactors.errors import BadFileError

__all__ = ["atomic_write", "write_bytes_atomic", "write_text_atomic", "write_json_atomic", "save_figure_atomic",
           "read_npz", "check_file", "is_temporary"]

_TMP_SUFFIX = ".tmp"
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")  # a zip archive's first local header / an empty archive


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_NEW_FILE_MODE = 0o666 & ~_umask()


def is_temporary(path) -> bool:
    """True for the name of a temporary file of :func:`atomic_write` (``.NAME.XXXX.tmp``)."""
    name = Path(path).name
    return name.startswith(".") and name.endswith(_TMP_SUFFIX)


def _fsync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable where the platform allows it (POSIX)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_write(path, mode: str = "wb", encoding: str | None = None) -> Iterator[IO]:
    """Write ``path`` through a temporary sibling that replaces it only when the block ends
    without an exception::

        with atomic_write("model.npz") as fh:
            np.savez(fh, ...)

    ``mode``: ``"wb"`` (default) or ``"w"`` (text, ``encoding`` default UTF-8). Parent
    folders are created. On any exception (``KeyboardInterrupt`` included) the temporary
    file is removed, ``path`` is left as it was and the exception propagates.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"mode: expected 'wb' or 'w', got {mode!r}")
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(21, "Is a directory", str(path))
    folder = path.parent
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=_TMP_SUFFIX)
    try:
        if mode == "w" and encoding is None:
            encoding = "utf-8"
        with os.fdopen(fd, mode, encoding=encoding) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        try:
            os.chmod(tmp, path.stat().st_mode & 0o7777 if path.exists() else _NEW_FILE_MODE)
        except OSError:
            pass
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_folder(folder)


def write_bytes_atomic(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`); returns the path."""
    with atomic_write(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def write_text_atomic(path, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_write`); returns the path."""
    with atomic_write(path, "w", encoding=encoding) as fh:
        fh.write(text)
    return Path(path)


def write_json_atomic(path, payload, *, indent: int | None = 2, default=None) -> Path:
    """Write ``payload`` as JSON (``indent``, then a newline) to ``path`` atomically.

    ``default`` is :func:`json.dump`'s (a function for objects JSON cannot hold). A
    payload that cannot be serialized raises ``TypeError`` / ``ValueError`` and leaves any
    previous file at ``path`` as it was. Returns the path.
    """
    with atomic_write(path, "w") as fh:
        json.dump(payload, fh, indent=indent, default=default)
        fh.write("\n")
    return Path(path)


def save_figure_atomic(fig, path, **savefig_kwargs) -> Path:
    """``fig.savefig`` to ``path`` atomically: the format is ``format=`` if given, else the
    file's suffix (``.png``, ``.pdf``, ``.svg``, ...); other keywords go to ``savefig``.
    Returns the path."""
    path = Path(path)
    fmt = savefig_kwargs.pop("format", None) or path.suffix.lstrip(".").lower() or None
    if fmt is None:
        raise ValueError(f"path: expected a file name with a suffix naming the format (.png, .pdf, ...), got {path}")
    with atomic_write(path, "wb") as fh:
        fig.savefig(fh, format=fmt, **savefig_kwargs)
    return path


def check_file(path, what: str = "file") -> Path:
    """``path`` as a ``Path`` if it is an existing regular file, else
    :class:`~gpfactors.errors.BadFileError` naming it ("PATH is not a file: it does not
    exist", "PATH is a folder, not a WHAT"); ``what`` names the expected kind
    (``"gpfactors model file"``)."""
    path = Path(path)
    if path.is_dir():
        raise BadFileError(path, f"{path} is a folder, not a {what}")
    if not path.exists():
        raise BadFileError(path, f"{path} is not a file: it does not exist (expected a {what})")
    if not path.is_file():
        raise BadFileError(path, f"{path} is not a regular file (expected a {what})")
    return path


def read_npz(path, what: str = ".npz file") -> dict[str, np.ndarray]:
    """Every array of the ``.npz`` archive at ``path``, read eagerly (so a truncated or
    corrupted member is found here, by the archive's checksums).

    Raises :class:`~gpfactors.errors.BadFileError` (one line naming the file; ``what`` names
    the expected kind, e.g. ``"gpfactors model file"``) where the path is missing or a
    folder, the file is not a zip archive (a text file renamed ``.npz``, a bare ``.npy``),
    is truncated or corrupted, or holds pickled objects (never loaded).
    """
    path = check_file(path, what)
    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
    except OSError as exc:
        raise BadFileError(path, f"{path} cannot be read ({exc.strerror or exc})") from None
    if head not in _ZIP_MAGIC:
        if not head:
            raise BadFileError(path, f"{path} is empty, not a {what}")
        if head.startswith(b"PK"):
            raise BadFileError(path, f"{path} is truncated or corrupted (not a readable zip archive), "
                                     f"not a valid {what}")
        raise BadFileError(path, f"{path} is not a {what}: it is not a .npz (zip) archive")
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:  # fh closed on every error
            return {name: z[name] for name in z.files}
    except ValueError as exc:
        if "pickle" in str(exc):
            raise BadFileError(path, f"{path} holds pickled objects, which are not read; not a valid {what}") from None
        raise BadFileError(path, f"{path} is truncated or corrupted ({_describe(exc)}), not a valid {what}") from None
    except Exception as exc:  # zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError, ...
        raise BadFileError(path, f"{path} is truncated or corrupted ({_describe(exc)}), not a valid {what}") from None


def _describe(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    if len(text) > 120:
        text = text[:117] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
