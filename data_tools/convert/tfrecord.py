"""TFRecord files and `tf.train.Example` payloads, read without TensorFlow.

A record is `uint64 length | uint32 masked CRC-32C(length) | payload | uint32 masked CRC-32C
(payload)`, little endian. Both checksums are verified; a mismatch names the record index. The
payload is decoded with a small protobuf wire-format reader that knows the three `Feature`
kinds (bytes, float and int64 lists).

CRC-32C (Castagnoli) is not in the standard library, so it is computed here with numpy: the
buffer is cut into equal lanes whose CRC registers are advanced in parallel four bytes at a
time (slicing-by-4 tables), then combined pairwise with the GF(2)-linear "advance over n zero
bytes" map (about 70 MB/s on one core here).
"""

from __future__ import annotations

import json
import re
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import numpy as np

from data_tools.convert.common import ConvertError, fail

_POLY = 0x82F63B78  # CRC-32C, reflected
_MASK_DELTA = 0xA282EAD8
_CHUNK = 1024  # bytes per parallel lane
_SHORT = 4096  # shorter buffers: plain byte loop
_BITS = np.arange(32, dtype=np.uint32)


def _crc_tables() -> tuple[np.ndarray, ...]:
    """Byte table T0 and slicing-by-4 tables T1..T3 (Tk = T0 advanced by k zero bytes)."""
    t = np.arange(256, dtype=np.uint32)
    for _ in range(8):
        t = np.where(t & 1, (t >> 1) ^ np.uint32(_POLY), t >> 1).astype(np.uint32)
    tables = [t]
    for _ in range(3):
        tables.append((tables[-1] >> 8) ^ t[tables[-1] & 0xFF])
    return tuple(tables)


_T0, _T1, _T2, _T3 = _crc_tables()
_T0_LIST = [int(x) for x in _T0]


