"""Rewrite the metadata of an ONNX file at the protobuf wire level, so the vehicle venv (Python 3.8, no onnx
package) can make hostile models too: ModelProto's top-level fields are copied as they are, except its
``metadata_props`` entries (field 14, StringStringEntryProto key=1 value=2), which are replaced."""
import json
from typing import Any, Dict, List, Optional, Tuple

METADATA_PROPS = 14


def _varint(buf: bytes, i: int) -> Tuple[int, int]:
    shift = value = 0
    while True:
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return value, i


def _encode_varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _fields(buf: bytes) -> List[Tuple[int, bytes]]:
    """(field number, the field's raw bytes including its tag) of one message, in order."""
    out, i = [], 0
    while i < len(buf):
        start = i
        tag, i = _varint(buf, i)
        number, wire = tag >> 3, tag & 7
        if wire == 0:
            _, i = _varint(buf, i)
        elif wire == 1:
            i += 8
        elif wire == 2:
            n, i = _varint(buf, i)
            i += n
        elif wire == 5:
            i += 4
        else:
            raise ValueError("wire type %d at byte %d: not an ONNX model" % (wire, start))
        out.append((number, buf[start:i]))
    return out


def _string_field(number: int, text: str) -> bytes:
    data = text.encode("utf-8")
    return _encode_varint(number << 3 | 2) + _encode_varint(len(data)) + data


def with_metadata(model: bytes, props: Dict[str, str]) -> bytes:
    """``model`` (serialized ModelProto) with its metadata_props replaced by ``props``."""
    kept = [raw for number, raw in _fields(model) if number != METADATA_PROPS]
    entries: List[bytes] = []
    for key, value in props.items():
        entry = _string_field(1, key) + _string_field(2, value)
        entries.append(_encode_varint(METADATA_PROPS << 3 | 2) + _encode_varint(len(entry)) + entry)
    return b"".join(kept) + b"".join(entries)


def metadata_of(model: bytes, key: str = "branchpilot") -> Optional[str]:
    """The value of metadata entry ``key`` in a serialized model, or None."""
    for number, raw in _fields(model):
        if number != METADATA_PROPS:
            continue
        _, i = _varint(raw, 0)
        n, i = _varint(raw, i)
        got = {}
        for sub, sraw in _fields(raw[i:i + n]):
            _, j = _varint(sraw, 0)
            m, j = _varint(sraw, j)
            got[sub] = sraw[j:j + m].decode("utf-8")
        if got.get(1) == key:
            return got.get(2, "")
    return None


def with_document(model: bytes, doc: Any, key: str = "branchpilot") -> bytes:
    """``model`` whose ``key`` metadata is ``doc`` as JSON (NaN and Infinity written as JSON allows them)."""
    return with_metadata(model, {key: json.dumps(doc, sort_keys=True)})
