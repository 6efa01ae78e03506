"""The grain loader on real ArrayRecord shards written by data_pipeline.shards.

Episodes are hand-made with known values: latent frame k of view i is filled with
100*i + k, action (t, d) = t + d/100, state (t, d) = -t - d/100, reward t = t/1000, so that
alignment can be read off the samples.
"""

import ast
import dataclasses
import functools
import json
import operator
from pathlib import Path
from typing import cast

import grain
import numpy as np
import orbax.checkpoint as ocp
import pytest
from array_record.python.array_record_module import ArrayRecordReader, ArrayRecordWriter

from data_pipeline.labels import dense_rewards, labels_for, step_discount
from data_pipeline.loader import (
    ITERATOR_ITEM,
    BadRecordError,
    Loader,
    LoaderConfig,
    device_slots,
    restore_args,
    save_args,
)
from data_pipeline.shards import WRITER_OPTIONS, ShardSet, encode_record, write_shard_set
from tau0_jax.base import fields
from tau0_jax.base.schema import ACTION_DIM, EMBODIMENT, EMBODIMENT_ID, Episode, Segment, slot_slice
from tau0_jax.configs import ConfigError, RewardLabelConfig, WindowGeometry, apply_overrides, from_dict, to_dict

LAT = (2, 3, 4)  # per-view latent (h, w, z)
TEXT_DIM = 8
G = WindowGeometry.tiny()  # M=1, H_v=2, H_a=8, 4 steps per latent, 1 step per frame
VIEWS = ("head", "left_wrist")  # the canvas: the episodes' views, ego clips in the head slot (view_slots)
VIEW_VALUE = {"head": 0, "left_wrist": 1, "ego": 3}  # latent value offset / 100
STEP_GAMMA = step_discount(RewardLabelConfig().discount_per_second, 20.0)  # the default shape at 20 Hz


def make_episode(eid, source, embodiment, views, num_latents, text_id="", mask=None, reward_from=None, lat=LAT):
    T = 4 * (num_latents - 1) + 1  # control steps at the video rate (1 step per frame)
    t = np.arange(T, dtype=np.float32)[:, None]
    d = np.arange(ACTION_DIM, dtype=np.float32)[None, :] / 100
    m = np.tile(EMBODIMENT[embodiment].mask() if mask is None else mask, (T, 1)).astype(np.float32)
    # one labelled segment [reward_from, T) (a failed one in a failure episode): the loader
    # computes the labels from it (LoaderConfig.rewards); the stored arrays are the build's
    segments = [] if reward_from is None else [Segment("task", reward_from, T, 1.0, source != "failure")]
    outcome = "failure" if source == "failure" else ("success" if reward_from is not None else "unknown")
    rewards, reward_mask = dense_rewards(segments, T, outcome, gamma=STEP_GAMMA)
    latents = {
        v: np.broadcast_to(
            (100 * VIEW_VALUE[v] + np.arange(num_latents, dtype=np.float32))[:, None, None, None], (num_latents,) + lat
        ).copy()
        for v in views
    }
    return Episode(
        episode_id=eid,
        source=source,
        embodiment=embodiment,
        control_hz=20.0,
        video_fps=20.0,
        timestamps=np.arange(T) / 20.0,
        state=(-(t + d)) * m,
        state_mask=m,
        actions=(t + d) * m,
        action_mask=m,
        views=tuple(views),
        instruction=f"task {text_id}",
        text_id=text_id,
        latents=latents,
        rewards=rewards,
        reward_mask=reward_mask,
        segments=segments,
        outcome=outcome,
    )


