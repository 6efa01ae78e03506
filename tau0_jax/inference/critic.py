"""A ranking critic: scores a decision's candidate chunks by their expected outcome.

Not a component of the paper. RCS (typicality under VAM) and ACVS's J (a reward head that
*regresses* progress on an imagined future) did not rank a decision's proposals by their
true outcome on the decision bank (within-decision Spearman 0.02 and 0.12; experiments/
README.md, "Which part loses the ranking"). Trained with a **pairwise ranking loss** on the
same decisions, a small scorer of what the policy already sees ranks them at 0.24–0.28,
where the same scorer trained by regression stays at 0.02–0.05: a regression spends itself
on the outcome's level across decisions, which varies 50 times more than within one and says
nothing about which candidate to pick.

The critic is an MLP with one hidden layer, s(x) = w₂ · tanh(W₁ (x − μ)/σ + b₁), on
per-candidate features x (`features`): the robot state (the embodiment's dims), a one-hot of
the task (its instruction), the candidate chunk in model units (the normalised unified
vectors the VAM samples) and its difference from the decision's mean chunk, and, with
`CriticConfig.inputs = "+context"`, the flattened clean context latents. With `inputs =
"imagined"` the features are instead the state, the task and ACVS's imagined future of each
candidate (`imagined_features`): a ranking value head on ACVS's rollouts, the role the
paper gives J, which on the decision bank ranks at 0.38 where J itself ranks at 0.12
(experiments/README.md, "ACVS's imagination, ranked"). For decision d with
outcomes v_d, the loss is

    L = Σ_d Σ_{i,j: v_di > v_dj} (v_di − v_dj) · softplus(s_dj − s_di) / Σ (v_di − v_dj)  +  λ ‖W‖²

(a logistic loss on every ordered pair, weighted by the outcome difference), full batch with
Adam, early-stopped on held-out decisions' mean Spearman. `CriticConfig.seeds` fits form an
ensemble whose scores are standardised per decision and averaged.

A fitted critic is a directory (`Critic.save` / `Critic.load`): `critic.json` (the config,
the instructions it knows in task order, the state and action dims, the fit's statistics)
and `critic.npz` (each member's μ, σ, W₁, b₁, w₂).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from tau0_jax.base.stats import spearman
from tau0_jax.configs import CriticConfig, from_dict, to_dict

__all__ = ["Critic", "CriticError", "features", "fit_critic", "imagined_features", "mean_spearman", "pairwise_fit"]

CONFIG_FILE, ARRAYS_FILE = "critic.json", "critic.npz"
MEMBER_KEYS = ("mu", "sd", "w1", "b1", "w2")


class CriticError(ValueError):
    """A critic directory that cannot be read, or inputs it was not fitted for."""


def features(
    state: np.ndarray,
    task: np.ndarray,
    candidates: np.ndarray,
    context_latents: np.ndarray | None,
    *,
    state_dims: np.ndarray,
    action_dims: np.ndarray,
    num_tasks: int,
) -> np.ndarray:
    """Per-candidate features [D, N, F] of D decisions: state [D, 37], task [D] (indices),
    candidates [D, N, H, 37] (model units), context_latents [D, ...] or None."""
    d, n = candidates.shape[:2]
    chunk = candidates[:, :, :, action_dims].reshape(d, n, -1)
    shared = [state[:, state_dims], np.eye(num_tasks)[task]]
    if context_latents is not None:
        shared.append(context_latents.reshape(d, -1))
    shared_f = np.concatenate(shared, 1)[:, None].repeat(n, 1)
    return np.concatenate([shared_f, chunk, chunk - chunk.mean(1, keepdims=True)], 2).astype(np.float32)


def imagined_features(
    state: np.ndarray, task: np.ndarray, rollouts: np.ndarray, *, state_dims: np.ndarray, num_tasks: int
) -> np.ndarray:
    """Per-candidate features [D, N, F] of ACVS's imagination: state [D, 37], task [D], and each
    candidate's imagined future rollouts [D, N, H_v, h, V·w, z] (ACVS's rollout latents,
    `ttc.rollout_values`) flattened, with its difference from the decision's mean rollout.
    No chunk: what the candidate does reaches the critic only through what ACVS imagines."""
    d, n = rollouts.shape[:2]
    f = np.asarray(rollouts, np.float32).reshape(d, n, -1)
    shared = np.concatenate([state[:, state_dims], np.eye(num_tasks)[task]], 1)[:, None].repeat(n, 1)
    return np.concatenate([shared, f, f - f.mean(1, keepdims=True)], 2).astype(np.float32)


def mean_spearman(scores: np.ndarray, value: np.ndarray) -> float:
    """Mean within-decision Spearman of scores [D, N] against value [D, N] over the decisions
    whose values differ (a constant score counts 0)."""
    rho = [spearman(s, v) for s, v in zip(scores, value, strict=True) if np.ptp(v) > 0]
    rho = [0.0 if np.isnan(r) else r for r in rho]
    return float(np.mean(rho)) if rho else 0.0


def member_scores(member: dict[str, np.ndarray], x: np.ndarray) -> np.ndarray:
    """One fitted MLP's scores of features x [..., F] -> [...]."""
    return np.tanh(((x - member["mu"]) / member["sd"]) @ member["w1"] + member["b1"]) @ member["w2"]


