"""Headless MuJoCo for every test here: MuJoCo reads MUJOCO_GL when it is first imported
(tau0_jax.sim sets the same default, but a test module may import metaworld first)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