def corpus():
    umi_mask = EMBODIMENT["umi"].mask().copy()
    umi_mask[slot_slice("left_joints")] = 1  # a (wrong) claim the loader's UMI rule must ignore
    eps = [
        make_episode(
            f"robot{i}", "robot", "franka_dual", ("head", "left_wrist"), 8 + i, text_id="t_long", reward_from=4
        )
        for i in range(3)
    ]
    eps += [
        make_episode(f"umi{i}", "umi", "umi", ("left_wrist",), 8, text_id="t_short", mask=umi_mask) for i in range(2)
    ]
    eps += [make_episode(f"ego{i}", "ego", "human", ("ego",), 9) for i in range(2)]
    eps += [make_episode("fail0", "failure", "arx", ("head",), 8, text_id="t_short", reward_from=0)]
    rng = np.random.default_rng(0)
    texts = {
        "t_long": ("a long instruction", rng.normal(size=(20, TEXT_DIM)).astype(np.float32)),
        "t_short": ("short", rng.normal(size=(3, TEXT_DIM)).astype(np.float32)),
    }
    return eps, texts


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("shards")
    eps, texts = corpus()
    write_shard_set(d, eps, texts, episodes_per_shard=2, latents_per_record=4)
    return d


@pytest.fixture(scope="module")
def long_dir(tmp_path_factory):
    """Hundreds of windows per source. (grain's index_shuffle costs ~3 ms per element on a
    permutation of ~20 windows but ~60 us on ~1000.)"""
    d = tmp_path_factory.mktemp("long")
    kinds = (("robot", "franka_dual", 30), ("umi", "umi", 16), ("ego", "human", 24), ("failure", "arx", 14))
    eps = [
        make_episode(f"{source}{i:02d}", source, emb, ("head",), 30, lat=(1, 1, 2))
        for source, emb, n in kinds
        for i in range(n)
    ]
    write_shard_set(d, eps, {}, episodes_per_shard=16)
    return d


def config(shard_dir, **kw):
    kw.setdefault("num_workers", 0)
    kw.setdefault("global_batch_size", 4)
    kw.setdefault("weights", (0.4, 0.2, 0.3, 0.1))
    kw.setdefault("geometry", G)
    return LoaderConfig(shard_dirs=(str(shard_dir),), **kw)


def at(ds: grain.MapDataset, i: int):
    """Element i of a loader dataset (grain types `ds[i]` as optional, None for a filtered
    element; the loader's datasets filter nothing)."""
    x = ds[i]
    assert x is not None, i
    return x


def take(it, n):
    return [next(it) for _ in range(n)]


def test_config_is_a_registered_config(shard_dir):
    cfg = apply_overrides(config(shard_dir), ["seed=3", "geometry.memory_frames=2", "weights=(1,0,0,1)"])
    assert cfg.seed == 3 and cfg.geometry.n_context == 3 and cfg.weights == (1.0, 0.0, 0.0, 1.0)
    assert from_dict(json.loads(json.dumps(to_dict(cfg)))) == cfg


def test_batches_have_the_contract_shapes(shard_dir):
    loader = Loader(config(shard_dir))
    assert loader.layout.views == VIEWS and loader.layout.text_dim == TEXT_DIM
    batch = next(loader.iterator())
    fields.check_batch(batch, loader.batch_shapes())
    for k in fields.FLOAT_FIELDS:
        assert batch[k].dtype == np.float32, k
    for k in fields.INT_FIELDS:
        assert batch[k].dtype == np.int32, k


def _samples_by_source(shard_dir, n=40, **kw):
    loader = Loader(config(shard_dir, **kw))
    out = {s: [] for s in fields.SOURCES}
    for i in range(n):
        s = at(loader.samples(), i)
        out[fields.SOURCES[int(s["source"])]].append(s)
    assert all(out.values()), {k: len(v) for k, v in out.items()}
    return out


