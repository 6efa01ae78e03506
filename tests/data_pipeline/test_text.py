"""Text encoders (tiny random umT5 via transformers, hash encoder) and the content-hash cache."""

import socket

import numpy as np
import pytest

from data_pipeline import synthetic, text
from data_pipeline.pipeline import make_text_encoder


@pytest.fixture(scope="module")
def umt5():
    return text.UMT5TextEncoder.tiny_random(d_model=24, seed=0)


def test_umt5_true_length_and_matches_a_direct_transformers_call(umt5):
    import torch

    (a, b) = umt5.encode(["pick up the red block", "go"])
    ids = text.ByteTokenizer(512)("pick up the red block")
    assert a.shape == (len(ids), 24) and b.shape == (3, 24)  # bytes + eos
    with torch.no_grad():
        ref = umt5.model(input_ids=torch.tensor([ids])).last_hidden_state[0].numpy()
    np.testing.assert_allclose(a, ref, rtol=1e-5, atol=1e-6)
    assert not np.allclose(a[:3], b)  # different texts, different embeddings


def test_cache_encodes_each_instruction_once(tmp_path, umt5):
    eps = synthetic.mixed_episodes(n_robot=3, n_failure=1, n_umi=0, n_ego=0, seed=0)
    eps.append(synthetic.robot_episode(0))  # a repeat of the first instruction
    eps[-1].episode_id = "repeat"
    cache = text.TextCache(umt5, tmp_path)
    table = cache.assign(eps)
    distinct = {e.instruction for e in eps}
    assert cache.calls == len(distinct) == len(table)
    assert eps[0].text_id == eps[-1].text_id == text.text_id(umt5.name, eps[0].instruction)
    cache.assign(eps)
    assert cache.calls == len(distinct)  # in memory
    fresh = text.TextCache(umt5, tmp_path)
    again = fresh.assign(eps)
    assert fresh.calls == 0  # from disk
    for k in table:
        np.testing.assert_array_equal(again[k][1], table[k][1])


def test_hash_encoder_is_deterministic_and_ids_depend_on_encoder():
    enc = text.HashTextEncoder(dim=16)
    x, y = enc.encode(["put the blue block"])[0], text.HashTextEncoder(dim=16).encode(["put the blue block"])[0]
    np.testing.assert_array_equal(x, y)
    assert x.shape == (4, 16)
    assert text.text_id("a", "t") != text.text_id("b", "t")


def test_a_hub_id_fails_at_once_without_the_network(monkeypatch):
    """Only local directories are read: a hub-style id is refused before transformers loads."""

    def no_network(*args, **kwargs):
        raise AssertionError("a network lookup was attempted")

    monkeypatch.setattr(socket, "getaddrinfo", no_network)
    with pytest.raises(FileNotFoundError, match="'google/umt5-xxl' is not a local directory"):
        make_text_encoder("umt5:google/umt5-xxl")
