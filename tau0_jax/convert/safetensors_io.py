"""Read and write safetensors checkpoint directories, one tensor at a time.

A directory holds either one `*.safetensors` file or shards plus a
`<name>.safetensors.index.json` (`{"weight_map": {tensor: file}}`), as `save_pretrained`
writes them. Files are memory-mapped and each tensor is a zero-copy numpy view, so a
multi-GB checkpoint is never read into host memory as a whole; `place` copies only the
slices each device needs straight into a `jax.sharding.Sharding`.

The format (https://github.com/huggingface/safetensors): 8-byte little-endian header
length, a JSON header `{name: {"dtype", "shape", "data_offsets": [begin, end]}, ...,
"__metadata__": {...}}`, then the raw little-endian tensor bytes. We parse it here rather
than through `safetensors.numpy` because that one has no bfloat16 / float8 numpy dtypes.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np

__all__ = [
    "SafetensorsDir",
    "SafetensorsError",
    "count_nonfinite",
    "is_float_dtype",
    "place",
    "read_header",
    "write_dir",
    "write_file",
]


class SafetensorsError(ValueError):
    """A safetensors file that cannot be read as it claims: truncated, or a header whose
    offsets do not fit its dtypes and shapes (the message names the file and the tensor), or
    a shard index that is truncated or malformed (the message names the index file)."""


_DTYPES: dict[str, np.dtype] = {
    "F64": np.dtype(np.float64),
    "F32": np.dtype(np.float32),
    "F16": np.dtype(np.float16),
    "BF16": np.dtype(ml_dtypes.bfloat16),
    "F8_E4M3": np.dtype(ml_dtypes.float8_e4m3fn),
    "F8_E5M2": np.dtype(ml_dtypes.float8_e5m2),
    "I64": np.dtype(np.int64),
    "I32": np.dtype(np.int32),
    "I16": np.dtype(np.int16),
    "I8": np.dtype(np.int8),
    "U64": np.dtype(np.uint64),
    "U32": np.dtype(np.uint32),
    "U16": np.dtype(np.uint16),
    "U8": np.dtype(np.uint8),
    "BOOL": np.dtype(np.bool_),
}
_NAMES = {v: k for k, v in _DTYPES.items()}


def read_header(path: str | os.PathLike) -> tuple[dict[str, Any], int]:
    """(header dict without __metadata__, byte offset where the data starts) of one file.

    Raises SafetensorsError when the file is shorter than its header says or the header is
    not JSON; the data of each tensor is checked against the file size by SafetensorsDir."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        raw = f.read(8)
        if len(raw) != 8:
            raise SafetensorsError(f"{path}: not a safetensors file ({size} bytes, shorter than 8)")
        (n,) = struct.unpack("<Q", raw)
        if 8 + n > size:
            raise SafetensorsError(
                f"{path}: truncated or not a safetensors file: the header claims {n} bytes but the file has {size}"
            )
        try:
            header = json.loads(f.read(n))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise SafetensorsError(f"{path}: bad safetensors header ({e})") from None
    if not isinstance(header, dict):
        raise SafetensorsError(f"{path}: bad safetensors header (a JSON {type(header).__name__}, not an object)")
    header.pop("__metadata__", None)
    return header, 8 + n


def _check_entries(file: Path, header: dict[str, Any], start: int) -> None:
    """Every tensor's dtype is known, its byte span fits its dtype and shape, and it lies
    inside the file; a truncated file names the first tensor it cuts and how many more."""
    size = file.stat().st_size
    cut = []
    for name, info in header.items():
        try:
            dtype, shape, (begin, end) = info["dtype"], [int(d) for d in info["shape"]], info["data_offsets"]
        except (KeyError, TypeError, ValueError):
            raise SafetensorsError(f"{file}: tensor {name!r}: malformed header entry {info!r}") from None
        if dtype not in _DTYPES:
            raise SafetensorsError(f"{file}: tensor {name!r} has unsupported dtype {dtype}")
        need = int(np.prod(shape, dtype=np.int64)) * _DTYPES[dtype].itemsize
        if end - begin != need or begin < 0:
            raise SafetensorsError(
                f"{file}: tensor {name!r}: data_offsets [{begin}, {end}] hold {end - begin} bytes, "
                f"but {dtype} {shape} needs {need}"
            )
        if start + end > size:
            cut.append((begin, name, start + end))
    if cut:
        cut.sort()
        _, name, end = cut[0]
        more = f" (and {len(cut) - 1} more tensor(s) after it)" if len(cut) > 1 else ""
        raise SafetensorsError(
            f"{file}: truncated: the file has {size} bytes but tensor {name!r} ends at byte {end}{more}"
        )


