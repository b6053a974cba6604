"""The GLB container (glTF 2.0 binary): pack a glTF JSON document and its one binary buffer, and unpack them.

Shared by the writers that build their glTF as a plain dict (runtime/vrma.py, runtime/character.py).
"""

from __future__ import annotations

import json
import struct

import numpy as np

_MAGIC = b"glTF"
_JSON = 0x4E4F534A
_BIN = 0x004E4942


class GlbError(ValueError):
    """Bytes that are not a GLB this reader understands (the message says what is wrong)."""


def pack_glb(doc: dict, blob: bytes) -> bytes:
    """doc + blob -> GLB bytes; doc["buffers"] is set to the one (padded) binary buffer (keeping the first
    buffer's other fields, e.g. its name)."""
    blob = bytes(blob) + b"\x00" * (-len(blob) % 4)
    doc = dict(doc)
    if blob:
        first = (doc.get("buffers") or [{}])[0]
        doc["buffers"] = [{**first, "byteLength": len(blob)}]
    else:
        doc.pop("buffers", None)
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * (-len(js) % 4)
    chunks = [struct.pack("<II", len(js), _JSON), js]
    if blob:
        chunks += [struct.pack("<II", len(blob), _BIN), blob]
    body = b"".join(chunks)
    return b"".join([_MAGIC, struct.pack("<II", 2, 12 + len(body)), body])


def unpack_glb(data: bytes) -> tuple[dict, bytes]:
    """GLB bytes -> (glTF JSON dict, binary chunk or b''). Raises GlbError on anything malformed."""
    if len(data) < 20 or data[:4] != _MAGIC:
        raise GlbError("not a GLB file (no 'glTF' magic)")
    version, total = struct.unpack_from("<II", data, 4)
    if version != 2:
        raise GlbError(f"GLB version {version}; only glTF 2.0 is supported")
    if total != len(data):
        raise GlbError(f"the GLB header says {total} bytes, the file has {len(data)}")
    off, doc, blob = 12, None, b""
    while off < total:
        if off + 8 > total:
            raise GlbError("truncated GLB chunk header")
        length, kind = struct.unpack_from("<II", data, off)
        start, end = off + 8, off + 8 + length
        if end > total:
            raise GlbError("a GLB chunk runs past the end of the file")
        if kind == _JSON and doc is None:
            try:
                doc = json.loads(data[start:end].decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as e:
                raise GlbError(f"the GLB's JSON chunk does not parse: {e}") from None
        elif kind == _BIN and not blob:
            blob = bytes(data[start:end])
        off = end
    if not isinstance(doc, dict):
        raise GlbError("the GLB has no JSON chunk")
    return doc, blob


class BlobWriter:
    """Appends arrays to a binary buffer as 4-byte-aligned bufferViews and accessors of a glTF dict."""

    def __init__(self, doc: dict, blob: bytes = b""):
        self.doc = doc
        self.blob = bytearray(blob)
        doc.setdefault("bufferViews", [])
        doc.setdefault("accessors", [])

    def accessor(self, arr: np.ndarray, gltf_type: str, min_max: bool = False) -> int:
        """A float32 accessor of `arr` ((N,) for SCALAR, (N,k) for VECk); min/max when asked (animation inputs)."""
        a = np.ascontiguousarray(arr, np.float32)
        while len(self.blob) % 4:
            self.blob.append(0)
        data = a.tobytes()
        self.doc["bufferViews"].append({"buffer": 0, "byteOffset": len(self.blob), "byteLength": len(data)})
        self.blob.extend(data)
        acc: dict = {
            "bufferView": len(self.doc["bufferViews"]) - 1,
            "componentType": 5126,
            "count": int(a.shape[0]),
            "type": gltf_type,
        }
        if min_max:
            flat = a.reshape(a.shape[0], -1)
            acc["min"] = [float(x) for x in flat.min(axis=0)]
            acc["max"] = [float(x) for x in flat.max(axis=0)]
        self.doc["accessors"].append(acc)
        return len(self.doc["accessors"]) - 1

    def glb(self) -> bytes:
        return pack_glb(self.doc, bytes(self.blob))