def pairwise_fit(
    cfg: CriticConfig, x: np.ndarray, value: np.ndarray, train: np.ndarray, val: np.ndarray, seed: int
) -> tuple[dict[str, np.ndarray], int, float]:
    """One member: (its arrays, the step kept, its early-stopping Spearman). x [D, N, F], value
    [D, N]; `train` / `val` index decisions. With `cfg.loss = "regression"` the same MLP
    fits the outcome standardised over the training decisions (the comparison of the docstring)."""
    # JAX and optax load only when a critic is fitted (scoring one is numpy)
    import jax
    import jax.numpy as jnp
    import optax

    flat = x[train].reshape(-1, x.shape[-1])
    mu, sd = flat.mean(0), flat.std(0) + 1e-6
    xs, vt = jnp.asarray((x - mu) / sd), jnp.asarray(value, jnp.float32)
    k1, k2 = jax.random.split(jax.random.key(seed))
    f, h = x.shape[-1], cfg.hidden
    params = {
        "w1": jax.random.normal(k1, (f, h)) / np.sqrt(f),
        "b1": jnp.zeros(h),
        "w2": jax.random.normal(k2, (h,)) / np.sqrt(h),
    }
    idx = jnp.asarray(train)
    v_train = value[train]
    level, spread = float(v_train.mean()), float(v_train.std() + 1e-9)

    def score(p, xb):
        return jnp.tanh(xb @ p["w1"] + p["b1"]) @ p["w2"]

    def objective(p, x_train, v):  # the data are arguments, not constants XLA would fold
        s = score(p, x_train)
        if cfg.loss == "pairwise":
            ds = s[:, :, None] - s[:, None, :]
            dv = v[:, :, None] - v[:, None, :]
            w = jnp.abs(dv) * (dv > 0)
            data = jnp.sum(w * jax.nn.softplus(-ds)) / jnp.maximum(jnp.sum(w), 1e-9)
        else:
            data = jnp.mean((s - (v - level) / spread) ** 2)
        return data + cfg.weight_decay * (jnp.sum(p["w1"] ** 2) + jnp.sum(p["w2"] ** 2))

    opt = optax.adam(cfg.lr)

    @jax.jit
    def step(p, state, x_train, v):
        updates, state = opt.update(jax.grad(objective)(p, x_train, v), state)
        return optax.apply_updates(p, updates), state

    state = opt.init(params)
    best, best_rho, best_step = params, -np.inf, 0
    x_train, v_t = xs[idx], vt[idx]
    for t in range(1, cfg.steps + 1):
        params, state = step(params, state, x_train, v_t)
        if t % cfg.eval_every == 0 or t == cfg.steps:
            rho = mean_spearman(np.asarray(score(params, xs[val])), value[val])
            if rho > best_rho:
                best, best_rho, best_step = params, rho, t
    member = {k: np.asarray(a, np.float32) for k, a in best.items()} | {"mu": mu, "sd": sd}
    return member, best_step, float(best_rho)


