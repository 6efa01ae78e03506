"""LeRobot datasets in: the tiny v2.1 and v3.0 datasets under tests/fixtures/lerobot, written by
the real LeRobot writers (its README says which versions), go through `python -m
data_pipeline ingest` with the example map `lerobot_so100`: frames equal what was written
within a mean absolute error of 3 (of 255; AV1 + yuv420p), states and actions exactly,
instructions, outcomes and progress labels from the tasks and feature columns; a rerun skips
what is done. v3.0 goes on through build and a few training steps. Bad input is named: a
missing video, a data file whose length disagrees with the video, a feature the map names
that the dataset lacks, an unsupported version, a Hub id, a map with a control_hz; a NaN state
masked on its stream (or the episode skipped), and the fixed file ingested again."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml

from data_pipeline import episode_files, lerobot, pipeline
from data_pipeline.__main__ import main
from data_pipeline.ego import IngestError
from data_pipeline.topic_maps import MAP_DIR, TopicMapError, load_topic_map
from tau0_jax.base import schema

REPO = Path(__file__).resolve().parents[2]
FIXTURES = REPO / "tests" / "fixtures" / "lerobot"
sys.path.insert(0, str(FIXTURES))

import pattern  # the fixtures' content, a pure function of (episode, camera, frame)

VERSIONS = {"v2.1": FIXTURES / "v21", "v3.0": FIXTURES / "v30"}
JOINTS, GRIPPER = schema.slot_slice("left_joints", 5), schema.slot_slice("left_gripper", 1)


def ingest(dataset: Path, out: Path, topic_map: str | Path = "lerobot_so100") -> pipeline.Summary:
    return pipeline.run_ingest([dataset], out, topic_map=str(topic_map), progress=False)


def episodes(out: Path) -> list:
    eps = [episode_files.load_episode(f) for f in sorted((out / "robot").glob("*.npz"))]
    return sorted(eps, key=lambda ep: ep.meta["lerobot_episode"])


@pytest.mark.parametrize("version", sorted(VERSIONS))
def test_ingest_reads_what_the_writer_wrote(version, tmp_path):
    dataset = VERSIONS[version]
    assert json.loads((dataset / "meta" / "info.json").read_text())["codebase_version"] == version
    s = ingest(dataset, tmp_path / "ep")
    assert (s.files_read, s.episodes_written, s.files_skipped, s.notes) == (3, 3, [], [])
    eps = episodes(tmp_path / "ep")
    assert [ep.meta["lerobot_episode"] for ep in eps] == [0, 1, 2]
    for i, ep in enumerate(eps):
        n = pattern.LENGTHS[i]  # 17, 21, 25: each 4k + 1, so nothing is trimmed
        assert ep.num_steps == ep.num_frames == n and ep.control_hz == ep.video_fps == pattern.FPS
        assert ep.embodiment == "so100" and ep.source == "robot" and ep.views == ("head", "left_wrist")
        assert ep.instruction == pattern.TASKS[i] and ep.meta["lerobot_version"] == version
        assert ep.outcome == ("success" if pattern.SUCCESS[i] else "failure")
        for view, camera in (("head", 0), ("left_wrist", 1)):
            want = pattern.frames(i, camera).astype(np.int16)
            assert ep.frames[view].shape == want.shape == (n, pattern.HEIGHT, pattern.WIDTH, 3)
            assert np.abs(ep.frames[view].astype(np.int16) - want).mean() < 3.0
        state = np.stack([pattern.state(i, t) for t in range(n)])
        action = np.stack([pattern.action(i, t) for t in range(n)])
        for got, want in ((ep.state, state), (ep.actions, action)):
            np.testing.assert_array_equal(np.concatenate([got[:, JOINTS], got[:, GRIPPER]], 1), want)
        assert ep.state_mask.sum(1).tolist() == [6.0] * n and ep.action_mask.sum(1).tolist() == [6.0] * n
        assert [(seg.start, seg.end) for seg in ep.segments] == [(t, t + 1) for t in range(n)]
        np.testing.assert_array_equal(
            np.array([seg.progress for seg in ep.segments], np.float32), [pattern.reward(i, t) for t in range(n)]
        )
    again = ingest(dataset, tmp_path / "ep")
    assert (again.files_already_done, again.files_read) == (3, 0)


def test_the_datasets_videos_are_not_ego_clips_and_a_map_is_needed(tmp_path):
    corpus = tmp_path / "corpus"
    shutil.copytree(VERSIONS["v2.1"], corpus / "so100_set")
    inputs = pipeline.find_inputs([corpus])
    assert [p.name for p in inputs] == ["#episode-000000", "#episode-000001", "#episode-000002"]
    with pytest.raises(TopicMapError, match="a LeRobot dataset needs a map of its features"):
        pipeline.run_ingest([corpus], tmp_path / "ep", progress=False)
    shutil.copy(MAP_DIR / "lerobot_so100.yaml", corpus / "so100_set" / "topic_map.yaml")  # a map in the root
    assert pipeline.run_ingest([corpus], tmp_path / "ep", progress=False).episodes_written == 3


@pytest.mark.slow  # three subprocesses (ingest, build, train): ~1 min on CPU
def test_the_cli_builds_and_trains_on_a_lerobot_dataset(tmp_path):
    """ingest -> build -> 2 training steps of the tiny demo VAM at the dataset's 10 Hz (a latent
    spans 4 control steps, so H_a = 2 x 4 = 8)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")

    def run(args):
        p = subprocess.run(
            [sys.executable, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=900, check=False
        )
        assert p.returncode == 0, f"{args}\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
        return p.stdout

    eps, shards, run_dir = tmp_path / "ep", tmp_path / "shards", tmp_path / "run"
    out = run(
        ["-m", "data_pipeline", "ingest", str(VERSIONS["v3.0"]), "--out", str(eps), "--topic-map", "lerobot_so100"]
    )
    assert "episodes written: 3" in out
    views = ["--view-size", "head=64x64", "--view-size", "left_wrist=64x64"]
    run(["-m", "data_pipeline", "build", str(eps), "--out", str(shards), "--encoder", "pixel-pool", *views])
    index = json.loads((shards / "index.json").read_text())
    assert len(index["episodes"]) == 3 and "so100" in index["embodiments"]
    sets = [f"data.shard_dirs={shards}", f"train.run_dir={run_dir}", "train.steps=2", "train.checkpoint_every=2"]
    sets += ["train.progress_bar=false", "data.num_workers=0", "data.geometry.control_steps_per_frame=1"]
    sets += ["data.geometry.action_horizon=8", "model.action.horizon=8"]
    cfg = str(REPO / "experiments" / "vam_tiny_demo.py")
    out = run(["-m", "tau0_jax.commands.cli", "train", "--config", cfg, *[x for s in sets for x in ("--set", s)]])
    summary = json.loads(out.split("summary: ", 1)[1].splitlines()[0])
    assert summary["step"] == 2 and summary["skipped"] == 0 and np.isfinite(summary["metrics"]["loss"])
    assert summary["metrics"]["action/robot"] > 0


def _copy(version: str, tmp_path: Path) -> Path:
    return Path(shutil.copytree(VERSIONS[version], tmp_path / version.replace(".", "")))


def test_a_missing_video_and_lengths_that_disagree_are_named(tmp_path):
    v21 = _copy("v2.1", tmp_path)
    gone = v21 / "videos" / "chunk-000" / "observation.images.wrist" / "episode_000001.mp4"
    gone.unlink()
    data = v21 / "data" / "chunk-000" / "episode_000002.parquet"
    table = pq.read_table(data)
    pq.write_table(table.slice(0, table.num_rows - 4), data)  # 21 rows where the video and metadata have 25
    s = ingest(v21, tmp_path / "ep")
    assert s.episodes_written == 1 and len(s.files_skipped) == 2
    reasons = {Path(x["path"]).name: x["reason"] for x in s.files_skipped}
    assert reasons["#episode-000001"] == f"{gone}: missing video file"
    assert reasons["#episode-000002"].startswith(f"{data}: episode 2 has 21 rows")
    assert "the episodes metadata says 25 frames" in reasons["#episode-000002"]
    # v3.0: the metadata says the wrist camera's episode 0 ends earlier than its data
    v30 = _copy("v3.0", tmp_path)
    meta = v30 / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    rows = pq.read_table(meta).to_pylist()
    rows[0]["videos/observation.images.wrist/to_timestamp"] = 1.2  # 12 of its 17 frames
    pq.write_table(pq.read_table(meta).from_pylist(rows, schema=pq.read_table(meta).schema), meta)
    video = v30 / "videos" / "observation.images.wrist" / "chunk-000" / "file-000.mp4"
    with pytest.raises(IngestError, match=rf"{video}: camera 'observation.images.wrist' of episode 0 has 12 frames"):
        lerobot.ingest_episode(v30 / "#episode-000000", load_topic_map("lerobot_so100"))


def test_bad_maps_versions_and_hub_ids_are_named(tmp_path, capsys):
    tm = yaml.safe_load((MAP_DIR / "lerobot_so100.yaml").read_text())
    tm["cameras"]["side"] = "observation.images.top"
    bad_map = tmp_path / "bad.yaml"
    bad_map.write_text(yaml.safe_dump(tm))
    with pytest.raises(TopicMapError, match=r"camera side 'observation.images.top' is not a feature of the dataset"):
        ingest(VERSIONS["v3.0"], tmp_path / "a", bad_map)
    tm = yaml.safe_load((MAP_DIR / "lerobot_so100.yaml").read_text()) | {"control_hz": 30}
    bad_map.write_text(yaml.safe_dump(tm))
    with pytest.raises(TopicMapError, match=r"control_hz 30: a LeRobot dataset's control clock is its fps \(10"):
        ingest(VERSIONS["v3.0"], tmp_path / "b", bad_map)
    old = _copy("v3.0", tmp_path)
    info = json.loads((old / "meta" / "info.json").read_text()) | {"codebase_version": "v1.6"}
    (old / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(
        IngestError, match=r"info.json: LeRobot format 'v1.6' is not supported \(supported: v2.1, v3.0\)"
    ):
        ingest(old, tmp_path / "c")
    assert main(["ingest", "lerobot/pusht", "--out", str(tmp_path / "d"), "--topic-map", "lerobot_so100"]) == 2
    err = capsys.readouterr().err
    assert "lerobot/pusht is not a local path; it looks like a Hugging Face Hub dataset id" in err
    assert "huggingface-cli download --repo-type dataset lerobot/pusht --local-dir DIR" in err


def test_a_nan_state_is_masked_on_its_stream_or_skips_and_a_fixed_file_is_redone(tmp_path):
    v21 = _copy("v2.1", tmp_path)
    data = v21 / "data" / "chunk-000" / "episode_000000.parquet"
    good = data.read_bytes()
    table = pq.read_table(data)
    state = table.column("observation.state").to_pylist()
    state[3][1] = float("nan")  # shoulder_lift: a left_joints dim
    k = table.schema.get_field_index("observation.state")
    pq.write_table(table.set_column(k, table.schema.field(k), pa.array(state, table.schema.field(k).type)), data)
    s = ingest(v21, tmp_path / "masked")
    assert s.episodes_written == 3 and s.nonfinite == [
        f"{v21}: episode 0: state 'observation.state': non-finite values at 1 steps: masked"
    ]
    ep = episodes(tmp_path / "masked")[0]
    assert (ep.state_mask[3, JOINTS] == 0).all() and (ep.state_mask[3, GRIPPER] == 1).all()  # only that stream
    assert (ep.state[3, JOINTS] == 0).all() and np.isfinite(ep.state).all() and ep.state_mask[2, JOINTS].all()
    skipped = pipeline.run_ingest([v21], tmp_path / "skip", topic_map="lerobot_so100", nonfinite="skip", progress=False)
    assert skipped.episodes_written == 2 and skipped.files_skipped[0]["reason"].endswith("episode skipped")
    data.write_bytes(good)  # the fix: the rerun ingests that episode again, and only it
    again = pipeline.run_ingest([v21], tmp_path / "skip", topic_map="lerobot_so100", nonfinite="skip", progress=False)
    assert (again.files_read, again.files_redone, again.files_already_done, again.episodes_written) == (1, 1, 2, 1)