def test_mask_rules_per_source_on_real_shards(shard_dir):
    by = _samples_by_source(shard_dir, umi_action_weight=0.5)
    umi_slots = device_slots()
    franka, umi = EMBODIMENT["franka_dual"].mask() > 0, EMBODIMENT["umi"].mask() > 0
    nc = G.n_context
    for s in by["robot"]:
        assert np.all(s["action_loss_mask"] == franka[None]) and np.all(s["state_mask"] == franka)
        assert s["reward_mask"].sum() > 0 and s["embodiment"] == EMBODIMENT_ID["franka_dual"]
        np.testing.assert_array_equal(s["view_mask"], [1, 1])
        assert np.all(s["video_mask"][:nc] == 0) and np.all(s["video_mask"][nc:] == [1, 1])
    for s in by["umi"]:
        # only left EE pose + gripper, down-weighted; the episode's joint claim is ignored
        assert np.all(s["action_loss_mask"] == 0.5 * umi[None]) and np.all(s["action_mask"] == umi[None])
        assert not np.any(s["action_mask"][:, ~umi_slots]) and np.all(s["actions"][:, ~umi] == 0)
        assert s["reward_mask"].sum() == 0
        np.testing.assert_array_equal(s["view_mask"], [0, 1])
    for s in by["ego"]:
        for k in ("action_mask", "action_loss_mask", "state_mask", "reward_mask", "text_mask"):
            assert s[k].sum() == 0, k
        assert np.all(s["actions"] == 0) and np.all(s["state"] == 0) and np.all(s["rewards"] == 0)
        np.testing.assert_array_equal(s["view_mask"], [1, 0])  # the ego clip fills the head slot
        assert np.all(s["latents"][:, :, : LAT[1]] >= 100 * VIEW_VALUE["ego"])  # its own latents, not a head's
        assert s["video_mask"].sum() == G.future_frames
    arx = EMBODIMENT["arx"].mask() > 0
    for s in by["failure"]:
        assert s["action_loss_mask"].sum() == 0  # never a VAM imitation target
        assert np.all(s["action_mask"] == arx[None]) and np.any(s["actions"] != 0)  # live ACVS input
        assert np.all(s["reward_mask"] == 1)
    for s in functools.reduce(operator.iadd, by.values(), []):  # missing views are zeros in the canvas
        w = LAT[1]
        for i, present in enumerate(s["view_mask"]):
            if not present:
                assert np.all(s["latents"][:, :, i * w : (i + 1) * w] == 0)


def test_text_is_padded_or_truncated_with_mask(shard_dir):
    by = _samples_by_source(shard_dir)
    ss = ShardSet.open(shard_dir)
    long, short = ss.text_embedding("t_long"), ss.text_embedding("t_short")
    r, u = by["robot"][0], by["umi"][0]
    np.testing.assert_array_equal(r["text"], long[:16])  # 20 tokens truncated to text_len 16
    np.testing.assert_array_equal(r["text_mask"], np.ones(16))
    np.testing.assert_array_equal(u["text"][:3], short)
    assert np.all(u["text"][3:] == 0) and u["text_mask"].tolist() == [1] * 3 + [0] * 13


def test_window_alignment_on_a_hand_made_episode(shard_dir):
    loader = Loader(config(shard_dir, weights=(1, 0, 0, 0)))
    stats = json.loads((Path(shard_dir) / "stats.json").read_text())["embodiments"]["franka_dual"]
    mean, std = np.array(stats["action"]["mean"]), np.array(stats["action"]["std"]) + 1e-6
    smean, sstd = np.array(stats["state"]["mean"]), np.array(stats["state"]["std"]) + 1e-6
    franka = EMBODIMENT["franka_dual"].mask() > 0
    d = np.arange(ACTION_DIM) / 100
    ids = [e.episode_id for e in ShardSet.open(shard_dir).episodes]
    seen = set()
    for i in range(len(loader.indexes[0])):
        s = at(loader.samples(), i)
        _, _, episode, c = s["window"].tolist()
        seen.add((ids[episode], c))
        n_lat = 8 + int(ids[episode][-1])  # robot{k} has 8 + k latents
        # latent frames c-M .. c+H_v of the episode: values c-1, c, c+1, c+2 in each present view
        assert G.memory_frames <= c <= n_lat - 1 - G.future_frames
        frame_values = s["latents"][:, 0, 0, 0]
        np.testing.assert_array_equal(frame_values, np.arange(c - 1, c + 3))
        np.testing.assert_array_equal(s["latents"][:, 0, LAT[1], 0], 100 + np.arange(c - 1, c + 3))
        # actions: control steps 4c .. 4c+7 (the step of latent c's last frame, then H_a - 1 more)
        steps = 4 * c + np.arange(G.action_horizon)
        raw = s["actions"] * std + mean
        np.testing.assert_allclose(raw[:, franka], (steps[:, None] + d[None])[:, franka], atol=1e-4)
        np.testing.assert_allclose((s["state"] * sstd + smean)[franka], -(4 * c + d)[franka], atol=1e-4)
        end = 4 * (n_lat - 1)  # the segment's last step
        np.testing.assert_allclose(s["rewards"], np.where(steps >= 4, STEP_GAMMA ** (end - steps), 0), rtol=1e-6)
        np.testing.assert_array_equal(s["reward_mask"], (steps >= 4).astype(np.float32))
        # ACVS block j of the chunk is the 4 steps leading to future latent c+1+j
        for j in range(G.future_frames):
            blk = raw[G.action_block(j), 0]
            np.testing.assert_allclose(blk, 4 * (c + j) + np.arange(4), atol=1e-4)
    expect = {(f"robot{k}", c) for k in range(3) for c in range(G.memory_frames, 8 + k - G.future_frames)}
    assert seen == expect  # every valid window, no window crossing the episode end