@dataclasses.dataclass
class Critic:
    """A fitted ensemble; `scores(...)` ranks one decision's candidates."""

    cfg: CriticConfig
    instructions: tuple[str, ...]  # task order of the one-hot
    state_dims: np.ndarray
    action_dims: np.ndarray
    members: list[dict[str, np.ndarray]]
    fit_info: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def needs_rollouts(self) -> bool:
        """The critic reads ACVS's imagined futures (`CriticConfig.inputs = "imagined"`)."""
        return self.cfg.inputs == "imagined"

    def features(self, state, task, candidates, context_latents, rollouts=None) -> np.ndarray:
        if self.needs_rollouts:
            if rollouts is None:
                raise CriticError("this critic ranks ACVS's imagined futures: pass the candidates' rollouts")
            return imagined_features(
                state, task, rollouts, state_dims=self.state_dims, num_tasks=len(self.instructions)
            )
        return features(
            state,
            task,
            candidates,
            context_latents if self.cfg.inputs == "+context" else None,
            state_dims=self.state_dims,
            action_dims=self.action_dims,
            num_tasks=len(self.instructions),
        )

    def ensemble_scores(self, x: np.ndarray) -> np.ndarray:
        """Scores [D, N] of features [D, N, F]: each member's standardised per decision, averaged."""
        out = []
        for m in self.members:
            s = member_scores(m, x)
            out.append((s - s.mean(-1, keepdims=True)) / (s.std(-1, keepdims=True) + 1e-9))
        return np.mean(out, 0)

    def scores(self, instruction: str, state, context_latents, candidates, rollouts=None) -> np.ndarray:
        """[N] scores of one decision: state [37], context_latents [n_context, h, w, z],
        candidates [N, H, 37] in model units, rollouts [N, H_v, h, V·w, z] (ACVS's imagined
        futures of the candidates; only for a critic that `needs_rollouts`); higher is better."""
        if instruction not in self.instructions:
            raise CriticError(f"the critic was fitted on instructions {list(self.instructions)}, not {instruction!r}")
        x = self.features(
            np.asarray(state)[None],
            np.array([self.instructions.index(instruction)]),
            np.asarray(candidates)[None],
            np.asarray(context_latents)[None],
            None if rollouts is None else np.asarray(rollouts)[None],
        )
        if x.shape[-1] != self.members[0]["mu"].shape[0]:
            raise CriticError(
                f"features of {x.shape[-1]} values where the critic was fitted on {self.members[0]['mu'].shape[0]}"
            )
        return self.ensemble_scores(x)[0]

    def save(self, directory: str | Path) -> Path:
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        arrays = {f"{k}_{i}": m[k] for i, m in enumerate(self.members) for k in MEMBER_KEYS}
        arrays |= {"state_dims": self.state_dims, "action_dims": self.action_dims}
        with open(d / ARRAYS_FILE, "wb") as f:
            np.savez(f, **arrays)  # pyright: ignore[reportArgumentType]  # reads **arrays as allow_pickle
        meta = {
            "kind": "tau0-critic",
            "config": to_dict(self.cfg),
            "instructions": list(self.instructions),
            "members": len(self.members),
            "fit": self.fit_info,
        }
        (d / CONFIG_FILE).write_text(json.dumps(meta, indent=1))
        return d

    @classmethod
    def load(cls, directory: str | Path) -> Critic:
        d = Path(directory)
        for f in (CONFIG_FILE, ARRAYS_FILE):
            if not (d / f).is_file():
                raise CriticError(f"{d / f}: missing (a critic directory holds {CONFIG_FILE} and {ARRAYS_FILE})")
        meta = json.loads((d / CONFIG_FILE).read_text())
        if meta.get("kind") != "tau0-critic":
            raise CriticError(f"{d / CONFIG_FILE}: not a critic (kind {meta.get('kind')!r})")
        z = np.load(d / ARRAYS_FILE)
        try:
            members = [{k: z[f"{k}_{i}"] for k in MEMBER_KEYS} for i in range(int(meta["members"]))]
        except KeyError as e:
            raise CriticError(f"{d / ARRAYS_FILE}: missing array {e}") from e
        cfg = from_dict(meta["config"])
        assert isinstance(cfg, CriticConfig)
        return cls(cfg, tuple(meta["instructions"]), z["state_dims"], z["action_dims"], members, meta.get("fit", {}))


def fit_critic(
    cfg: CriticConfig,
    *,
    state: np.ndarray,
    task: np.ndarray,
    candidates: np.ndarray,
    context_latents: np.ndarray,
    state_mask: np.ndarray,
    action_mask: np.ndarray,
    value: np.ndarray,
    instructions: tuple[str, ...],
    train: np.ndarray,
    val: np.ndarray,
    rollouts: np.ndarray | None = None,
) -> Critic:
    """Fit `cfg.seeds` members on decisions `train`, each early-stopped on `val` (module
    docstring). state [D, 37], task [D] (indices into `instructions`), candidates [D, N, H, 37],
    context_latents [D, ...], state_mask [D, 37], action_mask [D, H, 37], value [D, N];
    rollouts [D, N, H_v, h, V·w, z] for `inputs = "imagined"`."""
    if len(instructions) <= int(task.max()):
        raise CriticError(f"task index {int(task.max())} has no instruction (instructions: {list(instructions)})")
    if len(train) == 0 or len(val) == 0:
        raise CriticError(f"a critic needs training and early-stopping decisions (got {len(train)} and {len(val)})")
    state_dims = np.nonzero(state_mask.max(0) > 0)[0]
    action_dims = np.nonzero(action_mask.max((0, 1)) > 0)[0]
    critic = Critic(cfg, tuple(instructions), state_dims, action_dims, [])
    x = critic.features(state, task, candidates, context_latents, rollouts)
    steps, rhos = [], []
    for seed in range(cfg.seeds):
        member, step, rho = pairwise_fit(cfg, x, value, train, val, seed)
        critic.members.append(member)
        steps.append(step)
        rhos.append(rho)
    critic.fit_info = {
        "train_decisions": len(train),
        "early_stopping_decisions": len(val),
        "early_stop_steps": steps,
        "early_stopping_spearman": rhos,
        "ensemble_early_stopping_spearman": mean_spearman(critic.ensemble_scores(x[val]), value[val]),
    }
    return critic
