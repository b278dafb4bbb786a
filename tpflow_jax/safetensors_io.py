"""The safetensors file format, read and written with numpy only (no extra dependency, no jax).

Layout (https://huggingface.co/docs/safetensors): an 8-byte little-endian header length N, N bytes
of JSON {name: {"dtype", "shape", "data_offsets": [begin, end]}, "__metadata__": {str: str}},
then the tensors' little-endian C-order bytes back to back. Files written here load with the
`safetensors` package (`safetensors.numpy.load_file`, `safetensors.torch.load_file`) and vice versa.
"""
from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from tpflow_jax.io import atomic_write_bytes

DTYPES = {"F64": np.float64, "F32": np.float32, "F16": np.float16, "I64": np.int64, "I32": np.int32,
          "I16": np.int16, "I8": np.int8, "U64": np.uint64, "U32": np.uint32, "U16": np.uint16,
          "U8": np.uint8, "BOOL": np.bool_}
_CODES = {np.dtype(v): k for k, v in DTYPES.items()}
_MAX_HEADER = 100_000_000  # as the reference implementation


def serialize(tensors: dict[str, np.ndarray], metadata: dict[str, str] | None = None) -> bytes:
    """tensors: {name: array} (any shape, a dtype of DTYPES) -> the file's bytes, names in sorted order."""
    header, chunks, offset = {}, [], 0
    for name in sorted(tensors):
        x = np.asarray(tensors[name])
        if x.dtype not in _CODES:
            raise ValueError(f"safetensors: tensor {name!r} has dtype {x.dtype}; expected one of "
                             f"{sorted(str(np.dtype(d)) for d in DTYPES.values())}")
        data = np.ascontiguousarray(x).astype(x.dtype.newbyteorder("<"), copy=False).tobytes()
        header[name] = {"dtype": _CODES[x.dtype], "shape": list(x.shape), "data_offsets": [offset, offset + len(data)]}
        chunks.append(data)
        offset += len(data)
    if metadata:
        bad = {k: v for k, v in metadata.items() if not (isinstance(k, str) and isinstance(v, str))}
        if bad:
            raise ValueError(f"safetensors: metadata must map str to str; got {bad!r}")
        header["__metadata__"] = dict(metadata)
    text = json.dumps(header, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 8)  # keep the data 8-byte aligned
    return struct.pack("<Q", len(text)) + text + b"".join(chunks)


def deserialize(data: bytes, where: str = "safetensors data") -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """(tensors {name: array}, metadata) of a file's bytes; every inconsistency raises ValueError naming `where`."""
    if len(data) < 8:
        raise ValueError(f"{where}: {len(data)} bytes; expected at least the 8-byte header length")
    (n,) = struct.unpack("<Q", data[:8])
    if n > _MAX_HEADER or 8 + n > len(data):
        raise ValueError(f"{where}: header length {n} does not fit the {len(data)}-byte file")
    try:
        header = json.loads(data[8 : 8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{where}: header is not valid JSON ({err})") from None
    metadata = header.pop("__metadata__", None) or {}
    body = memoryview(data)[8 + n :]
    tensors, spans = {}, []
    for name, info in header.items():
        dtype = DTYPES.get(info.get("dtype"))
        if dtype is None:
            raise ValueError(f"{where}: tensor {name!r} has dtype {info.get('dtype')!r}; expected one of {sorted(DTYPES)}")
        shape = tuple(int(d) for d in info["shape"])
        begin, end = (int(o) for o in info["data_offsets"])
        size = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
        if not 0 <= begin <= end <= len(body) or end - begin != size:
            raise ValueError(f"{where}: tensor {name!r} has data_offsets [{begin}, {end}]; expected {size} bytes "
                             f"of {info['dtype']} {list(shape)} inside the {len(body)}-byte data section")
        tensors[name] = np.frombuffer(body[begin:end], dtype=np.dtype(dtype).newbyteorder("<")).astype(dtype).reshape(shape)
        spans.append((begin, end))
    covered = 0
    for begin, end in sorted(spans):
        if begin != covered:
            raise ValueError(f"{where}: data section has a hole or overlap at byte {covered}")
        covered = end
    if covered != len(body):
        raise ValueError(f"{where}: data section is {len(body)} bytes; the tensors cover {covered}")
    return tensors, metadata


def save_file(path: str | Path, tensors: dict[str, np.ndarray], metadata: dict[str, str] | None = None) -> None:
    """Write atomically (temporary file + rename)."""
    atomic_write_bytes(path, serialize(tensors, metadata))


def load_file(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such safetensors file")
    return deserialize(path.read_bytes(), where=str(path))
