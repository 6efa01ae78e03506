"""An embodiment the schema does not list, declared only in a topic map (its slots, delta
actions, units, an affine gripper map), goes through the real commands: MCAP logs ->
`python -m data_pipeline ingest` -> `build` -> `tau0 train` -> `tau0 score`, without a line
of the package changed. Its table (stable id) is in the episodes, the shard index and the
checkpoint; labels give segment bounds in control steps."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from data_pipeline import mcap_write, synthetic
from data_pipeline.topic_maps import load_topic_map
from tau0_jax.base import schema

REPO = Path(__file__).resolve().parents[1]
NAME = "lab_arm"
DECLARATION = {
    "name": NAME,
    "slots": {"left_ee_pos": 2, "left_gripper": 1},
    "action_kind": "delta",
    "units": {"left_ee_pos": "m", "left_gripper": "opening in [0, 1]"},
    "description": "a lab's single arm: planar hand position and a gripper driven by an effort in [-1, 1]",
}


def topic_map_yaml(path: Path) -> Path:
    """synthetic_ros2.yaml's topics, but the embodiment is declared here and the gripper
    streams carry an effort in [-1, 1] (scale 0.5, offset 0.5 -> an opening in [0, 1])."""
    tm = yaml.safe_load((REPO / "data_pipeline" / "topic_maps" / "synthetic_ros2.yaml").read_text())
    tm["embodiment"] = DECLARATION
    for kind in ("state", "actions"):
        for s in tm[kind]:
            if s["slot"] == "left_gripper":
                s.update(scale=0.5, offset=0.5)
    path.write_text(yaml.safe_dump(tm, sort_keys=False))
    return path


def run(args, **kw):
    env = dict(os.environ, JAX_PLATFORMS="cpu")  # conftest's XLA_FLAGS: 2 devices, -O0
    p = subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=900, check=False, **kw)
    assert p.returncode == 0, f"{args}\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
    return p.stdout


@pytest.mark.slow  # four subprocesses (ingest, build, train, score): ~2 min on CPU
def test_a_topic_map_declared_embodiment_ingests_trains_and_scores(tmp_path):
    assert NAME not in schema.EMBODIMENTS
    tm_path = topic_map_yaml(tmp_path / "lab_arm.yaml")
    tm = load_topic_map(tm_path)  # registers the declaration in this process (the writer needs it)
    logs = tmp_path / "logs"
    logs.mkdir()
    for i in range(3):
        ep = synthetic.robot_episode(i, fail=i == 2)
        ep.embodiment = NAME
        path = mcap_write.episode_to_mcap(ep, logs / f"lab{i}.mcap", tm)
        if i == 0:  # a labels sidecar with segment bounds in control steps
            doc = {
                "instruction": ep.instruction,
                "outcome": ep.outcome,
                "segments": [
                    {"name": s.name, "start_step": s.start, "end_step": s.end, "progress": s.progress, "success": True}
                    for s in ep.segments
                ],
            }
            path.with_suffix("").with_suffix(".labels.json").write_text(json.dumps(doc))
            steps_segments = [(s.start, s.end) for s in ep.segments]
    episodes, shards = tmp_path / "episodes", tmp_path / "shards"
    py = sys.executable
    run([py, "-m", "data_pipeline", "ingest", str(logs), "--topic-map", str(tm_path), "--out", str(episodes)])
    run([py, "-m", "data_pipeline", "build", str(episodes), "--out", str(shards), "--encoder", "pixel-pool"])

    index = json.loads((shards / "index.json").read_text())
    entry = index["embodiments"][NAME]
    assert entry["id"] >= schema.DECLARED_ID_BASE and entry["slots"] == DECLARATION["slots"]
    assert entry["action_kind"] == "delta" and entry["units"]["left_ee_pos"] == "m"
    stats = json.loads((shards / "stats.json").read_text())["embodiments"][NAME]
    gripper = schema.slot_slice("left_gripper")
    assert 0.0 <= stats["state"]["q01"][gripper.start] and stats["state"]["q99"][gripper.start] <= 1.0  # affine map
    from data_pipeline.shards import ShardSet

    ss = ShardSet.open(shards)
    lab0 = next(r for r in ss.episodes if r.episode_id.startswith("lab0"))
    assert [(s.start, s.end) for s in ss.read_episode(lab0, latent_range=(0, 0)).segments] == steps_segments

    run_dir = tmp_path / "run"
    cfg = str(REPO / "experiments" / "vam_tiny_demo.py")
    run(
        [py, "-m", "tau0_jax.commands.cli", "train", "--config", cfg, "--set", f"data.shard_dirs={shards}"]
        + ["--set", f"train.run_dir={run_dir}", "--set", "train.steps=2", "--set", "train.checkpoint_every=2"]
        + ["--set", "train.progress_bar=false", "--set", "data.num_workers=0"]
    )
    from tau0_jax.inference import score
    from tau0_jax.models import sharding
    from tau0_jax.policy.spec import read_checkpoint_items
    from tau0_jax.train.experiment import load_experiment

    _, _, recorded = read_checkpoint_items(run_dir)  # the checkpoint carries the table too
    assert recorded["embodiments"][NAME] == entry

    mesh = sharding.make_mesh(sharding.MeshConfig(data=-1, fsdp=1, tensor=1))
    _, vam_cfg, vam_params = score.load_model(str(run_dir), mesh)
    data = load_experiment(cfg, [f"data.shard_dirs={shards}", "data.num_workers=0"]).data
    contexts = score.build_input_from_shards(
        tmp_path / "contexts.array_record", data, vam_cfg=vam_cfg, vam_params=vam_params, num_contexts=2
    )
    out = tmp_path / "scores.parquet"
    run(
        [py, "-m", "tau0_jax.commands.cli", "score", "--checkpoint", str(run_dir), "--input", str(contexts)]
        + ["--output", str(out), "--no-progress"]
    )
    table = pq.read_table(out).to_pydict()
    assert len(table["rcs_score"]) == 2 * 5 and np.all(np.isfinite(table["rcs_score"]))
