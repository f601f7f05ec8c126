"""Stable hashes: canonical JSON, content fingerprints and 32/64-bit ids.

Everything that names or seeds work derives from these, so they must never change for the
same input (Python's ``hash`` is salted per process and is never used).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

__all__ = ["canonical_json", "sha256_hex", "sha256_file", "stable_u32", "stable_u64", "digest"]


def _plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "item") and callable(obj.item):  # numpy scalars
        return obj.item()
    return obj


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys, no whitespace and dataclasses expanded: the same value gives
    the same string in every process and on every machine."""
    return json.dumps(_plain(obj), sort_keys=True, separators=(",", ":"), allow_nan=True)


def sha256_hex(data: bytes | str) -> str:
    if isinstance(data, str):
        data = data.encode()
    return hashlib.sha256(data).hexdigest()


def digest(obj: Any) -> str:
    """sha256 of the canonical JSON of ``obj`` (hex)."""
    return sha256_hex(canonical_json(obj))


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """sha256 of a file's bytes (hex), read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def stable_u64(*parts: str) -> int:
    """A 64-bit unsigned hash of strings (blake2b, 8-byte digest, parts joined by NUL),
    identical across processes and machines."""
    text = "\x00".join(parts)
    return int.from_bytes(hashlib.blake2b(text.encode("utf-8"), digest_size=8).digest(), "little")


def stable_u32(*parts: str) -> int:
    """The low 32 bits of :func:`stable_u64`."""
    return stable_u64(*parts) & 0xFFFFFFFF