def is_float_dtype(dtype: Any) -> bool:
    """Floating point, bfloat16 and the float8 types included (weights must be one)."""
    return bool(jnp.issubdtype(np.dtype(dtype), jnp.floating))


def count_nonfinite(arr: np.ndarray, chunk: int = 1 << 24) -> int:
    """How many NaN / inf values a float array holds, read `chunk` elements at a time (a
    memory-mapped tensor is never copied whole)."""
    flat = np.asarray(arr).reshape(-1)
    return sum(int(np.count_nonzero(~np.isfinite(flat[i : i + chunk]))) for i in range(0, flat.size, chunk))


def _read_weight_map(index: Path) -> dict[str, str]:
    """The `weight_map` (tensor -> shard file) of a `*.safetensors.index.json`; a truncated or
    malformed index is a SafetensorsError naming it."""
    try:
        weight_map = json.loads(index.read_text())["weight_map"]
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SafetensorsError(f"{index}: truncated or not a safetensors index (not JSON: {e})") from None
    except (KeyError, TypeError):
        raise SafetensorsError(f'{index}: not a safetensors index (no "weight_map" object)') from None
    if not isinstance(weight_map, dict) or not all(isinstance(v, str) for v in weight_map.values()):
        raise SafetensorsError(f'{index}: not a safetensors index ("weight_map" is not an object of file names)')
    return weight_map


class SafetensorsDir(Mapping[str, np.ndarray]):
    """A checkpoint directory (or a single .safetensors file) as a lazy name -> array mapping.

    `d[name]` is a read-only memory-mapped numpy view (no copy); iterate with `d.items()`
    to visit tensors one at a time. `shape(name)` / `dtype(name)` read only the header.
    """

    def __init__(self, path: str | os.PathLike):
        path = Path(path)
        if path.is_file():
            files = [path]
            self.root = path.parent
        elif path.is_dir():
            self.root = path
            files = sorted(path.glob("*.safetensors"))
            indexes = sorted(path.glob("*.safetensors.index.json"))
            if len(indexes) > 1:
                raise ValueError(f"{path}: several index files {[p.name for p in indexes]}; pass one file")
            if indexes:
                weight_map = _read_weight_map(indexes[0])
                names = sorted(set(weight_map.values()))
                missing = [n for n in names if not (path / n).is_file()]
                if missing:
                    raise FileNotFoundError(f"{indexes[0]} names shard files that are missing: {missing}")
                files = [path / n for n in names]
        else:
            raise FileNotFoundError(f"{path}: no such checkpoint file or directory")
        if not files:
            raise FileNotFoundError(f"{path}: no *.safetensors files")
        self._entries: dict[str, tuple[Path, dict, int]] = {}
        for file in files:
            header, start = read_header(file)
            _check_entries(file, header, start)
            for name, info in header.items():
                if name in self._entries:
                    raise ValueError(f"tensor {name!r} appears in both {self._entries[name][0]} and {file}")
                self._entries[name] = (file, info, start)
        self._maps: dict[Path, np.memmap] = {}

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._entries:
            raise KeyError(f"{name!r} is not in the checkpoint {self.root}")
        file, info, start = self._entries[name]
        if file not in self._maps:
            self._maps[file] = np.memmap(file, dtype=np.uint8, mode="r")
        begin, end = info["data_offsets"]
        raw = self._maps[file][start + begin : start + end]
        return raw.view(_DTYPES[info["dtype"]]).reshape(info["shape"])

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def shape(self, name: str) -> tuple[int, ...]:
        return tuple(self._entries[name][1]["shape"])

    def dtype(self, name: str) -> np.dtype:
        return _DTYPES[self._entries[name][1]["dtype"]]

    def file_of(self, name: str) -> Path:
        return self._entries[name][0]


