"""The ranking critic (tau0_jax.inference.critic) on a synthetic bank whose outcomes hide a
within-decision ranking under a large per-decision level: the pairwise loss ranks held-out
decisions, the regression on the same inputs does not; a saved critic scores as it did;
bad directories and unknown instructions are named."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tau0_jax.configs import CriticConfig
from tau0_jax.inference.critic import Critic, CriticError, fit_critic, mean_spearman

D, N, H, DIM = 240, 4, 4, 37
STATE_DIMS, ACTION_DIMS = [0, 1], [5, 6]
INSTRUCTIONS = ("reach the goal", "push the puck")


def synthetic_bank(seed: int = 0) -> dict[str, np.ndarray]:
    """Outcome = level_d (std 5) − |chunk mean − target(state, task)| (std ≈ 0.5): only the
    within-decision part says which candidate to run."""
    rng = np.random.default_rng(seed)
    state = np.zeros((D, DIM), np.float32)
    state[:, STATE_DIMS] = rng.normal(size=(D, 2))
    task = rng.integers(0, 2, D)
    candidates = np.zeros((D, N, H, DIM), np.float32)
    candidates[..., ACTION_DIMS] = rng.normal(size=(D, N, H, 2))
    target = np.where(task == 0, state[:, 0], -state[:, 1])
    miss = np.abs(candidates[..., ACTION_DIMS[0]].mean(-1) - target[:, None])
    value = (5.0 * rng.normal(size=(D, 1)) - miss).astype(np.float32)
    state_mask = np.zeros((D, DIM), np.float32)
    state_mask[:, STATE_DIMS] = 1
    action_mask = np.zeros((D, H, DIM), np.float32)
    action_mask[..., ACTION_DIMS] = 1
    return {
        "state": state,
        "task": task,
        "candidates": candidates,
        "context_latents": rng.normal(size=(D, 1, 2, 2, 3)).astype(np.float32),
        "state_mask": state_mask,
        "action_mask": action_mask,
        "value": value,
    }


@pytest.fixture(scope="module")
def bank():
    return synthetic_bank()


def fit(bank, **cfg) -> tuple[Critic, float]:
    train, val, held = np.arange(0, 160), np.arange(160, 200), np.arange(200, D)
    c = fit_critic(
        CriticConfig(hidden=16, steps=300, eval_every=25, seeds=2, **cfg),
        **{k: v for k, v in bank.items() if k != "value"},
        value=bank["value"],
        instructions=INSTRUCTIONS,
        train=train,
        val=val,
    )
    x = c.features(bank["state"], bank["task"], bank["candidates"], bank["context_latents"])
    return c, mean_spearman(c.ensemble_scores(x[held]), bank["value"][held])


def test_the_pairwise_critic_ranks_where_regression_does_not(bank):
    critic, rho = fit(bank)
    _, rho_regression = fit(bank, loss="regression")
    assert rho > 0.5, rho
    assert rho > rho_regression + 0.3, (rho, rho_regression)
    assert len(critic.members) == 2 and critic.fit_info["train_decisions"] == 160
    assert list(critic.state_dims) == STATE_DIMS and list(critic.action_dims) == ACTION_DIMS


def test_save_load_scores_and_named_errors(bank, tmp_path):
    critic, _ = fit(bank, inputs="+context")
    d = critic.save(tmp_path / "critic")
    loaded = Critic.load(d)
    assert loaded.cfg == critic.cfg and loaded.instructions == INSTRUCTIONS
    i = 201
    args = (bank["state"][i], bank["context_latents"][i], bank["candidates"][i])
    np.testing.assert_allclose(
        loaded.scores(INSTRUCTIONS[int(bank["task"][i])], *args),
        critic.scores(INSTRUCTIONS[int(bank["task"][i])], *args),
        rtol=1e-6,
        atol=1e-6,
    )
    with pytest.raises(CriticError, match=r"fitted on instructions \['reach the goal', 'push the puck'\], not 'open'"):
        loaded.scores("open", *args)
    with pytest.raises(CriticError, match="features of 26 values where the critic was fitted on 32"):
        loaded.scores(INSTRUCTIONS[0], bank["state"][i], bank["context_latents"][i][:, :1], bank["candidates"][i])
    (d / "critic.npz").unlink()
    with pytest.raises(
        CriticError, match=r"critic.npz: missing \(a critic directory holds critic.json and critic.npz\)"
    ):
        Critic.load(d)
    meta = json.loads((d / "critic.json").read_text()) | {"kind": "something else"}
    (d / "critic.json").write_text(json.dumps(meta))
    with pytest.raises(CriticError):
        Critic.load(d)
