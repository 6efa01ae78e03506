"""`python -m data_pipeline ingest|build|finalize|inspect` end to end on real files."""

import json
import shutil

import numpy as np
import pytest

from data_pipeline import mcap_write, pipeline, synthetic
from data_pipeline.__main__ import main
from data_pipeline.shards import ShardError, ShardSet
from data_pipeline.topic_maps import load_topic_map


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    root = tmp_path_factory.mktemp("raw")
    synthetic.write_raw_corpus(root, n_robot=2, n_failure=1, n_umi=1, n_ego=1, seed=3)
    good = next((root / "robot_ros2").glob("*.mcap"))
    data = good.read_bytes()
    (root / "robot_ros2" / "corrupt.mcap").write_bytes(data[: len(data) // 2])
    mcap_write.episode_to_mcap(
        synthetic.robot_episode(99),
        root / "robot_ros2" / "no_gripper.mcap",
        load_topic_map("synthetic_ros2"),
        skip=lambda topic, t: topic == "/synthetic/gripper_state",
    )
    clip = next((root / "ego").glob("*.mp4")).read_bytes()
    (root / "ego" / "truncated.mp4").write_bytes(clip[: len(clip) // 3])
    return root


@pytest.fixture(scope="module")
def episodes(raw, tmp_path_factory):
    out = tmp_path_factory.mktemp("episodes")
    assert main(["ingest", str(raw), "--out", str(out), "--workers", "2", "--no-progress"]) == 0
    return out


def test_ingest_summary_counts_bad_files(raw, episodes, capsys):
    s = json.loads((episodes / "ingest-summary-00000-of-00001.json").read_text())
    assert s["files_read"] == 8 and s["episodes_written"] == 5
    reasons = {r["path"].rsplit("/", 1)[-1]: r["reason"] for r in s["files_skipped"]}
    assert set(reasons) == {"corrupt.mcap", "no_gripper.mcap", "truncated.mp4"}
    assert "corrupt.mcap" in reasons["corrupt.mcap"]
    assert "missing mapped topic(s): /synthetic/gripper_state" in reasons["no_gripper.mcap"]
    assert "truncated.mp4" in reasons["truncated.mp4"]
    # resumable: a second run reads only the skipped files again (they may have been fixed)
    again = pipeline.run_ingest([raw], episodes, progress=False)
    assert again.files_read == 3 and again.files_already_done == 5 and again.files_redone == 3
    assert again.episodes_written == 0 and len(again.files_skipped) == 3


def test_a_fixed_log_or_a_changed_topic_map_is_ingested_again(raw, tmp_path, capsys):
    logs, out = tmp_path / "logs", tmp_path / "episodes"
    shutil.copytree(raw / "robot_ros2", logs)
    first = pipeline.run_ingest([logs], out, progress=False)
    assert len(first.files_skipped) == 2  # corrupt.mcap, no_gripper.mcap
    good = next(p for p in sorted(logs.glob("*.mcap")) if p.name not in ("corrupt.mcap", "no_gripper.mcap"))
    shutil.copy(good, logs / "corrupt.mcap")  # the user fixes the truncated log
    second = pipeline.run_ingest([logs], out, progress=False)
    assert second.files_read == 2 and second.episodes_written == 1 and len(second.files_skipped) == 1
    before = sorted(p.name for p in (out / "robot").glob("*.npz"))
    local = logs / "topic_map.yaml"  # the map beside the logs (data_pipeline.synthetic wrote it)
    local.write_text(local.read_text().replace("gap_tolerance_s: 0.2", "gap_tolerance_s: 0.3"))
    third = pipeline.run_ingest([logs], out, progress=False)
    n_logs = len(list(logs.glob("*.mcap")))
    assert third.files_redone == n_logs and third.files_already_done == 0  # every log's topic map changed
    assert sorted(p.name for p in (out / "robot").glob("*.npz")) == before  # replaced, not duplicated
    # every input skipped: a summary line and a non-zero exit
    bad = tmp_path / "bad"
    bad.mkdir()
    shutil.copy(logs / "no_gripper.mcap", bad / "only.mcap")
    assert (
        main(["ingest", str(bad), "--out", str(tmp_path / "none"), "--topic-map", "synthetic_ros2", "--no-progress"])
        == 1
    )
    assert "every one of the 1 inputs read was skipped" in capsys.readouterr().err


def _mtimes(d):
    return {p.name: p.stat().st_mtime_ns for p in d.glob("*.array_record")}


def test_build_interrupted_resumes_and_is_idempotent(episodes, tmp_path):
    out = tmp_path / "shards"
    first = pipeline.run_build(episodes, out, encoder="pixel-pool", episodes_per_shard=1, max_shards=2, progress=False)
    assert first.shards_written == 2 and not (out / "index.json").exists()
    done = _mtimes(out)
    second = pipeline.run_build(episodes, out, encoder="pixel-pool", episodes_per_shard=1, progress=False)
    assert (second.shards_skipped, second.shards_written) == (2, 3)
    after = _mtimes(out)
    assert all(after[k] == v for k, v in done.items())  # finished shards were not re-encoded
    index = (out / "index.json").read_text()
    third = pipeline.run_build(episodes, out, encoder="pixel-pool", episodes_per_shard=1, progress=False)
    assert (third.shards_skipped, third.shards_written) == (5, 0)
    assert _mtimes(out) == after and (out / "index.json").read_text() == index
    ss = ShardSet.open(out)
    assert sorted({e.source for e in ss.episodes}) == ["ego", "failure", "robot", "umi"]
    assert len(list((out / "_text_cache").glob("*.npz"))) == len(ss.texts)


def test_stats_match_numpy(episodes, tmp_path):
    out = tmp_path / "s"
    pipeline.run_build(episodes, out, encoder="pixel-pool", progress=False)
    ss = ShardSet.open(out)
    assert ss.stats is not None
    for emb, table in ss.stats["embodiments"].items():
        eps = [ss.read_episode(r) for r in ss.episodes if r.embodiment == emb]
        for kind, vals, masks in (("action", "actions", "action_mask"), ("state", "state", "state_mask")):
            v = np.concatenate([getattr(e, vals) for e in eps]).astype(np.float64)
            m = np.concatenate([getattr(e, masks) for e in eps]) > 0
            for d in range(v.shape[1]):
                x = v[m[:, d], d]
                got = {k: table[kind][k][d] for k in ("mean", "std", "q01", "q99", "count")}
                if x.size == 0:
                    assert got == {"mean": 0.0, "std": 1.0, "q01": 0.0, "q99": 0.0, "count": 0}
                    continue
                np.testing.assert_allclose(
                    [got["mean"], got["std"], got["q01"], got["q99"]],
                    [x.mean(), x.std(), np.quantile(x, 0.01), np.quantile(x, 0.99)],
                    rtol=1e-9,
                    atol=1e-9,
                    err_msg=f"{emb} {kind} dim {d}",
                )
                assert got["count"] == x.size


def test_sliced_builds_merge_to_the_full_index(episodes, tmp_path, capsys):
    full = tmp_path / "full"
    pipeline.run_build(episodes, full, encoder="pixel-pool", episodes_per_shard=2, progress=False)
    sliced = tmp_path / "sliced"
    for i in range(2):
        assert (
            main(
                [
                    "build",
                    str(episodes),
                    "--out",
                    str(sliced),
                    "--encoder",
                    "pixel-pool",
                    "--num-shards",
                    "2",
                    "--shard-index",
                    str(i),
                    "--no-progress",
                ]
            )
            == 0
        )
    assert not (sliced / "index.json").exists()
    assert main(["finalize", str(sliced)]) == 0
    a, b = ShardSet.open(full), ShardSet.open(sliced)
    assert [e.episode_id for e in a.episodes] == [e.episode_id for e in b.episodes]
    assert {e.shard for e in b.episodes} >= {
        "robot-00000-of-00002-0000.array_record",
        "robot-00001-of-00002-0000.array_record",
    }
    assert json.loads((full / "stats.json").read_text()) == json.loads((sliced / "stats.json").read_text())
    for ra, rb in zip(a.episodes, b.episodes, strict=True):
        la, lb = a.read_episode(ra).latents, b.read_episode(rb).latents
        assert la is not None and lb is not None
        np.testing.assert_array_equal(la[ra.views[0]], lb[rb.views[0]])
    capsys.readouterr()
    assert main(["inspect", str(sliced)]) == 0
    text = capsys.readouterr().out
    assert "source=failure" in text and "embodiment=umi" in text and "5 episodes" in text


def test_build_rejects_a_changed_episode_list(episodes, tmp_path):
    out = tmp_path / "x"
    pipeline.run_build(episodes, out, encoder="pixel-pool", episodes_per_shard=8, progress=False)
    extra = tmp_path / "eps2"
    shutil.copytree(episodes, extra)
    src = next((extra / "robot").glob("*.npz"))
    shutil.copy(src, src.with_name("zz-copy.npz"))
    with pytest.raises(Exception, match="finished shard was built from other episodes"):
        pipeline.run_build(extra, out, encoder="pixel-pool", episodes_per_shard=8, progress=False)


def test_a_rebuild_with_another_encoder_fails_naming_both(episodes, tmp_path):
    out = tmp_path / "x"
    pipeline.run_build(episodes, out, encoder="pixel-pool", episodes_per_shard=8, progress=False)
    index = json.loads((out / "index.json").read_text())
    assert index["build"]["encoder"] == "pixel-pool" and index["build"]["text_encoder"] == "hash"
    again = pipeline.run_build(episodes, out, encoder="pixel-pool", episodes_per_shard=8, progress=False)
    assert again.shards_written == 0  # the same encoders: a resumable rerun
    with pytest.raises(ShardError, match=r"'encoder': \('pixel-pool', 'pixel-pool:16'\).*never mixes encoders"):
        pipeline.run_build(episodes, out, encoder="pixel-pool:16", episodes_per_shard=8, progress=False)
    with pytest.raises(ShardError, match=r"'view_sizes': \(\{\}, \{'head': \[32, 32\]\}\)"):
        pipeline.run_build(
            episodes, out, encoder="pixel-pool", episodes_per_shard=8, view_sizes={"head": (32, 32)}, progress=False
        )
