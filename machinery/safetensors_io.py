"""Machinery, not the thesis: the safetensors file format, read and written without the safetensors package.

File = [u64 little-endian N][N bytes JSON header, space-padded][byte buffer]. Header: name -> {"dtype", "shape",
"data_offsets": [begin, end]} relative to the buffer, plus optional "__metadata__" (str -> str). The buffer must be
covered exactly, without holes or overlaps (facts L4; the safetensors README "Format")."""
import json
import math
import os
import sys
from collections import Counter

import torch

from machinery.files import parse_json, write_atomic


_ST_DTYPES = {"F64": torch.float64, "F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16,
              "I64": torch.int64, "I32": torch.int32, "I16": torch.int16, "I8": torch.int8, "U8": torch.uint8,
              "BOOL": torch.bool}
_ST_NAMES = {v: k for k, v in _ST_DTYPES.items()}
_MAX_HEADER = 100_000_000                                            # the reference implementation's limit


class SafetensorsError(ValueError):
    pass


def _str_map(d):
    return isinstance(d, dict) and all(isinstance(k, str) and isinstance(v, str) for k, v in d.items())


def load_safetensors(path, with_metadata=False):
    """Read a .safetensors file into CPU tensors, its header checked against the file first (one SafetensorsError
    line naming the fault); tied aliases recorded in __metadata__ (safetensors' save_model) are restored."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such safetensors file")
    size = os.path.getsize(path)

    def unique(pairs):                                               # a name given twice: the file is corrupt
        dup = sorted(k for k, n in Counter(k for k, _ in pairs).items() if n > 1)
        if dup:
            raise SafetensorsError(f"{path}: header names {dup} more than once; the file is corrupt")
        return dict(pairs)
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise SafetensorsError(f"{path}: {size} bytes is too short for a safetensors file (needs an 8-byte header "
                                   f"length)")
        n = int.from_bytes(head, "little")                           # u64 little-endian
        if n > _MAX_HEADER or 8 + n > size:
            raise SafetensorsError(f"{path}: header length {n} does not fit the {size}-byte file; the file is "
                                   f"truncated or not safetensors")
        header = parse_json(f.read(n), path, "the header", SafetensorsError, unique)
        meta = header.pop("__metadata__", None) or {}
        if not _str_map(meta):
            raise SafetensorsError(f"{path}: __metadata__ must map strings to strings; the file is corrupt")
        body, spans = size - 8 - n, []
        for name, info in header.items():
            dt, shape, span = (info.get(k) if isinstance(info, dict) else None
                               for k in ("dtype", "shape", "data_offsets"))
            if not (isinstance(dt, str) and dt in _ST_DTYPES and isinstance(shape, list) and isinstance(span, list)
                    and all(type(d) is int and d >= 0 for d in shape + span) and len(span) == 2):
                raise SafetensorsError(f"{path}: tensor {name!r} needs a 'dtype' this reader supports "
                                       f"({', '.join(_ST_DTYPES)}), a 'shape' and 'data_offsets' (got {info!r})")
            spans.append((*span, name, math.prod(shape) * _ST_DTYPES[dt].itemsize))
        pos = 0                                  # the tensors, ordered by offset, must tile the data section exactly
        for a, b, name, nbytes in sorted(spans):
            if a != pos or b - a != nbytes or b > body:
                raise SafetensorsError(f"{path}: tensor {name!r} spans bytes {a}..{b} of a {body}-byte data "
                                       f"section, expected {pos}..{pos + nbytes}; the file is truncated or corrupt")
            pos = b
        if pos != body:
            raise SafetensorsError(f"{path}: the tensors cover {pos} bytes of a {body}-byte data section; the file "
                                   f"has trailing bytes")
        buf = bytearray(body)
        f.readinto(buf)
    out = {}
    for name, info in header.items():
        dt, (a, b) = _ST_DTYPES[info["dtype"]], info["data_offsets"]
        if b == a:
            out[name] = torch.empty(info["shape"], dtype=dt)
        elif a % dt.itemsize:                                        # unaligned: copy to an aligned buffer
            out[name] = torch.frombuffer(bytearray(buf[a:b]), dtype=dt).reshape(info["shape"])
        else:
            out[name] = torch.frombuffer(buf, dtype=dt, count=(b - a) // dt.itemsize, offset=a).reshape(info["shape"])
    for removed, kept in meta.items():                               # safetensors save_model alias map
        if removed not in out and kept in out:
            out[removed] = out[kept]
    return (out, meta) if with_metadata else out


def save_safetensors(tensors, path, metadata=None):
    """Write tensors in the safetensors format the reference writer's way (alignment-then-name order, 8-byte pad),
    through write_atomic: an existing file is never left half-written."""
    if sys.byteorder != "little":
        raise RuntimeError("safetensors is little-endian; this writer only runs on little-endian machines")
    if metadata is not None and not _str_map(metadata):
        raise SafetensorsError(f"{path}: metadata must map strings to strings, got {metadata!r}")
    for name, t in tensors.items():
        if not isinstance(name, str) or name == "__metadata__":
            raise SafetensorsError(f"{path}: invalid tensor name {name!r}")
        if not isinstance(t, torch.Tensor):
            raise SafetensorsError(f"{path}: {name!r} is a {type(t).__name__}, not a tensor")
        if t.dtype not in _ST_NAMES:
            raise SafetensorsError(f"{path}: tensor {name!r} has dtype {t.dtype}; supported: {sorted(_ST_DTYPES)}")
    items = sorted(((k, t.detach().to("cpu").contiguous()) for k, t in tensors.items()),
                   key=lambda kv: (-kv[1].element_size(), kv[0]))
    header, blobs, pos = ({"__metadata__": dict(metadata)} if metadata else {}), [], 0
    for name, t in items:
        raw = t.reshape(-1).view(torch.uint8).numpy() if t.numel() else b""            # a view: no copy
        header[name] = {"dtype": _ST_NAMES[t.dtype], "shape": list(t.shape), "data_offsets": [pos, pos + len(raw)]}
        blobs.append(raw)
        pos += len(raw)
    hb = json.dumps(header, separators=(",", ":")).encode("utf-8")
    hb += b" " * (-len(hb) % 8)                                      # 8 + N is a multiple of 8
    write_atomic(path, [len(hb).to_bytes(8, "little"), hb] + blobs)
