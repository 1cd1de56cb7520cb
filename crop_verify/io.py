"""File IO: atomic writes (a reader sees the old file or the new one, never half of one), bounded reads of regular
files with one-line errors (JSON documents, UTF-8 text), free text made safe for one line of any output, and folder
locks (one writer per run or experiment directory)."""

from __future__ import annotations

import csv
import fcntl
import io
import json
import os
import re
import stat
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

from crop_verify.errors import InputError
from crop_verify.limits import MAX_TEXT_BYTES, size_text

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


_KINDS = ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a named pipe"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def _check_stat(path: Path, info: os.stat_result, error: type[Exception], limit: int) -> None:
    if not stat.S_ISREG(info.st_mode):
        kind = next((name for test, name in _KINDS if test(info.st_mode)), "not a regular file")
        raise error(f"{path}: {kind}, not a regular file")
    if info.st_size > limit:
        raise error(f"{path}: {info.st_size} bytes, more than the {size_text(limit)} this file may have")


def check_file(path: str | Path, error: type[Exception], limit: int = MAX_TEXT_BYTES) -> Path:
    """``path`` if it is a regular file of at most ``limit`` bytes; otherwise ``error`` with one line saying why
    (missing, a folder, a named pipe or device, too large). Every reader goes through it, so none blocks on a pipe or
    reads ``/dev/zero`` until memory runs out."""
    path = Path(path)
    try:
        info = path.stat()
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except OSError as exc:
        raise error(f"{path}: cannot read ({exc.strerror})") from None
    _check_stat(path, info, error, limit)
    return path


READ_CHUNK = 1 << 24


def _read_at_most(f: BinaryIO, most: int) -> bytes:
    """Up to ``most`` bytes of ``f`` in chunks: ``f.read(most)`` would allocate ``most`` bytes at once, 2 GiB for
    an ONNX file of a few kB, which fails under an address-space limit (``ulimit -v``)."""
    chunks, total = [], 0
    while total < most:
        chunk = f.read(min(READ_CHUNK, most - total))
        if not chunk:
            break
        chunks.append(chunk)
        total += len(chunk)
    return b"".join(chunks)


def read_bytes(path: str | Path, error: type[Exception], limit: int = MAX_TEXT_BYTES) -> bytes:
    """The bytes of the regular file ``path`` (``check_file``), read through a non-blocking descriptor checked again
    once open, so that a file swapped for a pipe or grown past ``limit`` meanwhile is refused as well."""
    path = check_file(path, error, limit)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise error(f"{path}: cannot read ({exc.strerror})") from None
    with os.fdopen(fd, "rb") as f:
        _check_stat(path, os.fstat(fd), error, limit)
        try:
            data = _read_at_most(f, limit + 1)
        except OSError as exc:
            raise error(f"{path}: cannot read ({exc.strerror})") from None
        except MemoryError:
            raise error(f"{path}: too large to read into memory") from None
    if len(data) > limit:
        raise error(f"{path}: more than the {size_text(limit)} this file may have")
    return data


def decode_text(data: bytes, path: str | Path, error: type[Exception]) -> str:
    """``data`` decoded as UTF-8; anything else raises ``error`` naming ``path`` and the first bad byte."""
    try:
        return data.decode("utf-8")
    except MemoryError:
        raise error(f"{path}: too large to read into memory") from None
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start})") from None


def read_text(path: str | Path, error: type[Exception], limit: int = MAX_TEXT_BYTES) -> str:
    """The UTF-8 text of the regular file ``path`` of at most ``limit`` bytes; every problem raises ``error`` with
    one line naming the file."""
    return decode_text(read_bytes(path, error, limit), path, error)


def read_csv(path: str | Path, error: type[Exception], limit: int = MAX_TEXT_BYTES
             ) -> tuple[list[str], list[dict[str, Any]]]:
    """The header and rows (``csv.DictReader``'s) of the CSV file ``path``, read by ``read_text``; a malformed file
    (an unclosed quote, a field over ``csv.field_size_limit()``) raises ``error`` naming the file and the line."""
    text = read_text(path, error, limit)
    reader = csv.DictReader(io.StringIO(text, newline=""))
    try:
        rows = list(reader)
    except csv.Error as exc:
        raise error(f"{path}: malformed CSV at line {reader.line_num} ({_first_line(exc)})") from None
    return list(reader.fieldnames or []), rows


def parse_json(text: str, path: str | Path, error: type[Exception]) -> Any:
    """``text`` as JSON; malformed JSON raises ``error`` with one line naming ``path`` and the position."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(f"{path}: malformed JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from None
    except RecursionError:
        raise error(f"{path}: JSON nested too deeply to read") from None
    except ValueError as exc:  # an integer of more digits than int() converts (sys.get_int_max_str_digits)
        raise error(f"{path}: malformed JSON ({_first_line(exc)})") from None
    except MemoryError:
        raise error(f"{path}: too large to read into memory ({len(text)} characters of JSON)") from None


def _first_line(exc: BaseException) -> str:
    return (str(exc).splitlines() or [type(exc).__name__])[0][:200]


def check_output(path: str | Path, error: type[Exception]) -> Path:
    """``path`` if a file can be written there: its folder exists and takes a new file (tried, as ``atomic_write``
    will), and it is not itself a folder. Checked before any work, so a typo fails at once instead of after the
    work, and no folder is made silently."""
    path = Path(path)
    folder = path.parent
    if path.is_dir():
        raise error(f"{path}: a folder; give a file name")
    if not folder.is_dir():
        raise error(f"{path}: folder {folder} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TMP_SUFFIX, dir=folder)
    except OSError as exc:
        raise error(f"{path}: cannot write in {folder} ({exc.strerror})") from None
    os.close(fd)
    os.unlink(tmp)
    return path


UNSAFE_CHARS = re.compile(  # controls, line and paragraph separators, bidirectional controls, lone surrogates
    "[\x00-\x1f\x7f-\x9f\u061c\u200e\u200f\u2028-\u202e\u2066-\u2069\ud800-\udfff]")


def single_line(text: Any) -> str:
    """``text`` on one line that is safe in any output: whitespace runs become one space, and every other control
    character, line or paragraph separator, bidirectional override or lone surrogate becomes a ``\\uXXXX`` escape.

    The one policy for free text (descriptions, provenance, names) written into a VNN-LIB comment, a CSV cell, a
    printed line or an error message: nothing in it can end the line, start another statement, or fail to encode.
    """
    return UNSAFE_CHARS.sub(lambda m: f"\\u{ord(m.group()):04x}", " ".join(str(text).split()))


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