def test_mixture_proportions_over_10000_samples(long_dir):
    weights = (0.5, 0.2, 0.25, 0.05)
    refs = Loader(config(long_dir, weights=weights)).window_refs()
    sources = np.array([at(refs, i)[0] for i in range(10_000)])
    share = np.bincount(sources, minlength=4) / 10_000
    np.testing.assert_allclose(share, weights, atol=0.02)
    # the decoded batches carry the same sources, and the iterator counts them
    it = Loader(config(long_dir, weights=weights)).iterator()
    got = np.concatenate([b["source"] for b in take(it, 25)])
    np.testing.assert_array_equal(got, sources[:100])
    assert it.metrics()["loader/samples/robot"] == int(np.sum(got == 0))


def test_shuffle_is_reseeded_per_epoch(shard_dir):
    refs = Loader(config(shard_dir, weights=(1, 0, 0, 0))).window_refs()
    n = len(Loader(config(shard_dir)).indexes[0])
    first, second = [at(refs, i) for i in range(n)], [at(refs, i) for i in range(n, 2 * n)]
    assert sorted(first) == sorted(second) and first != second
    other = Loader(config(shard_dir, weights=(1, 0, 0, 0), seed=1)).window_refs()
    assert [at(other, i) for i in range(n)] != first


def test_orbax_save_restore_gives_identical_batches(long_dir, tmp_path):
    cfg = config(long_dir)
    it = Loader(cfg).iterator()
    take(it, 7)
    # grain's handler follows orbax's CheckpointHandler protocol without subclassing it
    handler = cast(ocp.CheckpointHandler, grain.checkpoint.CheckpointHandler())
    with ocp.CheckpointManager(tmp_path / "ckpt", item_handlers={ITERATOR_ITEM: handler}) as mngr:
        mngr.save(7, args=ocp.args.Composite(**{ITERATOR_ITEM: save_args(it)}))
        after = take(it, 100)  # grain's handler is blocking: the state was taken in save()
        mngr.wait_until_finished()
        resumed = Loader(cfg).iterator()
        mngr.restore(7, args=ocp.args.Composite(**{ITERATOR_ITEM: restore_args(resumed)}))
    again = take(resumed, 100)
    for a, b in zip(after, again, strict=True):
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert resumed.metrics() == it.metrics()


def test_changed_weights_on_resume_follow_the_new_mixture(long_dir, caplog):
    old = Loader(config(long_dir, weights=(0.5, 0.2, 0.25, 0.05))).iterator()
    take(old, 10)
    state = json.loads(json.dumps(old.get_state()))
    new_weights = (0.1, 0.1, 0.1, 0.7)
    resumed = Loader(config(long_dir, weights=new_weights)).iterator()
    with caplog.at_level("WARNING", logger="data_pipeline.loader"):
        resumed.set_state(state)
    assert any("weights changed on resume" in r.message for r in caplog.records)
    sources = np.concatenate([b["source"] for b in take(resumed, 50)])
    np.testing.assert_allclose(np.bincount(sources, minlength=4) / sources.size, new_weights, atol=0.02)
    assert resumed.metrics()["loader/batches"] == 60  # counters carry over


