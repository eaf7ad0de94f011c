"""Reading model artifacts (docs/model-artifact.md) with the stdlib and numpy alone.

A control computer loads the weights without torch and without pickle: safetensors is parsed
by hand (8-byte little-endian header length, JSON header, raw little-endian tensors), and the
card's file hashes are checked on the very bytes that are then parsed.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np

from cablesquad.errors import UserError
from cablesquad.jsonfile import from_json
from kinematics.records import typed_field

FORMAT = "cablesquad-model/1"
CARD = "card.json"
WEIGHTS = "model.safetensors"
DTYPES = {"F32": np.dtype("<f4"), "F64": np.dtype("<f8")}
MAX_HEADER_BYTES = 100_000_000  # the safetensors reference implementation's limit


class ArtifactError(UserError):
    """A model artifact that cannot be used; the message names the file and the problem."""


def parse_safetensors(data: bytes, source: str | Path) -> dict[str, np.ndarray]:
    """Tensors of a safetensors file's bytes, in their stored dtype (F32 or F64); `source`
    names the file in errors. Refuses a header that lies about its length, unknown dtypes,
    and offsets that leave the data buffer, overlap or leave bytes unclaimed."""

    def fail(problem: str) -> ArtifactError:
        return ArtifactError(f"{source}: {problem}")

    if len(data) < 8:
        raise fail(f"{len(data)} bytes is too short for a safetensors file (8-byte header length)")
    size = int.from_bytes(data[:8], "little")
    if size > len(data) - 8 or size > MAX_HEADER_BYTES:
        raise fail(f"header length {size} is larger than the file ({len(data)} bytes)")
    try:
        header = json.loads(data[8 : 8 + size].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise fail(f"header is not valid JSON ({exc})") from None
    if not isinstance(header, dict):
        raise fail("header is not a JSON object")
    if not isinstance(header.pop("__metadata__", {}), dict):
        raise fail("__metadata__ is not a JSON object")
    buffer = memoryview(data)[8 + size :]
    spans = []
    for name, entry in header.items():
        dtype, shape, begin, end = _entry(name, entry, fail)
        if not 0 <= begin <= end <= len(buffer):
            raise fail(f"tensor {name!r}: data_offsets [{begin}, {end}] are out of range (data buffer of {len(buffer)} bytes)")
        count = math.prod(shape)
        if end - begin != count * dtype.itemsize:
            raise fail(
                f"tensor {name!r}: shape {shape} of {dtype.itemsize}-byte values needs "
                f"{count * dtype.itemsize} bytes, data_offsets give {end - begin}"
            )
        spans.append((begin, end, name, dtype, shape))
    spans.sort(key=lambda s: s[:2])
    covered, previous = 0, None
    for begin, end, name, _, _ in spans:
        if begin < covered:
            raise fail(f"tensors {previous!r} and {name!r} overlap (data_offsets up to {covered} and from {begin})")
        if begin > covered:
            raise fail(f"data bytes {covered}..{begin} belong to no tensor")
        covered, previous = end, name
    if covered != len(buffer):
        raise fail(f"data bytes {covered}..{len(buffer)} belong to no tensor")
    return {
        name: np.frombuffer(buffer, dtype, math.prod(shape), begin).reshape(shape).copy()
        for begin, _, name, dtype, shape in spans
    }


def _entry(name, entry, fail):
    if not isinstance(entry, dict) or not {"dtype", "shape", "data_offsets"} <= entry.keys():
        raise fail(f"tensor {name!r}: expected an object with dtype, shape and data_offsets, got {entry!r}")
    dtype = DTYPES.get(entry["dtype"])
    if dtype is None:
        raise fail(f"tensor {name!r}: unknown dtype {entry['dtype']!r} (this reader takes {', '.join(DTYPES)})")
    shape, offsets = entry["shape"], entry["data_offsets"]
    if not (isinstance(shape, list) and all(_natural(v) for v in shape)):
        raise fail(f"tensor {name!r}: shape must be a list of non-negative integers, got {shape!r}")
    if not (isinstance(offsets, list) and len(offsets) == 2 and all(_natural(v) for v in offsets)):
        raise fail(f"tensor {name!r}: data_offsets must be two non-negative integers, got {offsets!r}")
    return dtype, tuple(shape), offsets[0], offsets[1]


def _natural(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def read_safetensors(path: str | Path) -> dict[str, np.ndarray]:
    """Tensors of a safetensors file (see `parse_safetensors`)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ArtifactError(f"{path}: cannot be read ({exc.strerror})") from None
    return parse_safetensors(data, path)


def read_card(folder: Path) -> dict:
    """The model card of an artifact folder, with its format checked."""
    path = folder / CARD
    try:
        card = from_json(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ArtifactError(f"{folder}: no {CARD}, not a model artifact folder") from None
    except (OSError, ValueError, RecursionError) as exc:
        raise ArtifactError(f"{path}: cannot be read as JSON ({exc})") from None
    if not isinstance(card, dict):
        raise ArtifactError(f"{path}: expected a JSON object")
    if card.get("format") != FORMAT:
        raise ArtifactError(f"{path}: format {card.get('format')!r} is not {FORMAT!r}, the format this reader knows")
    return card


def card_field(card: dict, dotted: str, kind: type, folder: Path):
    """card["a"]["b"] for "a.b", refusing a missing field or one of the wrong type."""
    return typed_field(card, dotted, kind, source=str(folder / CARD), error=ArtifactError)


def verified_files(folder: Path, card: dict) -> dict[str, bytes]:
    """The bytes of every file the card lists, each checked against its recorded sha256."""
    files = card_field(card, "files", dict, folder)
    if WEIGHTS not in files:
        raise ArtifactError(f"{folder / CARD}: field 'files' does not list {WEIGHTS}")
    out = {}
    for name, recorded in files.items():
        if not isinstance(name, str) or Path(name).name != name or name in ("", ".", ".."):
            raise ArtifactError(f"{folder / CARD}: files entry {name!r} is not a file name in the artifact folder")
        path = folder / name
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise ArtifactError(f"{path}: listed in {CARD} but cannot be read ({exc.strerror})") from None
        actual = hashlib.sha256(data).hexdigest()
        if actual != recorded:
            raise ArtifactError(f"{path}: sha256 {actual} does not match its recorded hash {recorded!r} in {CARD}")
        out[name] = data
    return out
