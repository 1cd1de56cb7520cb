"""File IO: atomic writes (a reader sees the old file or the new one, never half of one), JSON documents read
with one-line errors, and folder locks (one writer per run or experiment directory)."""

from __future__ import annotations

import fcntl
import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from crop_verify.errors import InputError

TMP_SUFFIX = ".tmp"


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TMP_SUFFIX, dir=path.parent)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600 files; give the usual permissions
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=1) + "\n")


def read_text(path: str | Path, error: type[Exception]) -> str:
    """The text of ``path``; an unreadable file raises ``error`` with one line naming it."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except OSError as exc:
        raise error(f"{path}: cannot read ({exc.strerror})") from None


def parse_json(text: str, path: str | Path, error: type[Exception]) -> Any:
    """``text`` as JSON; malformed JSON raises ``error`` with one line naming ``path`` and the position."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(f"{path}: malformed JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from None
    except RecursionError:
        raise error(f"{path}: JSON nested too deeply to read") from None


def check_header(doc: Any, fmt: str, version: int, label: str, error: type[Exception]) -> None:
    """Require a JSON object whose ``format`` and ``version`` are ``fmt`` and ``version``."""
    if not isinstance(doc, dict):
        raise error(f"{label}: the document must be a JSON object")
    if doc.get("format") != fmt:
        raise error(f"{label}: 'format' must be {fmt!r}, got {doc.get('format')!r}")
    if doc.get("version") != version:
        raise error(f"{label}: unsupported 'version' {doc.get('version')!r} (expected {version})")


def read_document(path: str | Path, fmt: str, version: int, error: type[Exception],
                  legacy: bool = False) -> dict[str, Any]:
    """The versioned JSON document at ``path``: read, parsed and its ``format`` and ``version`` checked, every
    problem raising ``error`` with one line naming the file. With ``legacy``, a JSON object with neither key (a file
    written before the document had a header) is read as it is."""
    doc = parse_json(read_text(path, error), path, error)
    if not (legacy and isinstance(doc, dict) and "format" not in doc and "version" not in doc):
        check_header(doc, fmt, version, str(path), error)
    return doc


def document(fmt: str, version: int, body: dict[str, Any]) -> dict[str, Any]:
    """``body`` with its ``format`` and ``version`` header first, as ``read_document`` checks it."""
    return {"format": fmt, "version": version, **body}


class InUseError(InputError):
    """A folder is locked by another process (a second writer would corrupt it)."""


@contextmanager
def locked_dir(path: str | Path, what: str) -> Iterator[Path]:
    """Hold an exclusive ``flock`` on the folder ``path`` (created if needed) while the block runs.

    The lock belongs to the open folder, so it ends with the process however it ends (even SIGKILL) and leaves no
    file behind. A folder locked by another process raises ``InUseError`` naming it and ``what`` holds it.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InUseError(f"{path} is in use by another {what}; wait for it to finish or stop it first") from None
        yield path
    finally:
        os.close(fd)


def remove_stale_tmp(folder: str | Path) -> list[Path]:
    """Delete the temporary files that interrupted atomic writes left in ``folder``; return them.

    Only safe while no other process writes there (hold the folder's lock).
    """
    folder = Path(folder)
    stale = [p for p in folder.glob(f".*{TMP_SUFFIX}") if p.is_file()] if folder.is_dir() else []
    for p in stale:
        p.unlink(missing_ok=True)
    return stale
