"""The one place wmjax writes files that must survive a kill: atomic JSON/text files and
append-only JSONL logs (append, torn-line repair, read).

- `write_text_atomic` / `write_json_atomic`: write a temporary file beside the target, fsync it,
  rename it over the target and fsync the folder, so a kill leaves either the old file or the new.
- `json_text`: strict JSON (RFC 8259): NaN and ±inf are written as null, so `jq` and strict
  parsers read every file; readers treat null as NaN.
- `append_jsonl`: one record per line with its CRC-32 (`_crc32`), fsynced; `repair_jsonl` drops
  a last line a kill tore, so the next record starts on a line of its own; `read_jsonl` skips a
  torn last line and raises `DamagedFile` for any other line that does not parse or does not
  match its CRC (a record changed on disk is never read as a result).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 hex digest of a file's bytes, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def fsync_dir(path: str | os.PathLike) -> None:
    """Flush a folder's entries (a rename or a new file in it) to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_text_fsynced(path: str | os.PathLike, text: str) -> None:
    """Write `text` to `path` and fsync it (not atomic: for files inside a folder that is itself
    renamed into place)."""
    with open(path, "w") as handle:
        handle.write(text)
        handle.flush()
        os.fsync(handle.fileno())


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Replace `path` by `text` atomically (temporary file, fsync, rename, fsync the folder)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    write_text_fsynced(tmp, text)
    os.replace(tmp, path)
    fsync_dir(path.parent)


def _strict(value: Any) -> Any:
    """`value` with every non-finite float (NaN, ±inf) replaced by None, recursively through
    dicts, lists and tuples; other non-JSON scalars (numpy numbers) become floats, as before."""
    if isinstance(value, dict):
        return {key: _strict(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_strict(item) for item in value]
    if value is None or isinstance(value, str | bool | int):
        return value
    number = value if isinstance(value, float) else float(value)
    return number if math.isfinite(number) else None


def json_text(payload: Any, *, indent: int = 2) -> str:
    """The JSON wmjax writes: sorted keys, numpy scalars as floats, NaN and ±inf as null
    (strict JSON: no bare NaN/Infinity)."""
    return json.dumps(_strict(payload), indent=indent, sort_keys=True, allow_nan=False)


def write_json_atomic(path: str | os.PathLike, payload: Any, *, indent: int = 2) -> None:
    """Replace `path` by `payload` as JSON atomically (see `write_text_atomic`)."""
    write_text_atomic(path, json_text(payload, indent=indent))


class DamagedFile(RuntimeError):
    """A file of a run that cannot be read as written; the message is one line naming the file,
    what is wrong and what to do."""


CRC_FIELD = "_crc32"


def _crc(record: dict) -> str:
    return f"{zlib.crc32(json.dumps(record, sort_keys=True).encode()):08x}"


def append_jsonl(path: str | os.PathLike, record: dict) -> None:
    """Append `record` as one JSON line (with its CRC-32) and fsync it."""
    with open(path, "a") as handle:
        handle.write(json.dumps({**record, CRC_FIELD: _crc(record)}, sort_keys=True) + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def repair_jsonl(path: str | os.PathLike) -> None:
    """Drop a last line torn by a kill (no trailing newline), so appends start a fresh line."""
    path = Path(path)
    if not path.exists():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with open(path, "r+b") as handle:
            handle.truncate(data.rfind(b"\n") + 1)
            handle.flush()
            os.fsync(handle.fileno())


def read_jsonl(path: str | os.PathLike) -> Iterator[dict]:
    """The records of a JSONL file in order, without their CRC field. A torn last line (no
    newline: a kill during the append) is skipped; any other line that does not parse, or does
    not match its CRC, raises `DamagedFile`. A missing file has no records."""
    path = Path(path)
    if not path.exists():
        return
    data = path.read_bytes()
    lines = data.split(b"\n")
    complete = lines[:-1]  # the part after the last newline is empty or torn
    for number, line in enumerate(complete, start=1):
        record = _parsed(line)
        crc = record.pop(CRC_FIELD, None) if isinstance(record, dict) else None
        if not isinstance(record, dict) or (crc is not None and crc != _crc(record)):
            raise DamagedFile(
                f"{path} line {number} is damaged (it does not parse or does not match its "
                "CRC): the run's record of those epochs is lost; restore the file, or delete "
                "the run directory and run again"
            )
        yield record


def _parsed(line: bytes):
    try:
        return json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None


def verify_jsonl(path: str | os.PathLike) -> None:
    """Raise `DamagedFile` now for a damaged line of `path` (see `read_jsonl`)."""
    for _ in read_jsonl(path):
        pass