def _apply(basis: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Apply the GF(2)-linear map with column images `basis` [32] to uint32 `values` [n]."""
    bits = (values[:, None] >> _BITS) & np.uint32(1)
    return np.bitwise_xor.reduce(np.where(bits == 1, basis, np.uint32(0)), axis=1)


def _zeros_map(num_bytes: int) -> np.ndarray:
    """Images of the 32 unit registers after feeding `num_bytes` zero bytes."""
    r = np.uint32(1) << _BITS
    for _ in range(num_bytes):
        r = _T0[r & 0xFF] ^ (r >> 8)
    return r


_ZEROS_CHUNK = _zeros_map(_CHUNK)


def crc32c(buf: bytes | memoryview) -> int:
    """CRC-32C of `buf` (init and final xor 0xFFFFFFFF, as in TFRecord)."""
    if len(buf) < _SHORT:
        crc = 0xFFFFFFFF
        for b in bytes(buf):
            crc = _T0_LIST[(crc ^ b) & 0xFF] ^ (crc >> 8)
        return crc ^ 0xFFFFFFFF
    b = np.frombuffer(buf, np.uint8).copy()
    b[:4] ^= 0xFF  # the initial register folded into the first four bytes
    lanes = -(-len(b) // _CHUNK)
    padded = np.zeros(lanes * _CHUNK, np.uint8)
    padded[len(padded) - len(b):] = b  # leading zeros leave a zero register unchanged
    words = padded.view("<u4").reshape(lanes, _CHUNK // 4)
    reg = np.zeros(lanes, np.uint32)
    for j in range(_CHUNK // 4):
        r = reg ^ words[:, j]
        reg = _T3[r & 0xFF] ^ _T2[(r >> 8) & 0xFF] ^ _T1[(r >> 16) & 0xFF] ^ _T0[r >> 24]
    shift = _ZEROS_CHUNK  # advances a register over one lane, then two, four, ...
    while len(reg) > 1:
        if len(reg) % 2:  # a zero register in front = more leading zero bytes
            reg = np.concatenate([np.zeros(1, np.uint32), reg])
        reg = _apply(shift, reg[0::2]) ^ reg[1::2]
        shift = _apply(shift, shift)
    return int(reg[0]) ^ 0xFFFFFFFF


def masked_crc32c(buf: bytes | memoryview) -> int:
    """TFRecord's masked CRC: rotate right by 15 and add a constant (mod 2^32)."""
    crc = crc32c(buf)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def _header(f, path: Path, k: int) -> int | None:
    """Read and verify one record header; None at a clean end of file."""
    head = f.read(12)
    if not head:
        return None
    if len(head) < 12:
        raise fail(path, f"record {k}", "truncated record header")
    length_bytes, (crc,) = head[:8], struct.unpack("<I", head[8:])
    if masked_crc32c(length_bytes) != crc:
        raise fail(path, f"record {k}", "length CRC mismatch (corrupt length field)")
    return struct.unpack("<Q", length_bytes)[0]


def read_records(path: str | Path) -> Iterator[tuple[int, bytes]]:
    """Yield `(index, payload)` for every record, verifying both checksums."""
    path = Path(path)
    with open(path, "rb") as f:
        k = 0
        while (length := _header(f, path, k)) is not None:
            payload, tail = f.read(length), f.read(4)
            if len(payload) < length or len(tail) < 4:
                raise fail(path, f"record {k}", f"truncated payload (length says {length} bytes)")
            if masked_crc32c(payload) != struct.unpack("<I", tail)[0]:
                raise fail(path, f"record {k}", "payload CRC mismatch (corrupt data)")
            yield k, payload
            k += 1


def count_records(path: str | Path) -> int:
    """Number of records, reading only the (verified) headers."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        k = 0
        while (length := _header(f, path, k)) is not None:
            if f.tell() + length + 4 > size:
                raise fail(path, f"record {k}", f"truncated payload (length says {length} bytes)")
            f.seek(length + 4, 1)
            k += 1
    return k


# --------------------------------------------------------------------------- protobuf


def _varint(buf: memoryview, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf) or shift > 63:
            raise ValueError("bad varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7


def _fields(buf: memoryview) -> Iterator[tuple[int, int, int | memoryview]]:
    """(field number, wire type, value) of a protobuf message; LEN values as memoryviews."""
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        num, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire in (1, 5):
            size = 8 if wire == 1 else 4
            value, pos = buf[pos:pos + size], pos + size
        elif wire == 2:
            size, pos = _varint(buf, pos)
            value, pos = buf[pos:pos + size], pos + size
        else:
            raise ValueError(f"unsupported wire type {wire}")
        if pos > len(buf):
            raise ValueError("truncated message")
        yield num, wire, value


def _feature(buf: memoryview) -> list[bytes] | np.ndarray:
    """A `Feature`: bytes_list -> list of bytes; float_list / int64_list -> numpy array."""
    for kind, _, lst in _fields(buf):
        if kind == 1:
            return [bytes(v) for n, w, v in _fields(lst) if n == 1 and w == 2]
        if kind == 2:
            parts = [np.frombuffer(v, "<f4") for n, _, v in _fields(lst) if n == 1]
            return np.concatenate(parts) if parts else np.zeros(0, np.float32)
        if kind == 3:
            vals = []
            for n, w, v in _fields(lst):
                if n == 1 and w == 0:
                    vals.append(v)
                elif n == 1:
                    pos = 0
                    while pos < len(v):
                        x, pos = _varint(v, pos)
                        vals.append(x)
            return np.array(vals, np.uint64).astype(np.int64)
    return []


def parse_example(payload: bytes | memoryview) -> dict[str, list[bytes] | np.ndarray]:
    """Features of a serialized `tf.train.Example` by name."""
    out: dict[str, list[bytes] | np.ndarray] = {}
    for num, _, features in _fields(memoryview(payload)):
        if num != 1:
            continue
        for n, _, entry in _fields(features):
            if n != 1:
                continue
            key, value = None, memoryview(b"")
            for m, _, v in _fields(entry):
                if m == 1:
                    key = bytes(v).decode()
                elif m == 2:
                    value = v
            if key is not None:
                out[key] = _feature(value)
    return out


# --------------------------------------------------------------------------- meta.json


class FieldSpec(NamedTuple):
    """One field of a MeshGraphNets meta.json: static/dynamic, shape (one -1 allowed), dtype."""

    kind: str
    shape: tuple[int, ...]
    dtype: np.dtype


_DTYPE = re.compile(r"(bool|float16|float32|float64|u?int8|u?int16|u?int32|u?int64)")


def parse_dtype(text: str, where: str) -> np.dtype:
    """'float32', 'tf.float32' and "<dtype: 'float32'>" all mean float32."""
    m = _DTYPE.search(str(text))
    if not m:
        raise ConvertError(f"{where}: unknown dtype {text!r}")
    return np.dtype(m.group(1))


def read_meta(path: str | Path) -> tuple[dict[str, FieldSpec], dict]:
    """Parse a MeshGraphNets meta.json: field specs in `field_names` order, and the raw dict."""
    path = Path(path)
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConvertError(f"{path}: cannot read meta.json ({e})") from e
    features = meta.get("features")
    names = meta.get("field_names", list(features or ()))
    if not isinstance(features, dict):
        raise fail(path, "features", "missing or not an object")
    specs = {}
    for name in names:
        spec = features.get(name)
        where = f"{path}: field {name}"
        if not isinstance(spec, dict) or not {"type", "shape", "dtype"} <= set(spec):
            raise ConvertError(f"{where}: listed in field_names but has no type/shape/dtype")
        if spec["type"] not in ("static", "dynamic"):
            raise ConvertError(f"{where}: type {spec['type']!r} not supported (static, dynamic)")
        shape = tuple(int(s) for s in spec["shape"])
        if sum(s == -1 for s in shape) > 1:
            raise ConvertError(f"{where}: shape {list(shape)} has more than one -1")
        specs[name] = FieldSpec(spec["type"], shape, parse_dtype(spec["dtype"], where))
    return specs, meta


def decode_fields(payload: bytes, specs: dict[str, FieldSpec], where: str
                  ) -> dict[str, np.ndarray]:
    """Arrays of one record, each reshaped to its meta shape (raw bytes are copied exactly)."""
    features = parse_example(payload)
    out = {}
    for name, spec in specs.items():
        if name not in features:
            raise ConvertError(f"{where}: field {name}: missing from the record")
        value = features[name]
        if isinstance(value, list):
            if len(value) != 1:
                raise ConvertError(f"{where}: field {name}: expected one bytes value, got "
                                   f"{len(value)}")
            raw = value[0]
            if len(raw) % spec.dtype.itemsize:
                raise ConvertError(f"{where}: field {name}: {len(raw)} bytes is not a whole "
                                   f"number of {spec.dtype}")
            arr = np.frombuffer(raw, spec.dtype.newbyteorder("<")).astype(spec.dtype)
        else:
            arr = value.astype(spec.dtype)
        try:
            out[name] = arr.reshape(spec.shape)
        except ValueError:
            raise ConvertError(f"{where}: field {name}: {arr.size} values do not fit shape "
                               f"{list(spec.shape)}") from None
    return out
