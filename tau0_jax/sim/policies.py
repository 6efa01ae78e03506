"""Baseline policies for the simulator, speaking `tau0_jax.policy.api`, and `make_policy`,
the one factory `tau0 eval` builds its variants with.

| name | policy | images | notes |
|---|---|---|---|
| `expert` | `ScriptedExpert`: the task's scripted policy (`metaworld.policies`) | no | privileged; replans every step |
| `random` | `RandomPolicy`: uniform Meta-World actions in [-1, 1]^4, seeded | no | |
| `perturbed` | `PerturbedExpert`: the expert, perturbed from an early step | no | failures; replans every step |
| `vam` | `VAMPolicy`: plain action-only sampling (N = 1) | yes | `vam_checkpoint` |
| `vam-rcs` | best of N by RCS | yes | `ttc.num_candidates` |
| `vam-rcs-acvs-lar` | RCS; below γ ACVS + LAR | yes | `acvs_checkpoint`, `heldout_shards`, `gamma_quantile` |
| `vam-oracle` | `OracleChoice`: the best of N proposals by true outcome | yes | `oracle` (sim.oracle); privileged |
| `vam-critic-select` | a ranking critic's pick of N | yes | `critic_checkpoint` (+ `acvs_checkpoint`: imagined) |

The names in the last column are fields of `EvalConfig` (tau0_jax.configs), which
`make_policy` builds a variant from.

"Privileged state": the expert reads the simulator's full observation (object and goal
positions), not the `Observation` it is handed.

Chunks: a policy returns H actions (`horizon`) in the robot's action space (`metaworld_sawyer`:
hand delta [m] + gripper opening command, tau0_jax.sim.metaworld_env). The scripted expert is
a per-step feedback law; for a chunk it looks ahead kinematically: action j is the expert's
action at the observation with the hand moved by actions 0..j-1 (objects assumed still), so
with replanning every step it is exactly Meta-World's expert. The privileged policies
(expert, perturbed) therefore set `execute = 1`: the evaluation loop replans them every
step whatever it executes of the other policies' chunks. Executing more of a look-ahead
chunk breaks tasks where the hand moves an object it then follows (door-open-v3: 0/10 at
execute 4 of 8, 10/10 replanning every step).

Privileged policies have `attach(sim)`: the closed loop calls it after each `sim.reset(seed)`
and before `policy.reset(instruction)`.

Perturbations (`PerturbedExpert(kind=...)`), each from an onset step drawn per episode in
[0, `max_onset`):
- `offset`: the expert sees its hand shifted by a fixed offset of 8-12 cm (horizontal,
  pointing away from the robot within ±70°), so it drives the real hand to a point that far
  short of every target;
- `noise`: temporally correlated Gaussian noise (Ornstein-Uhlenbeck, σ = `noise_sigma` in
  Meta-World action units) added to every action;
- `early_release`: once the expert has closed the gripper for 3 steps it is forced open
  for the rest of the episode (tasks whose expert never closes it get `offset` instead,
  from step `max_onset`, noted in the record);
- `mix` (default): episode seed s gets offset / noise / early_release for s mod 3 = 0 / 1 / 2.
A perturbation does not guarantee a failure (a late or small one is often recovered from):
the outcome is always the simulator's info["success"].
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from typing import Any

import numpy as np
from metaworld.policies import ENV_POLICY_MAP

from tau0_jax.configs import EvalConfig, GuidanceConfig, TTCConfig, apply_overrides
from tau0_jax.inference.critic import Critic
from tau0_jax.policy.api import ActionChunk, Observation
from tau0_jax.sim import HORIZON
from tau0_jax.sim.metaworld_env import ACTION_SCALE, MetaWorldSim, env_to_robot_action

__all__ = [
    "BASELINES",
    "PERTURBATIONS",
    "VAM_VARIANTS",
    "VARIANT_TTC",
    "OracleChoice",
    "PerturbedExpert",
    "RandomPolicy",
    "ScriptedExpert",
    "calibrates_gamma",
    "guidance_of",
    "make_policy",
    "policy_seed",
    "variant_ttc",
]

PERTURBATIONS = ("offset", "noise", "early_release")


def scripted_policy(task: str) -> Any:
    """A fresh instance of Meta-World's scripted expert for `task` (ValueError naming it if none)."""
    if task not in ENV_POLICY_MAP:
        raise ValueError(f"Meta-World has no scripted policy for {task!r}")
    return ENV_POLICY_MAP[task]()