def test_two_processes_draw_disjoint_samples_covering_one(shard_dir):
    one = Loader(config(shard_dir, num_epochs=1)).batches()
    two = [Loader(config(shard_dir, num_epochs=1), process_index=p, process_count=2).batches() for p in range(2)]
    assert len(two[0]) == len(two[1]) == len(one) > 0
    all_one, all_two = [], [[], []]
    for b in range(len(one)):
        g = [tuple(w) for w in at(one, b)["window"].tolist()]
        parts = [[tuple(w) for w in at(two[p], b)["window"].tolist()] for p in range(2)]
        assert sorted(parts[0] + parts[1]) == sorted(g)  # step b: local batches = the global batch
        all_one += g
        for p in range(2):
            all_two[p] += parts[p]
    assert not set(all_two[0]) & set(all_two[1])
    assert len(set(all_one)) == len(all_one)  # one epoch: every window at most once
    # sample_id: (global batch, position in it), the same for a sample whatever the process count
    for b in range(len(one)):
        ids = {
            tuple(w): tuple(i)
            for w, i in zip(at(one, b)["window"].tolist(), at(one, b)["sample_id"].tolist(), strict=True)
        }
        assert sorted(ids.values()) == [(b, i) for i in range(4)]
        for p in range(2):
            for w, i in zip(at(two[p], b)["window"].tolist(), at(two[p], b)["sample_id"].tolist(), strict=True):
                assert ids[tuple(w)] == tuple(i)
                assert i[1] % 2 == p  # position i·n + p
    with pytest.raises(ConfigError, match="not divisible"):
        Loader(config(shard_dir, global_batch_size=3), process_index=0, process_count=2)


def _rewrite_record(shard_dir, tmp_path, new_bytes):
    """Copy of the shard set in which the first record of robot episode 1 is replaced."""
    import shutil

    d = tmp_path / "bad"
    shutil.copytree(shard_dir, d)
    ref = next(e for e in ShardSet.open(d).episodes if e.episode_id == "robot1")
    path = d / ref.shard
    reader = ArrayRecordReader(str(path))
    records = reader.read_all()
    reader.close()
    target = ref.records[0][0]
    records[target] = new_bytes(records[target])
    writer = ArrayRecordWriter(str(path), WRITER_OPTIONS)
    for r in records:
        writer.write(r)
    writer.close()
    return d, ref, target


def _all_robot_samples(loader):
    it = iter(loader.batches().to_iter_dataset())
    return it, [next(it) for _ in range(len(loader.indexes[0]))]


def test_undecodable_record_raises_naming_shard_and_record(shard_dir, tmp_path):
    d, ref, rec = _rewrite_record(shard_dir, tmp_path, lambda b: b"not an npz archive")
    loader = Loader(config(d, weights=(1, 0, 0, 0), global_batch_size=1))
    with pytest.raises(BadRecordError, match=rf"{ref.shard} records \[{rec}.*episode robot1"):
        _all_robot_samples(loader)


def test_wrong_shape_record_is_skipped_counted_and_logged(shard_dir, tmp_path, caplog):
    def wrong_shape(data):
        from data_pipeline.shards import decode_record

        meta, arrays = decode_record(data)
        arrays["latents/head"] = arrays["latents/head"][:, :, :2]  # w 3 -> 2
        return encode_record(meta, arrays)

    d, ref, rec = _rewrite_record(shard_dir, tmp_path, wrong_shape)
    with pytest.raises(BadRecordError, match=rf"{ref.shard} records \[{rec}.*episode robot1.*dimension"):
        _all_robot_samples(Loader(config(d, weights=(1, 0, 0, 0), global_batch_size=1)))
    loader = Loader(config(d, weights=(1, 0, 0, 0), global_batch_size=1, on_bad_record="skip"))
    n = len(loader.indexes[0])
    it = loader.iterator()
    with caplog.at_level("WARNING", logger="data_pipeline.loader"):
        batches = take(it, n)
    bad_windows = 4  # robot1's windows c = 1..4 read latents of [0, 4), the rewritten record
    assert it.bad_records_skipped == bad_windows
    logged = {r.message for r in caplog.records if "skipping bad record" in r.message}
    assert all(ref.shard in m and "episode robot1" in m for m in logged)
    assert len(logged) >= bad_windows  # (>=: the iterator may have decoded ahead)
    ids = [e.episode_id for e in ShardSet.open(d).episodes]
    drawn = [(ids[b["window"][0, 2]], b["window"][0, 3]) for b in batches]
    assert len(drawn) == n and not [w for w in drawn if w[0] == "robot1" and w[1] <= 4]
    assert drawn.count(("robot2", 1)) == 2  # ...replaced by the next episode's window, never dropped


