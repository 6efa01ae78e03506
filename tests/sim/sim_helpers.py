"""Shared pieces of the simulator tests: a tiny VAM run "trained" on Meta-World shards."""

from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "policy"))

from policy_helpers import write_run

from data_pipeline import encode, labels, pipeline, shards
from data_pipeline import text as text_lib
from tau0_jax.sim import metaworld_env as mw
from tau0_jax.sim.demos import episode_of
from tau0_jax.sim.policies import ScriptedExpert
from tau0_jax.sim.rollout import run_episode


def metaworld_vam_run(root: Path) -> str:
    """A random-init tiny VAM "trained" on two successful expert reach-v3 episodes (layouts 2
    and 5 succeed at steps 41 and 45; pixel-pool latents, hash text): Meta-World's clock, 2
    control steps per frame, H_a = 16. Needs MuJoCo rendering."""
    eps = []
    with mw.MetaWorldSim("reach-v3", max_steps=56) as sim:
        for seed in (2, 5):
            rec = run_episode(
                sim, ScriptedExpert(horizon=1), seed, stop=lambda t, s: False, video_views=("head", "left_wrist")
            )
            eps.append(labels.label_episode(episode_of(rec, sim, f"metaworld-reach-expert-s{seed:05d}")))
    assert [ep.source for ep in eps] == ["robot", "robot"]  # action-supervised: what a VAM trains on
    directory = root / "shards"
    directory.mkdir()
    shards.check_build_record(directory, pipeline.build_record("pixel-pool:8", "hash", None))
    encode.encode_episodes(eps, encode.PixelPoolEncoder(8))
    shards.write_shard_set(directory, eps, text_lib.TextCache(text_lib.HashTextEncoder(dim=24)).assign(eps))
    return write_run("vam", directory, str(root / "vam"), seed=0, control_steps_per_frame=2.0)[0]