class RandomPolicy:
    """Uniform random Meta-World actions (seeded once: a fixed episode order repeats exactly)."""

    needs_images = False

    def __init__(self, horizon: int = HORIZON, seed: int = 0):
        self.horizon = int(horizon)
        self.rng = np.random.default_rng(seed)

    def reset(self, instruction: str) -> None:
        pass

    def infer(self, obs: Observation) -> ActionChunk:
        t0 = time.perf_counter()
        env_actions = self.rng.uniform(-1.0, 1.0, size=(self.horizon, 4))
        return ActionChunk(env_to_robot_action(env_actions), {"timings": {"infer_s": time.perf_counter() - t0}})


class ScriptedExpert:
    """Meta-World's scripted expert of the attached simulator's task (privileged state)."""

    needs_images = False
    execute = 1  # replanned every step: the chunk's look-ahead holds the objects still (module docstring)

    def __init__(self, horizon: int = HORIZON):
        self.horizon = int(horizon)
        self.sim: MetaWorldSim | None = None
        self._expert: Any = None
        self._chunk: tuple[int, list[Any]] | None = None  # (first step, perturbation state before each action)
        self._state: Any = None

    def attach(self, sim: MetaWorldSim) -> None:
        self.sim, self._expert = sim, scripted_policy(sim.task)

    def reset(self, instruction: str) -> None:
        if self.sim is None or self.sim.last is None:
            raise RuntimeError(f"{type(self).__name__} is privileged: attach(sim) after sim.reset(seed), then reset()")
        self._chunk, self._state = None, None

    def _expert_action(self, o: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():  # "Constant(s) may be too high": the gains saturate by design
            warnings.simplefilter("ignore", UserWarning)
            a = self._expert.get_action(o)
        return np.clip(np.asarray(a, np.float64), -1.0, 1.0)

    def _perturb(self, raw: np.ndarray, o: np.ndarray, t: int, state: Any) -> tuple[np.ndarray, Any]:
        """The action to send at step t and the perturbation state after it (none here)."""
        return raw, state

    def infer(self, obs: Observation) -> ActionChunk:
        t0 = time.perf_counter()
        if self.sim is None or self.sim.last is None:
            raise RuntimeError(f"{type(self).__name__}: attach(sim) and sim.reset(seed) first")
        now = self.sim.last.t
        if self._chunk is not None:  # the actions of the last chunk that were executed move the state on
            first, states = self._chunk
            self._state = states[min(max(now - first, 0), len(states) - 1)]
        o, state, states, out = self.sim.last.obs.copy(), self._state, [self._state], []
        for j in range(self.horizon):  # kinematic look-ahead (module docstring)
            a, state = self._perturb(self._expert_action(o), o, now + j, state)
            out.append(a)
            states.append(state)
            o = o.copy()
            o[0:3] = o[0:3] + a[:3] * ACTION_SCALE
        self._chunk = (now, states)
        return ActionChunk(env_to_robot_action(np.stack(out)), self._record(time.perf_counter() - t0))

    def _record(self, seconds: float) -> dict[str, Any]:
        return {"timings": {"infer_s": seconds}}


class PerturbedExpert(ScriptedExpert):
    """The scripted expert with one perturbation per episode (module docstring)."""

    def __init__(
        self,
        horizon: int = HORIZON,
        kind: str = "mix",
        seed: int = 0,
        max_onset: int = 20,
        noise_sigma: float = 1.0,
    ):
        super().__init__(horizon)
        if kind not in (*PERTURBATIONS, "mix"):
            raise ValueError(f"perturbation {kind!r} not in {(*PERTURBATIONS, 'mix')}")
        self.kind, self.seed, self.max_onset, self.noise_sigma = kind, int(seed), int(max_onset), float(noise_sigma)

    def reset(self, instruction: str) -> None:
        super().reset(instruction)
        assert self.sim is not None
        ep_seed = int(self.sim.seed or 0)
        rng = np.random.default_rng([self.seed, ep_seed])
        self.applied = PERTURBATIONS[ep_seed % 3] if self.kind == "mix" else self.kind
        self.onset = int(rng.integers(0, max(self.max_onset, 1)))
        # the hand is driven to (target - offset): +y keeps it short of the target (towards the
        # robot), so its path never sweeps through the target and it never ends out of reach
        angle = rng.uniform(np.deg2rad(20), np.deg2rad(160))
        self.offset = rng.uniform(0.08, 0.12) * np.array([np.cos(angle), np.sin(angle), 0.0])
        self.offset[2] = rng.uniform(-0.01, 0.01)
        n = self.sim.max_steps + self.horizon
        eps = rng.normal(0.0, self.noise_sigma * 0.6, (n, 4))  # OU: stationary std = sigma
        self.noise = np.zeros((n, 4))
        for t in range(1, n):
            self.noise[t] = 0.8 * self.noise[t - 1] + eps[t]
        # early-release state: (consecutive closed steps, released, ever closed)
        self._state = (0, False, False)

    def _perturb(self, raw, o, t, state):
        closed_run, released, ever_closed = state
        ever_closed = ever_closed or raw[3] > 0
        if t < self.onset:
            return raw, (closed_run, released, ever_closed)
        kind = self.applied
        if kind == "early_release" and not ever_closed and t >= self.max_onset:
            kind = "offset"  # the expert never closed the gripper: nothing to release
        if kind == "offset":
            shifted = o.copy()
            shifted[0:3] = shifted[0:3] + self.offset
            return self._expert_action(shifted), (closed_run, released, ever_closed)
        if kind == "noise":
            return np.clip(raw + self.noise[t], -1.0, 1.0), (closed_run, released, ever_closed)
        if not released:
            closed_run = closed_run + 1 if raw[3] > 0 else 0
            released = closed_run >= 3
        a = raw.copy()
        if released:
            a[3] = -1.0
        return a, (closed_run, released, ever_closed)

    def _record(self, seconds: float) -> dict[str, Any]:
        assert self.sim is not None and self.sim.last is not None
        t = self.sim.last.t
        fallback = self.applied == "early_release" and not self._state[2] and t >= self.max_onset
        return {
            "timings": {"infer_s": seconds},
            "perturbation": "offset (early_release fallback)" if fallback else self.applied,
            "onset": self.onset,
            "active": t >= self.onset,
        }


class OracleChoice:
    """`vam-oracle`: a VAM policy whose chunk the evaluation's oracle replaces by the best of its
    N proposals by true outcome (`tau0_jax.sim.oracle`, `tau0 eval --set oracle=true`): the ceiling of
    any selection rule among the proposals. Everything else is the wrapped policy's."""

    choose_by_oracle = True  # tau0_jax.sim.evaluate runs its decisions through Oracle(choose=True)

    def __init__(self, policy: Any):
        self.policy = policy

    def __getattr__(self, name: str) -> Any:  # reset, infer, observe, horizon, needs_images, ...: the policy's
        if name == "policy":  # not set yet (a copy being built): no recursion
            raise AttributeError(name)
        return getattr(self.policy, name)


BASELINES = ("expert", "random", "perturbed")
# the trained-VAM variants: name -> (candidates N or None for ttc.num_candidates, ACVS + LAR)
VAM_VARIANTS: dict[str, tuple[int | None, bool]] = {
    "vam": (1, False),  # plain action-only sampling
    "vam-cfg": (1, False),  # one sample, classifier-free guidance
    "vam-acg": (1, False),  # one sample, action coherence guidance
    "vam-rcs": (None, False),  # best of N proposals by RCS
    "vam-rcs-acvs-lar": (None, True),  # RCS; below γ, ACVS rollouts + LAR
    "vam-oracle": (None, False),  # the best of N proposals by true outcome (OracleChoice, oracle=true)
    "vam-acvs-select": (None, True),  # ACVS at every decision, argmax J executed (VARIANT_TTC)
    "vam-critic-select": (None, False),  # the ranking critic's pick of N proposals (critic_checkpoint)
}
# the TTC settings a variant implies on the fields the eval's ttc leaves at their defaults:
# vam-acvs-select invokes ACVS at every decision (γ = +∞) and executes the proposal of
# highest J, no LAR re-query; vam-rcs-acvs-lar is the paper's Alg. 1 and 2, LAR re-query included
VARIANT_TTC: dict[str, tuple[str, ...]] = {
    "vam-acvs-select": ("rectify=select", "gamma=inf"),
    "vam-rcs-acvs-lar": ("rectify=lar",),
}
GATED_WITHOUT_ACVS = ("vam-critic-select",)  # γ gates the critic (VAMPolicy: the RCS pick above γ)
DEFAULT_SCALES = {"cfg": 1.5, "acg": 1.0}  # the scale of vam-cfg / vam-acg when ttc.guidance is of another kind


def guidance_of(name: str, guidance: GuidanceConfig) -> GuidanceConfig:
    """The GuidanceConfig of VAM variant `name` given the eval's `ttc.guidance`: vam-cfg /
    vam-acg imply their kind (the given guidance when it is of that kind, else that kind at
    its default scale, `DEFAULT_SCALES`, with the given condition / layers); the others use
    the given guidance."""
    kind = {"vam-cfg": "cfg", "vam-acg": "acg"}.get(name)
    if kind is None or guidance.kind == kind:
        return guidance
    if kind == "cfg":
        return GuidanceConfig.cfg(DEFAULT_SCALES["cfg"], guidance.condition)
    return GuidanceConfig.acg(DEFAULT_SCALES["acg"], guidance.layers)


def make_policy(name: str, cfg: EvalConfig | None = None):
    """The policy of one `tau0 eval` variant, built from the eval's config (default
    `EvalConfig()`): `horizon` and `seed`; the VAM variants read `vam_checkpoint` and, as
    they need them, `acvs_checkpoint`, `critic_checkpoint`, `heldout_shards` and
    `gamma_quantile` (γ is calibrated on the held-out shards, `VAMPolicy.calibrate_gamma`,
    unless `ttc.gamma` is given) and `ttc` (`variant_ttc`). `vam-oracle` is the `vam-rcs`
    policy in an `OracleChoice`."""
    cfg = EvalConfig() if cfg is None else cfg
    if name == "expert":
        return ScriptedExpert(cfg.horizon)
    if name == "random":
        return RandomPolicy(cfg.horizon, policy_seed(cfg))
    if name == "perturbed":
        return PerturbedExpert(cfg.horizon, seed=policy_seed(cfg))
    if name in VAM_VARIANTS:
        return _vam_policy(name, cfg)
    raise ValueError(f"unknown variant {name!r}; known: {', '.join(BASELINES + tuple(VAM_VARIANTS))}")


def variant_ttc(name: str, cfg: EvalConfig | None = None) -> TTCConfig:
    """The TTCConfig of VAM variant `name`: the eval's `ttc` with the variant's own N (vam,
    vam-cfg, vam-acg: 1), its guidance (`guidance_of`) and the settings it implies
    (`VARIANT_TTC`) on the fields `ttc` leaves at their defaults. Rows without ACVS or a
    critic keep γ = −∞ whatever was set (a critic row's γ gates the critic)."""
    ttc = (EvalConfig() if cfg is None else cfg).ttc
    n, lar = VAM_VARIANTS[name]
    ttc = dataclasses.replace(ttc, num_candidates=n or ttc.num_candidates, guidance=guidance_of(name, ttc.guidance))
    default = TTCConfig()
    implied = [
        o for o in VARIANT_TTC.get(name, ()) if getattr(ttc, o.split("=")[0]) == getattr(default, o.split("=")[0])
    ]
    ttc = apply_overrides(ttc, implied)
    if not lar and name not in GATED_WITHOUT_ACVS:  # no gate: −∞ whatever was set
        ttc = dataclasses.replace(ttc, gamma=float("-inf"))
    return ttc


def policy_seed(cfg: EvalConfig) -> int:
    """The seed of the policies' own noise: EvalConfig.policy_seed, or the first layout seed when
    it is None (a run with another policy seed replicates a row on the same layouts)."""
    return cfg.seed if cfg.policy_seed is None else cfg.policy_seed


def calibrates_gamma(name: str, ttc: Any) -> bool:
    """Whether VAM variant `name` with TTC settings `ttc` (`variant_ttc`) calibrates γ on
    held-out windows: an ACVS row whose γ was not given."""
    return VAM_VARIANTS[name][1] and ttc.gamma == float("-inf")


def _vam_policy(name: str, cfg: EvalConfig):
    def need(key: str) -> Any:
        value = getattr(cfg, key)
        if not value:
            raise ValueError(f"variant {name!r} needs {key} (--set {key}=...)")
        return value

    checkpoint = need("vam_checkpoint")
    lar = VAM_VARIANTS[name][1]
    # Imported here, not at the top: the baselines run without loading JAX models
    from tau0_jax import policy as policy_api

    acvs = need("acvs_checkpoint") if lar else None
    critic = need("critic_checkpoint") if name == "vam-critic-select" else None
    if critic is not None and Critic.load(critic).needs_rollouts:
        acvs = need("acvs_checkpoint")  # the critic ranks ACVS's imagined futures of the proposals
    ttc = variant_ttc(name, cfg)
    pol = policy_api.from_checkpoint(checkpoint, acvs=acvs, ttc=ttc, seed=policy_seed(cfg), critic=critic)
    if calibrates_gamma(name, ttc):
        pol.calibrate_gamma(list(need("heldout_shards")), quantile=cfg.gamma_quantile)
    return OracleChoice(pol) if name == "vam-oracle" else pol