def test_config_errors_name_the_problem(shard_dir, tmp_path):
    with pytest.raises(ConfigError, match="control_steps_per_frame"):
        Loader(config(shard_dir, geometry=WindowGeometry.paper_30hz()))
    with pytest.raises(ConfigError, match="weights needs 4 values"):
        Loader(config(shard_dir, weights=(1.0, 1.0)))
    ego_only = tmp_path / "ego_only"
    eps, texts = corpus()
    write_shard_set(ego_only, [e for e in eps if e.source == "ego"], texts)
    with pytest.raises(ConfigError, match=r"source 'robot' weight 0\.4 but"):
        Loader(config(ego_only))
    assert Loader(config(ego_only, weights=())).weights == {fields.SOURCE_ID["ego"]: pytest.approx(2 * 33 / 20 / 3600)}


@pytest.mark.slow
def test_mp_prefetch_workers_match_in_process_and_resume(shard_dir):
    cfg = config(shard_dir, num_workers=2)
    ref = Loader(config(shard_dir)).iterator()
    expected = take(ref, 12)
    it = Loader(cfg).iterator()
    got = take(it, 5)
    state = it.get_state()
    got += take(it, 7)
    it.close()
    for a, b in zip(expected, got, strict=True):
        np.testing.assert_array_equal(a["window"], b["window"])
        np.testing.assert_array_equal(a["sample_id"], b["sample_id"])
        np.testing.assert_array_equal(a["latents"], b["latents"])
    resumed = Loader(cfg).iterator()
    resumed.set_state(json.loads(json.dumps(state)))
    for a, b in zip(expected[5:], take(resumed, 7), strict=True):
        np.testing.assert_array_equal(a["window"], b["window"])
    resumed.close()


_WORKER_SCRIPT = """
import json, sys, time
from data_pipeline.loader import Loader, LoaderConfig
from tau0_jax.configs import WindowGeometry
cfg = LoaderConfig(shard_dirs=(sys.argv[1],), geometry=WindowGeometry.tiny(), num_workers=2,
                   global_batch_size=4, weights=(0.4, 0.2, 0.3, 0.1))
it = Loader(cfg, process_index=0, process_count=1).iterator()
next(it); next(it)
print("ready", flush=True)
time.sleep(600)
"""


