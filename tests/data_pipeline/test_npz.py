"""The AST-free `.npz` reader equals `np.load` and never builds an AST (data_pipeline.npz)."""

import ast
import gc
import io
import threading

import numpy as np
import pytest

from data_pipeline.npz import NpzError, read_npy, read_npz


def _npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


ARRAYS = {
    "f16": np.arange(24, dtype=np.float16).reshape(2, 3, 4),
    "f32": np.random.default_rng(0).standard_normal((5, 7)).astype(np.float32),
    "i64": np.array([-1, 2**40], np.int64),
    "u8": np.frombuffer(b'{"a": 1}', np.uint8),
    "b": np.array([[True, False]]),
    "scalar": np.array(3.5),
    "empty": np.zeros((0, 4), np.float32),
    "fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3)),
    "text": np.array(["ab", "cde"]),
    "big_endian": np.arange(3, dtype=">i4"),
}


def test_equals_np_load_for_every_dtype_and_layout():
    data = _npz(**ARRAYS)
    got = read_npz(data)
    with np.load(io.BytesIO(data), allow_pickle=False) as want:
        assert list(got) == list(want.files)
        for k in want.files:
            assert got[k].dtype == want[k].dtype and got[k].shape == want[k].shape, k
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    assert got["f32"].flags.writeable  # like np.load's arrays


def test_compressed_archives_and_header_versions_2_and_3():
    buf = io.BytesIO()
    np.savez_compressed(buf, x=ARRAYS["f32"])
    np.testing.assert_array_equal(read_npz(buf.getvalue())["x"], ARRAYS["f32"])
    for version in ((2, 0), (3, 0)):
        b = io.BytesIO()
        np.lib.format.write_array(b, ARRAYS["f16"], version=version)
        np.testing.assert_array_equal(read_npy(b.getvalue()), ARRAYS["f16"])


def test_faults_are_named():
    with pytest.raises(NpzError, match=r"not an \.npz archive"):
        read_npz(b"plain text, not a zip")
    with pytest.raises(NpzError, match="object arrays are refused"):
        read_npz(_npz(o=np.array([{"a": 1}], dtype=object)))
    b = io.BytesIO()
    np.lib.format.write_array(b, ARRAYS["f32"])
    with pytest.raises(NpzError, match="truncated array data"):
        read_npy(b.getvalue()[:-8], "x")
    with pytest.raises(NpzError, match=r"x: not a \.npy array"):
        read_npy(b"\x00" * 20, "x")


def test_decoding_builds_no_ast(monkeypatch):
    """np.load parses headers with ast.literal_eval; this reader must not touch ast at all."""
    data = _npz(**ARRAYS)

    def no_ast(*args, **kwargs):
        raise AssertionError("an AST was built while decoding")

    monkeypatch.setattr(ast, "parse", no_ast)
    monkeypatch.setattr(ast, "literal_eval", no_ast)
    with pytest.raises(AssertionError, match="AST was built"):  # the planted fault bites np.load
        np.load(io.BytesIO(data), allow_pickle=False)["f32"]
    assert set(read_npz(data)) == set(ARRAYS)


def test_many_threads_under_gc_pressure():
    data = _npz(**ARRAYS)
    errors, results = [], []

    def work():
        try:
            for _ in range(50):
                results.append(float(read_npz(data)["f32"].sum()))
                [object() for _ in range(200)]  # garbage for the collector
        except Exception as e:  # noqa: BLE001 - any error in a thread is collected and reported below
            errors.append(e)

    thresholds = gc.get_threshold()
    gc.set_threshold(10, 2, 2)
    try:
        threads = [threading.Thread(target=work) for _ in range(16)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        gc.set_threshold(*thresholds)
    assert not errors, errors[:3]
    assert len(results) == 16 * 50 and len(set(results)) == 1
