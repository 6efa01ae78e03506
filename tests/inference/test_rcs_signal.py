"""Signal, not just shape: after a few hundred steps of the tiny VAM on the synthetic demo
data (trained by tau0_jax.train), RCS ranks the logged chunk above the same chunk with
strong noise added in >= 90% of held-out contexts."""

import dataclasses

import numpy as np
import pytest

from data_pipeline import synthetic
from tau0_jax.configs import VAMConfig, WindowGeometry
from tau0_jax.inference import checkpoints, score, score_output, score_shards
from tau0_jax.models import sharding
from tau0_jax.train.experiment import load_experiment
from tau0_jax.train.loop import train

STEPS = 300
HELD_OUT = 24


@pytest.mark.slow
def test_rcs_prefers_the_logged_chunk_on_held_out_contexts(tmp_path):
    synthetic.tiny_shard_set(tmp_path / "train", n_robot=8, n_failure=0, n_umi=0, n_ego=0, seed=0)
    synthetic.tiny_shard_set(tmp_path / "held_out", n_robot=3, n_failure=0, n_umi=0, n_ego=0, seed=500)
    exp = load_experiment(
        "experiments/vam_tiny.py",
        [
            "data_source=loader",
            f"train.steps={STEPS}",
            f"train.run_dir={tmp_path / 'run'}",
            f"train.checkpoint_every={STEPS}",
            "train.tensorboard=false",
            "train.progress_bar=false",
            "train.log_every=100",
            "model.action.horizon=12",
        ],
    )
    assert isinstance(exp.model, VAMConfig) and exp.data is not None
    # the demo data's clocks: 30 Hz control, 20 fps video -> 6 steps per latent, H_a = 2 x 6
    geometry = WindowGeometry(
        memory_frames=exp.model.n_context - 1,
        future_frames=exp.model.future_frames,
        action_horizon=12,
        control_steps_per_frame=1.5,
    )
    data = dataclasses.replace(
        exp.data, shard_dirs=(str(tmp_path / "train"),), weights=(1.0, 0.0, 0.0, 0.0), geometry=geometry
    )
    exp = dataclasses.replace(exp, data=data)
    summary = train(exp)
    assert summary["step"] == STEPS and np.isfinite(summary["metrics"]["loss"])

    mesh = sharding.make_mesh(sharding.MeshConfig(data=-1, fsdp=1, tensor=1))
    kind, vam_cfg, params = checkpoints.load_model(tmp_path / "run", mesh)
    assert kind == "vam"
    loader_cfg = dataclasses.replace(data, shard_dirs=(str(tmp_path / "held_out"),))
    path = score_shards.build_input_from_shards(
        tmp_path / "held_out.npz",
        loader_cfg,
        vam_cfg=vam_cfg,
        vam_params=params,
        num_contexts=HELD_OUT,
        num_sampled=0,
        num_perturbed=1,
        perturb_scale=1.0,
    )
    score.score(
        path,
        tmp_path / "scores.parquet",
        vam_cfg=vam_cfg,
        vam_params=params,
        spec=score.ScoreSpec(rcs_times=8, part_size=HELD_OUT),
        batch_size=HELD_OUT,
        mesh=mesh,
    )
    table = score_output.read_table(tmp_path / "scores.parquet").to_pydict()
    s = np.asarray(table["rcs_score"]).reshape(HELD_OUT, 2)  # [logged, perturbed] per context
    assert table["candidate_kind"][:2] == ["logged", "perturbed"]
    wins = np.mean(s[:, 0] > s[:, 1])
    print(f"logged chunk ranked above its perturbed copy in {wins:.0%} of {HELD_OUT} held-out contexts")
    assert wins >= 0.9