def _gone(pid: int) -> bool:
    psutil = pytest.importorskip("psutil")
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def test_mp_prefetch_workers_exit_when_the_parent_is_killed(shard_dir):
    """kill -9 of a process iterating the loader with 2 worker processes: the workers (they
    poll their parent, loader.exit_with_parent) are gone within 10 s, not orphaned."""
    import os
    import signal
    import subprocess
    import sys
    import time

    psutil = pytest.importorskip("psutil")
    repo = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=repo + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.Popen(
        [sys.executable, "-c", _WORKER_SCRIPT, str(shard_dir)],
        cwd=repo,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert p.stdout is not None
        line = p.stdout.readline()
        assert line.strip() == "ready", line + p.stdout.read()
        workers = [c.pid for c in psutil.Process(p.pid).children(recursive=True)]
        assert len(workers) >= 2  # the two mp_prefetch workers (and multiprocessing's helpers)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
        deadline = time.time() + 10
        while not all(_gone(w) for w in workers) and time.time() < deadline:
            time.sleep(0.1)
        left = [w for w in workers if not _gone(w)]
        for w in left:  # clean up before failing
            os.kill(w, signal.SIGKILL)
        assert not left, f"worker processes {left} outlived their killed parent by 10 s"
    finally:
        if p.poll() is None:
            p.kill()
        if p.stdout is not None:
            p.stdout.close()


def test_several_shard_sets_share_one_normalisation(tmp_path):
    eps, texts = corpus()
    a, b = tmp_path / "a", tmp_path / "b"
    write_shard_set(a, [e for e in eps if e.episode_id in ("robot0", "ego0")], texts)
    write_shard_set(b, [e for e in eps if e.episode_id in ("robot2", "fail0")], texts)
    cfg = LoaderConfig(
        shard_dirs=(str(a), str(b)), geometry=G, num_workers=0, global_batch_size=2, weights=(1, 0, 0, 0)
    )
    with pytest.raises(ConfigError, match="different statistics for embodiment 'franka_dual'"):
        Loader(cfg)
    loader = Loader(LoaderConfig(**{**cfg.__dict__, "stats_path": str(a / "stats.json")}))
    assert loader.stats == json.loads((a / "stats.json").read_text())
    sets = {int(at(loader.samples(), i)["window"][1]) for i in range(len(loader.indexes[0]))}
    assert sets == {0, 1}


def test_loads_data_pipeline_synthetic_shards(tmp_path):
    """End to end with Data pipeline I's own builder (rendered scenes, pixel-pool encoder,
    labels, hash text encoder) at 30 Hz / 20 fps."""
    from data_pipeline import synthetic

    synthetic.tiny_shard_set(tmp_path, n_robot=1)
    loader = Loader(
        LoaderConfig(
            shard_dirs=(str(tmp_path),),
            geometry=WindowGeometry.tiny_30hz(),
            num_workers=0,
            global_batch_size=8,
            weights=(1, 1, 1, 1),
        )
    )
    batch = next(loader.iterator())
    fields.check_batch(batch, loader.batch_shapes())
    src = batch["source"]
    assert set(src.tolist()) == {0, 1, 2, 3}
    loss_dims = batch["action_loss_mask"].sum(1) > 0  # [B, A]
    assert np.all(loss_dims[src == 1] <= device_slots()) and loss_dims[src == 1].any()
    assert not loss_dims[(src == 2) | (src == 3)].any()
    assert batch["reward_mask"][src == 3].sum() > 0 and batch["reward_mask"][src == 2].sum() == 0


def test_batches_decode_in_several_read_threads_without_building_an_ast(shard_dir, monkeypatch):
    """np.load's header parser (ast.literal_eval) races across threads on CPython 3.11 < 3.11.8;
    with ast.parse failing, a batch decoded by 4 read threads must still equal the reference."""
    want = take(Loader(config(shard_dir, read_threads=1)).iterator(), 3)
    threaded = Loader(config(shard_dir, read_threads=4)).iterator()

    def no_ast(*args, **kwargs):
        raise AssertionError("an AST was built while a record was decoded")

    monkeypatch.setattr(ast, "parse", no_ast)
    monkeypatch.setattr(ast, "literal_eval", no_ast)
    try:
        got = take(threaded, 3)
    finally:
        monkeypatch.undo()  # pytest itself needs ast to report a failure
    for a, b in zip(want, got, strict=True):
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_two_label_shapes_give_two_reward_curves_from_the_same_shards(shard_dir):
    """The label shape is a loader setting: the same shards, two LoaderConfig.rewards, two
    curves, each equal to data_pipeline.labels on the stored segments."""
    ss = ShardSet.open(shard_dir)
    index = [e.episode_id for e in ss.episodes].index("robot2")
    ep = ss.read_episode(ss.episodes[index])
    curves = {}
    for name, shape in (
        ("default", RewardLabelConfig()),
        ("short", RewardLabelConfig(discount_per_second=0.05, failure_value=2.0, baseline=0.2)),
    ):
        loader = Loader(config(shard_dir, weights=(1, 0, 0, 0), rewards=shape))
        samples = [at(loader.samples(), i) for i in range(len(loader.indexes[0]))]
        curve = {}
        for s in samples:
            _, _, episode, c = s["window"].tolist()
            if episode == index:
                for k, step in enumerate(4 * c + np.arange(G.action_horizon)):
                    if s["reward_mask"][k] > 0:
                        curve[int(step)] = float(s["rewards"][k])
        ref, mask = labels_for(
            ep,
            discount_per_second=shape.discount_per_second,
            failure_value=shape.failure_value,
            baseline=shape.baseline,
        )
        assert curve and all(mask[t] > 0 and abs(ref[t] - v) < 1e-6 for t, v in curve.items()), name
        curves[name] = curve
    steps = sorted(curves["default"])
    assert steps == sorted(curves["short"])
    assert all(curves["short"][t] < curves["default"][t] for t in steps[:-1])  # faster discount: lower early
    g = step_discount(0.05, 20.0)  # consecutive labels: (r_t − b) = γ·(r_{t+1} − b)
    a, b = steps[-2], steps[-1]
    assert curves["short"][a] - 0.2 == pytest.approx(g * (curves["short"][b] - 0.2), rel=1e-5)
    assert curves["short"][steps[0]] >= 0.2  # the baseline
    with pytest.raises(ConfigError, match="discount_per_second"):
        RewardLabelConfig(discount_per_second=0.0)


def _pod_like_sets(tmp_path):
    """A mixture like the pod's: robot shards with three cameras, UMI with one wrist camera,
    ego clips, each its own shard set."""
    robot = [
        make_episode(f"r{i}", "robot", "franka_dual", ("head", "left_wrist", "right_wrist"), 8, reward_from=4)
        for i in range(2)
    ]
    umi = [make_episode(f"u{i}", "umi", "umi", ("left_wrist",), 8) for i in range(2)]
    ego = [make_episode(f"e{i}", "ego", "human", ("ego",), 8) for i in range(2)]
    dirs = []
    for name, eps in (("robot", robot), ("umi", umi), ("ego", ego)):
        d = tmp_path / name
        write_shard_set(d, eps, {}, episodes_per_shard=2)
        dirs.append(str(d))
    return tuple(dirs)


VIEW_VALUE["right_wrist"] = 2


def test_pod_like_mixture_fills_three_slots_with_ego_in_the_head_slot(tmp_path):
    dirs = _pod_like_sets(tmp_path)
    loader = Loader(LoaderConfig(shard_dirs=dirs, num_workers=0, global_batch_size=4, weights=(1, 1, 1, 0), geometry=G))
    assert loader.layout.views == ("head", "left_wrist", "right_wrist")
    by = {s: [] for s in fields.SOURCES}
    for i in range(30):
        x = at(loader.samples(), i)
        by[fields.SOURCES[int(x["source"])]].append(x)
    w = LAT[1]
    for x in by["robot"]:
        np.testing.assert_array_equal(x["view_mask"], [1, 1, 1])
    for x in by["umi"]:
        np.testing.assert_array_equal(x["view_mask"], [0, 1, 0])
    for x in by["ego"]:
        np.testing.assert_array_equal(x["view_mask"], [1, 0, 0])
        assert np.all(x["latents"][:, :, :w] >= 300) and np.all(x["latents"][:, :, w:] == 0)
    assert all(by[s] for s in ("robot", "umi", "ego"))
    # without the alias the ego clip gets a column of its own, empty at deployment
    plain = Loader(dataclasses.replace(loader.cfg, view_slots=()))
    assert plain.layout.views == ("head", "left_wrist", "right_wrist", "ego")


def test_view_union_mismatch_names_the_shard_sets_and_their_views(tmp_path):
    dirs = _pod_like_sets(tmp_path)
    cfg = LoaderConfig(shard_dirs=dirs, num_workers=0, geometry=G, views=("head", "left_wrist"))
    with pytest.raises(ConfigError, match=r"leaves out canvas slot\(s\) \['right_wrist'\]") as e:
        Loader(cfg)
    msg = str(e.value)
    assert f"{dirs[0]}: head, left_wrist, right_wrist" in msg and f"{dirs[2]}: ego->head" in msg
    with pytest.raises(ConfigError, match="not VIEW=SLOT"):
        Loader(dataclasses.replace(cfg, views=(), view_slots=("ego:head",)))
    both = tmp_path / "both"
    write_shard_set(both, [make_episode("x", "robot", "franka_dual", ("head", "ego"), 8)], {})
    with pytest.raises(ConfigError, match=r"episode x has views \['head', 'ego'\].*one canvas slot"):
        Loader(LoaderConfig(shard_dirs=(str(both),), num_workers=0, geometry=G))
