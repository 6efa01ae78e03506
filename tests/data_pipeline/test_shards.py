"""Shard format and reader API (data_pipeline.shards) on real ArrayRecord files."""

import dataclasses
import pickle

import numpy as np
import pytest

from data_pipeline import encode, labels, shards, synthetic, text
from data_pipeline import stats as stats_lib
from tau0_jax.base import schema


@pytest.fixture(scope="module")
def episodes():
    eps = synthetic.mixed_episodes(n_robot=2, n_failure=1, n_umi=1, n_ego=1, seed=7)
    for ep in eps:
        labels.label_episode(ep)
    encode.encode_episodes(eps, encode.PixelPoolEncoder(z_dim=8))
    return eps


@pytest.fixture(scope="module")
def shard_set(episodes, tmp_path_factory):
    d = tmp_path_factory.mktemp("shards")
    texts = text.TextCache(text.HashTextEncoder(dim=24)).assign(episodes)
    # 3 latents per record: every episode spans several records
    return shards.write_shard_set(d, episodes, texts, episodes_per_shard=2, latents_per_record=3), texts


def test_round_trip_every_field(episodes, shard_set):
    ss, texts = shard_set
    by_id = {e.episode_id: e for e in ss.episodes}
    assert set(by_id) == {e.episode_id for e in episodes}
    for ep in episodes:
        ref = by_id[ep.episode_id]
        assert (ref.source, ref.embodiment, ref.views) == (ep.source, ep.embodiment, ep.views)
        assert ref.num_latents == ep.num_latents == 1 + (ep.num_frames - 1) // 4
        assert len(ref.records) == -(-ep.num_latents // 3)
        got = ss.read_episode(ref)
        for name in (
            "timestamps",
            "state",
            "state_mask",
            "actions",
            "action_mask",
            "rewards",
            "reward_mask",
            "latent_step",
        ):
            np.testing.assert_array_equal(getattr(got, name), getattr(ep, name), err_msg=name)
        for v in ep.views:  # float16 on disk
            np.testing.assert_allclose(got.latents[v], ep.latents[v], atol=2e-3, rtol=1e-3)
        assert [s.to_json() for s in got.segments] == [s.to_json() for s in ep.segments]
        assert (got.instruction, got.outcome, got.text_id) == (ep.instruction, ep.outcome, ep.text_id)
        np.testing.assert_allclose(ss.text_embedding(ref.text_id), texts[ep.text_id][1])


def test_latent_range_reads_only_that_range(episodes, shard_set):
    ss, _ = shard_set
    ep = episodes[0]
    ref = next(r for r in ss.episodes if r.episode_id == ep.episode_id)
    part = ss.read_episode(ref, latent_range=(2, 8))  # crosses record boundaries at 3 and 6
    for v in ep.views:
        np.testing.assert_allclose(part.latents[v], ep.latents[v][2:8], atol=2e-3, rtol=1e-3)
    assert part.num_latents == ep.num_latents  # latent_step stays whole-episode
    with pytest.raises(shards.ShardError, match="outside"):
        ss.read_episode(ref, latent_range=(0, ep.num_latents + 1))


def test_alignment_30hz_20fps_is_six_steps_per_latent(episodes):
    ep = episodes[0]
    np.testing.assert_array_equal(ep.latent_step, 6 * np.arange(ep.num_latents))
    assert ep.num_frames == 61 and ep.num_steps == 91 and ep.num_latents == 16


def test_index_views_texts_and_view_stack(episodes, shard_set):
    ss, _ = shard_set
    assert ss.views == ("head", "left_wrist", "ego")
    assert ss.latent_shape == (4, 4, 8)
    assert len(ss.texts) == len({e.instruction for e in episodes})
    umi = ss.read_episode(ss.by_source("umi")[0])
    stack, mask = umi.view_stack(ss.views)
    assert stack.shape == (umi.num_latents, 3, 4, 4, 8)
    np.testing.assert_array_equal(mask, [0, 1, 0])
    assert not stack[:, 0].any() and not stack[:, 2].any()


def test_shard_set_pickles_for_worker_processes(shard_set):
    ss, _ = shard_set
    ss.read_episode(ss.episodes[0])  # opens a reader
    clone = pickle.loads(pickle.dumps(ss))
    np.testing.assert_array_equal(
        clone.read_episode(clone.episodes[0]).actions, ss.read_episode(ss.episodes[0]).actions
    )


def test_manifests_merge_without_index(shard_set, tmp_path):
    ss, _ = shard_set
    for p in ss.directory.glob("*.array_record*"):
        (tmp_path / p.name).write_bytes(p.read_bytes())
    merged = shards.ShardSet.open(tmp_path)  # no index.json: merge manifests
    assert [e.episode_id for e in merged.episodes] == [e.episode_id for e in ss.episodes]


def test_duplicate_episode_across_shards_is_an_error(episodes, tmp_path):
    texts = text.TextCache(text.HashTextEncoder(dim=24)).assign(episodes[:1])
    shards.write_shard(tmp_path / shards.shard_name("robot", 0, 1, 0), episodes[:1], texts)
    shards.write_shard(tmp_path / shards.shard_name("robot", 0, 1, 1), episodes[:1], texts)
    with pytest.raises(shards.ShardError, match="is in both"):
        shards.ShardSet.open(tmp_path)


def test_missing_shard_and_bad_episode_are_named(episodes, shard_set, tmp_path):
    ss, _ = shard_set
    bad = dataclasses_replace_latents(episodes[0])
    with pytest.raises(schema.SchemaError, match="without latents"):
        shards.write_shard(tmp_path / "x.array_record", [bad], {})
    for p in ss.directory.glob("*.json"):
        (tmp_path / p.name).write_bytes(p.read_bytes())
    gone = shards.ShardSet.open(tmp_path)
    with pytest.raises(shards.ShardError, match="missing"):
        gone.read_episode(gone.episodes[0])


def dataclasses_replace_latents(ep):
    import dataclasses

    return dataclasses.replace(ep, latents=None)


def test_unified_slot_table():
    assert schema.ACTION_DIM == 37 and len(schema.DIM_NAMES) == 37
    umi = schema.embodiment_spec("umi").mask()
    on = [schema.DIM_NAMES[i] for i in np.nonzero(umi)[0]]
    assert on == [f"left_ee_pos[{i}]" for i in range(3)] + [f"left_ee_quat[{i}]" for i in range(4)] + [
        "left_gripper[0]"
    ]
    assert schema.embodiment_spec("arx").mask().sum() == 2 * (3 + 4 + 1 + 6)
    assert schema.embodiment_spec("agibot_g01").mask().sum() == 2 * (3 + 4 + 1 + 7) + 4
    assert schema.embodiment_spec("human").mask().sum() == 0
    with pytest.raises(schema.SchemaError, match="unknown embodiment"):
        schema.embodiment_spec("spot")
    np.testing.assert_allclose(schema.canonical_quat(np.array([0, 0, 0, -2.0])), [0, 0, 0, 1])


def test_stats_leave_non_finite_values_out_and_refuse_non_finite_results(episodes):
    clean = [dataclasses.replace(ep) for ep in episodes if ep.num_steps]
    dirty, planted = [], {}
    for ep in clean:
        state, actions = ep.state.copy(), ep.actions.copy()
        for stream, values, mask, step, bad in (
            ("state", state, ep.state_mask, 3, np.nan),
            ("action", actions, ep.action_mask, 5, np.inf),
        ):
            if mask[step].any():  # a present value: a NaN joint reading, an inf action
                values[step, np.argmax(mask[step])] = bad
                planted[ep.embodiment, stream] = planted.get((ep.embodiment, stream), 0) + 1
        dirty.append(dataclasses.replace(ep, state=state, actions=actions))
    assert planted
    want, got = stats_lib.compute_stats(clean), stats_lib.compute_stats(dirty)
    for name, streams in got["embodiments"].items():
        for stream in ("state", "action"):
            table = streams[stream]
            assert all(np.isfinite(table[k]).all() for k in ("mean", "std", "q01", "q99")), (name, stream)
            assert sum(table["nonfinite"]) == planted.get((name, stream), 0)
            # the same as the statistics of the other values: the NaN/inf steps count as masked
            ref = want["embodiments"][name][stream]
            assert np.array_equal(np.array(table["count"]) + np.array(table["nonfinite"]), ref["count"])
    huge = dataclasses.replace(clean[0], actions=np.where(clean[0].action_mask > 0, 1e300, 0.0))
    with pytest.raises(stats_lib.StatsError, match=r"non-finite normalisation statistics.*\.action\.std\["):
        stats_lib.compute_stats([huge])
