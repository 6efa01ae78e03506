"""Simulation: Meta-World (MuJoCo) tasks as a robot, its baseline policies, simulated
demonstrations written as real robot logs, and closed-loop evaluation of `tau0_jax.policy`
policies.

    metaworld_env   `MetaWorldSim`: one Meta-World task, one MuJoCo renderer for every camera,
                    the `metaworld_sawyer` state/action mapping, goal-visibility checks
    policies        scripted expert, seeded random, perturbed expert; `make_policy` (the factory)
    demos           expert / perturbed rollouts -> ROS 2 MCAP logs + topic map + labels sidecars
    evaluate        receding-horizon closed loop over policy variants -> JSON, Markdown, plot, sheets

Meta-World, MuJoCo and gymnasium are pinned in requirements.lock (`make setup` installs
them; pyproject.toml lists them as the `sim` extra); this package imports them, nothing
outside it does. Rendering is headless: `MUJOCO_GL` defaults to `egl` here
(docs/inference.md, "Simulation").

`EXECUTE` and `HORIZON` are the receding-horizon defaults of `tau0 eval` (EvalConfig) and the
baseline policies: the simulation benchmark's (experiments/eval_metaworld.py: chunks of 16
actions, two latents, 8 of them executed before each replan).
"""

import os

from tau0_jax.configs.commands import EXECUTE, HORIZON

__all__ = ["EXECUTE", "HORIZON"]

# Headless rendering, set before any module of this package imports MuJoCo (it reads
# MUJOCO_GL at its first import): egl works on these CPUs through Mesa's llvmpipe; osmesa
# needs libOSMesa (not installed here); glfw needs a display.
os.environ.setdefault("MUJOCO_GL", "egl")
