"""A truncated or malformed shard index of a safetensors directory is a named error naming
the index file, through `tau0 convert-wan` (one line, exit 2) and every reader."""

import json

import numpy as np
import pytest

from tau0_jax.commands import cli
from tau0_jax.convert import safetensors_io as st


@pytest.fixture
def sharded(tmp_path):
    tensors = {f"t{i}": np.zeros((8, 8), np.float32) for i in range(4)}
    st.write_dir(tensors, tmp_path / "in", basename="m", max_shard_bytes=300)
    return tmp_path / "in", tmp_path / "in" / "m.safetensors.index.json"


def test_a_truncated_index_names_the_file_in_convert_wan(sharded, tmp_path, capsys):
    directory, index = sharded
    index.write_bytes(index.read_bytes()[:40])
    out = tmp_path / "out"
    args = ["convert-wan", "--from", "diffusers", "--in", str(directory), "--out", str(out), "--preset", "tiny"]
    assert cli.main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"tau0 convert-wan: error: SafetensorsError: {index}: truncated or not a safetensors index")
    assert not out.exists()


@pytest.mark.parametrize(
    "content, message",
    [({"metadata": {}}, 'no "weight_map" object'), ({"weight_map": [1]}, '"weight_map" is not an object')],
)
def test_an_index_without_a_weight_map_names_the_file(sharded, content, message):
    directory, index = sharded
    index.write_text(json.dumps(content))
    with pytest.raises(st.SafetensorsError, match=rf"{index}: not a safetensors index \({message}"):
        st.SafetensorsDir(directory)