def place(
    shape: tuple[int, ...],
    dtype: Any,
    sharding: jax.sharding.Sharding | None,
    read: Callable[[tuple[slice, ...]], np.ndarray],
) -> jax.Array:
    """A jax.Array of `shape`/`dtype` in `sharding` whose device shards come from `read(index)`.

    `read` gets a tuple of slices (one per dim) and returns that block; it is called once
    per distinct shard, so only the needed slices of a memory-mapped tensor are read.
    `sharding=None` puts the whole array on the default device.
    """
    dtype = np.dtype(dtype)

    def block(index):
        index = tuple(index) + (slice(None),) * (len(shape) - len(index))
        out = np.asarray(read(index), dtype=dtype)
        expected = tuple(len(range(*s.indices(n))) for s, n in zip(index, shape, strict=True))
        if out.shape != expected:
            raise ValueError(f"place: read{index} returned shape {out.shape}, expected {expected}")
        return out

    if sharding is None:
        return jax.device_put(block(()))
    return jax.make_array_from_callback(tuple(shape), sharding, block)


def write_file(
    tensors: Mapping[str, np.ndarray], path: str | os.PathLike, metadata: dict[str, str] | None = None
) -> int:
    """Write one .safetensors file; returns the bytes of tensor data written."""
    header: dict[str, Any] = {}
    offset = 0
    arrays = {}
    for name in sorted(tensors):
        arr = np.asarray(tensors[name])
        if arr.dtype not in _NAMES:
            raise ValueError(f"tensor {name!r}: dtype {arr.dtype} cannot be stored in safetensors")
        arrays[name] = arr
        header[name] = {
            "dtype": _NAMES[arr.dtype],
            "shape": list(arr.shape),
            "data_offsets": [offset, offset + arr.nbytes],
        }
        offset += arr.nbytes
    if metadata:
        header["__metadata__"] = dict(metadata)
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)  # data starts 8-aligned
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(blob)))
        f.write(blob)
        for name in sorted(arrays):
            f.write(
                np.ascontiguousarray(arrays[name]).astype(arrays[name].dtype.newbyteorder("<"), copy=False).tobytes()
            )
    return offset


def write_dir(
    tensors: Mapping[str, np.ndarray],
    out_dir: str | os.PathLike,
    *,
    basename: str = "model",
    max_shard_bytes: int = 5 * 2**30,
) -> list[Path]:
    """Write tensors as `<basename>.safetensors`, or, when they exceed `max_shard_bytes`,
    as `<basename>-0000i-of-0000n.safetensors` shards plus `<basename>.safetensors.index.json`
    (the layout `save_pretrained` writes). Returns the written files."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    shards: list[list[str]] = [[]]
    size = 0
    for name in sorted(tensors):
        nbytes = np.asarray(tensors[name]).nbytes
        if shards[-1] and size + nbytes > max_shard_bytes:
            shards.append([])
            size = 0
        shards[-1].append(name)
        size += nbytes
    if len(shards) == 1:
        path = out / f"{basename}.safetensors"
        write_file(tensors, path)
        return [path]
    files, weight_map, total = [], {}, 0
    for i, names in enumerate(shards):
        path = out / f"{basename}-{i + 1:05d}-of-{len(shards):05d}.safetensors"
        total += write_file({n: tensors[n] for n in names}, path)
        weight_map.update(dict.fromkeys(names, path.name))
        files.append(path)
    index = out / f"{basename}.safetensors.index.json"
    index.write_text(json.dumps({"metadata": {"total_size": total}, "weight_map": weight_map}, indent=2))
    return files + [index]
