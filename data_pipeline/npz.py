"""Read `.npz` bytes without building a Python AST, so decoding is safe in many threads.

`np.load` parses each member's `.npy` header with `ast.literal_eval`. CPython 3.11 before
3.11.8 has a race in AST construction across threads (CPython gh-106905): the loader's
read threads then fail at random with `SystemError: AST constructor recursion depth
mismatch`. This reader parses the header, whose layout numpy fixes (format versions 1.0,
2.0 and 3.0: a dict literal with the keys 'descr', 'fortran_order' and 'shape'), with a
regular expression instead, and reads the array with `np.frombuffer`. It reads the files
`np.savez` writes (stored or deflated members); object arrays are refused, as with
`np.load(allow_pickle=False)`.

    read_npz(data: bytes) -> {name: np.ndarray}
"""

from __future__ import annotations

import io
import math
import re
import zipfile

import numpy as np

__all__ = ["NpzError", "read_npy", "read_npz"]

MAGIC = b"\x93NUMPY"
_DESCR = re.compile(r"""['"]descr['"]\s*:\s*['"]([^'"]+)['"]""")
_FORTRAN = re.compile(r"""['"]fortran_order['"]\s*:\s*(True|False)""")
_SHAPE = re.compile(r"""['"]shape['"]\s*:\s*\(([^)]*)\)""")


class NpzError(ValueError):
    """Bytes that are not an `.npz` / `.npy` this reader can read; the message says what."""


def _header(data: bytes | bytearray, name: str) -> tuple[str, int]:
    """(header text, offset of the array data) of one `.npy` member."""
    if len(data) < 10 or data[:6] != MAGIC:
        raise NpzError(f"{name}: not a .npy array (magic {data[:6]!r})")
    major = data[6]
    if major == 1:
        length, start = int.from_bytes(data[8:10], "little"), 10
    elif major in (2, 3):
        length, start = int.from_bytes(data[8:12], "little"), 12
    else:
        raise NpzError(f"{name}: .npy format version {major}.{data[7]} is not supported")
    if len(data) < start + length:
        raise NpzError(f"{name}: truncated .npy header ({len(data)} bytes, header needs {start + length})")
    text = data[start : start + length].decode("utf8" if major == 3 else "latin1")
    return text, start + length


def read_npy(data: bytes | bytearray, name: str = "array") -> np.ndarray:
    """One `.npy` file's bytes -> array: a view of `data` (read-only when `data` is bytes)."""
    text, offset = _header(data, name)
    descr, fortran, shape = _DESCR.search(text), _FORTRAN.search(text), _SHAPE.search(text)
    if descr is None or fortran is None or shape is None:
        raise NpzError(f"{name}: cannot read the .npy header {text.strip()!r} (structured dtypes are not supported)")
    dtype = np.dtype(descr.group(1))
    if dtype.hasobject:
        raise NpzError(f"{name}: object arrays are refused (they need pickle)")
    dims = tuple(int(d) for d in shape.group(1).replace(" ", "").split(",") if d)
    count = math.prod(dims)
    if len(data) < offset + count * dtype.itemsize:
        raise NpzError(f"{name}: truncated array data ({len(data) - offset} bytes for shape {dims} of {dtype})")
    array = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
    return array.reshape(dims, order="F" if fortran.group(1) == "True" else "C")


def read_npz(data: bytes) -> dict[str, np.ndarray]:
    """`.npz` bytes (as `np.savez` writes them) -> {name: array}, in the file's order."""
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile as e:
        raise NpzError(f"not an .npz archive ({e})") from None
    out = {}
    with archive:
        for member in archive.namelist():
            name = member.removesuffix(".npy")
            try:
                out[name] = read_npy(bytearray(archive.read(member)), name)  # writable, as np.load
            except (zipfile.BadZipFile, EOFError, OSError) as e:
                raise NpzError(f"{name}: cannot read the archive member ({type(e).__name__}: {e})") from None
    return out
