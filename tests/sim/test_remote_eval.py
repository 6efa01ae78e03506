"""`tau0 eval --variants remote`: a closed loop driven over openpi's websocket protocol
reproduces the in-process policy. A `tau0 serve` subprocess serves the tiny Meta-World VAM;
`RemotePolicy` (tau0_jax.serve.client) runs the same episodes as an in-process
`VAMPolicy.from_checkpoint` with the same seed and gets the same actions; the CLI row
matches the `vam` row episode for episode; a refusal names the server's key; a server that is
not there is named."""

from __future__ import annotations

import json
import os
import socket
import sys

import numpy as np
import pytest

pytest.importorskip("metaworld", reason="the `sim` extra (metaworld, mujoco) is not installed")

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "policy"))

from serve_helpers import Server
from sim_helpers import metaworld_vam_run

from tau0_jax.commands import cli
from tau0_jax.configs import RemotePolicyConfig
from tau0_jax.policy import Observation, VAMPolicy
from tau0_jax.serve.client import RemotePolicy, RemotePolicyError
from tau0_jax.sim import metaworld_env as mw
from tau0_jax.sim.rollout import run_episode

CAN_RENDER, RENDER_NOTE = mw.rendering_available()
pytestmark = pytest.mark.skipif(not CAN_RENDER, reason=f"MuJoCo cannot render here: {RENDER_NOTE}")
SEED = 10_000  # tau0 eval's first layout seed, which is also its in-process VAM's noise seed
MAX_STEPS = 24  # 3 decisions of 8 executed steps


@pytest.fixture(scope="module")
def vam(tmp_path_factory):
    return metaworld_vam_run(tmp_path_factory.mktemp("remote"))


@pytest.fixture(scope="module")
def server(vam):
    srv = Server(["--checkpoint", vam, "--port", "0", "--set", f"seed={SEED}", "--set", "record_keys=branch,decision"])
    yield srv
    srv.stop()


def test_remote_episodes_equal_in_process(vam, server):
    local = VAMPolicy.from_checkpoint(vam, seed=SEED)
    remote = RemotePolicy(RemotePolicyConfig(url=f"ws://{server.host}:{server.port}"))
    assert remote.horizon == local.horizon == 16 and remote.served["views"] == ["head", "left_wrist"]
    with mw.MetaWorldSim("reach-v3", max_steps=MAX_STEPS) as sim:
        for seed in (SEED, SEED + 1):  # two episodes: the second starts the server's episode 1
            a = run_episode(sim, local, seed, execute=8)
            b = run_episode(sim, remote, seed, execute=8)
            assert a.actions.shape == b.actions.shape == (MAX_STEPS, 4)
            np.testing.assert_allclose(b.actions, a.actions, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(b.states, a.states, rtol=1e-5, atol=1e-6)
            assert [d["record"]["decision"] for d in b.decisions] == [0, 1, 2]
            assert all(d["record"]["branch"] == "sample" for d in b.decisions)
            assert all(d["record"]["timings"]["server_infer_s"] > 0 for d in b.decisions)
    remote.close()


def test_eval_remote_row_matches_the_vam_row(vam, server, tmp_path, capsys):
    out = tmp_path / "eval"
    url = f"ws://{server.host}:{server.port}"
    argv = ["eval", "--tasks", "reach-v3", "--variants", "vam,remote", "--episodes", "2", "--max-steps"]
    argv += [str(MAX_STEPS), "--vam-checkpoint", vam, "--set", f"remote.url={url}", "--out", str(out)]
    assert cli.main([*argv, "--no-sheets", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert f"eval: remote: {url} serves {vam} (jax;" in printed
    results = json.loads((out / "results.json").read_text())
    rows = results["variants"]
    for a, b in zip(
        rows["vam"]["tasks"]["reach-v3"]["episodes_detail"],
        rows["remote"]["tasks"]["reach-v3"]["episodes_detail"],
        strict=False,
    ):
        assert (a["seed"], a["success"], a["steps"], a["decisions"]) == (
            b["seed"],
            b["success"],
            b["steps"],
            b["decisions"],
        )
    assert rows["remote"]["ttc"]["branches"] == {"sample": 6} and rows["remote"]["mcnemar_vs_vam"] is not None
    assert "server_infer_s" in rows["remote"]["timings"]


def test_refusals_and_a_missing_server_are_named(server, capsys):
    bad = RemotePolicy(RemotePolicyConfig(url=f"ws://{server.host}:{server.port}", cameras=("head=observation/image",)))
    bad.reset("reach the goal")
    images = {v: np.zeros((64, 64, 3), np.uint8) for v in ("head", "left_wrist")}
    with pytest.raises(RemotePolicyError, match=r"request key 'observation/image'.*not used"):
        bad.infer(Observation(images=images, state=np.zeros(4), timestamp=0.0))
    bad.close()
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(RemotePolicyError, match=f"cannot connect to the policy server at ws://127.0.0.1:{port}"):
        RemotePolicy(RemotePolicyConfig(url=f"ws://127.0.0.1:{port}", timeout_s=10))
    argv = ["eval", "--tasks", "reach-v3", "--variants", "random", "--out", "/tmp/x", "--set", "remote.url=ws://a:1"]
    assert cli.main(argv) != 0
    err = capsys.readouterr().err
    assert "--set remote.* (['url=ws://a:1']) configures the remote variant: add it to --variants" in err
