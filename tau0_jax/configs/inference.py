"""Inference configs: generation-time guidance, test-time computation, and what a
`tau0 score` input built from shards holds."""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

from tau0_jax.configs.base import ConfigError, register
from tau0_jax.configs.train import MeshConfig


@register
class GuidanceConfig:
    """How VAM's action field is guided while candidates are sampled (`tau0_jax.inference.guidance`).

    kind "none": the plain field v.
    kind "cfg" (classifier-free guidance, Ho & Salimans 2022): v = v_u + w·(v_c − v_u), with
      v_u the field without `condition` ("text": the zero-length text; "state": no state;
      "both"); `scale` = w, 1 = the plain field. Needs a model trained with condition
      dropout of that condition (VAMConfig.text_dropout / state_dropout).
    kind "acg" (action coherence guidance, Park et al. 2025): v = v + λ·(v − v_ic), v_ic the
      field with the action self-attention map replaced by the identity in `layers`
      (0-based action blocks; () = the middle third); `scale` = λ, 0 = the plain field.
      Training-free.
    RCS always scores with the plain field.
    """

    kind: Literal["none", "cfg", "acg"] = "none"  # none: the plain field; cfg or acg (the class docstring)
    scale: float = 1.0  # cfg: w (1 = plain); acg: λ (0 = plain)
    condition: Literal["text", "state", "both"] = "state"  # cfg: what the unconditional field drops
    layers: tuple[int, ...] = ()  # acg: blocks with identity self-attention; () = the middle third

    def __post_init__(self):
        if self.kind == "none" and self.scale != 1.0:
            raise ConfigError(f"GuidanceConfig: kind 'none' takes no scale (got {self.scale}); pick cfg or acg")
        if any(i < 0 for i in self.layers):
            raise ConfigError(f"GuidanceConfig.layers must be block indices >= 0, got {self.layers}")

    @property
    def is_plain(self) -> bool:
        """True when the guided field equals the plain one (no extra evaluation is made)."""
        return (
            self.kind == "none"
            or (self.kind == "cfg" and self.scale == 1.0)
            or (self.kind == "acg" and self.scale == 0.0)
        )

    @classmethod
    def cfg(cls, scale: float, condition: Literal["text", "state", "both"] = "state") -> GuidanceConfig:
        return cls(kind="cfg", scale=scale, condition=condition)

    @classmethod
    def acg(cls, scale: float, layers: tuple[int, ...] = ()) -> GuidanceConfig:
        return cls(kind="acg", scale=scale, layers=layers)


@register
class TTCConfig:
    """Knobs of one TTC decision. The paper uses N = 4 proposals (§7, TTC ablation)."""

    num_candidates: int = 4  # N, the proposals sampled per decision
    rcs_times: int = 4  # K, the flow times each candidate is re-noised at (as `tau0 score --set rcs_times=`)
    rcs_grid: Literal["stratified", "midpoint", "iid"] = "stratified"  # the RCS time grid
    rcs_weighting: Literal["velocity", "x0"] = "velocity"  # velocity: the paper's mean; x0: u²-weighted (rcs)
    rcs_contrast: Literal["none", "state"] = "none"  # state: S_RCS minus S_RCS without the state (rcs)
    rcs_scale: Literal["absolute", "relative"] = "absolute"  # relative: S_RCS over the chunk's energy (rcs)
    rcs_pick: Literal["best", "filter"] = "best"  # filter: proposal 0 runs unless RCS ranks it last (ttc.rcs_pick)
    gate: Literal["best", "margin", "agreement"] = "best"  # what γ is compared with (ttc.gate_value)
    gamma: float = float("-inf")  # ACVS (or a critic) runs below this gate value; −inf: never ACVS, a critic always
    # select beats the paper's lar on the decision bank and in closed loop (docs/inference.md, "LAR variants")
    rectify: Literal["lar", "select"] = "select"  # below γ: select executes argmax J, lar re-queries VAM (Alg. 2)
    lar_future_time: float = 0.0  # u_z of the imagined future in the LAR query: 0 = clean (the paper's), u > 0 noised
    num_steps: int = 10  # VAM action sampling steps (proposals and the LAR query)
    shift: float = 1.0  # VAM sampling schedule shift
    acvs_num_steps: int = 10  # ACVS rollout steps (schedule shift: ACVSConfig.sampling_shift)
    guidance: GuidanceConfig = dataclasses.field(default_factory=GuidanceConfig)  # of the proposals (not RCS)

    @classmethod
    def paper(cls, **kw: Any) -> TTCConfig:
        """The paper's Alg. 1 and 2 as written: N = 4, RCS, the LAR re-query below γ."""
        return dataclasses.replace(cls(rectify="lar"), **kw)

    def __post_init__(self):
        if not 0.0 <= self.lar_future_time < 1.0:
            raise ConfigError(f"TTCConfig.lar_future_time must be in [0, 1), got {self.lar_future_time}")
        if self.gate in ("margin", "agreement") and self.num_candidates < 2:
            raise ConfigError(
                f"TTCConfig.gate={self.gate!r} compares a decision's candidates with each other: num_candidates >= 2"
            )


@register
class CriticConfig:
    """How a ranking critic is fitted (tau0_jax.inference.critic): an MLP on per-candidate
    features, a pairwise ranking loss over each decision's candidates."""

    # +context: also the clean context latents; imagined: state, task and ACVS's imagined future (no chunk)
    inputs: Literal["state+action", "+context", "imagined"] = "state+action"
    loss: Literal["pairwise", "regression"] = "pairwise"  # regression: the outcome itself (for comparison)
    hidden: int = 32  # hidden units
    steps: int = 1500  # Adam steps (full batch); the step kept is chosen on the early-stopping decisions
    eval_every: int = 50  # steps between early-stopping evaluations
    lr: float = 3e-3
    weight_decay: float = 1e-3  # on the weights
    seeds: int = 3  # ensemble members

    def __post_init__(self):
        for name in ("hidden", "steps", "eval_every", "seeds"):
            if getattr(self, name) < 1:
                raise ConfigError(f"CriticConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or self.weight_decay < 0:
            raise ConfigError(f"CriticConfig: lr must be > 0 and weight_decay >= 0, got {self.lr}, {self.weight_decay}")


def _help(default, text: str):
    """A field with its `--help` text (`tau0 score-input` lists every field with it)."""
    return dataclasses.field(default=default, metadata={"help": text})


@register
class ScoreInputConfig:
    """What `tau0 score-input` builds from held-out shards (every field is a `--set key=value`):
    per window, the logged chunk, `num_sampled` VAM action-only proposals and `num_perturbed`
    noisy copies of the logged chunk (`tau0_jax.inference.score_shards.build_input_from_shards`)."""

    num_contexts: int = _help(16, "windows to build (first_context .. first_context + num_contexts - 1)")
    first_context: int = _help(0, "first window of the held-out stream (shuffled by seed, mixed by weights)")
    num_sampled: int = _help(2, "VAM action-only proposals per window (candidate kind 'sampled')")
    num_perturbed: int = _help(2, "copies of the logged chunk plus perturb_scale * N(0, 1) on its observed dims")
    perturb_scale: float = _help(1.0, "noise scale of the perturbed copies, in normalised action units")
    num_steps: int = _help(10, "VAM sampling steps of the proposals")
    seed: int = _help(0, "the window order and every noise draw")
    weights: tuple[float, ...] = _help(
        (), "source weights (robot, umi, ego, failure); () = the sources that log actions, by their windows"
    )
    memory_frames: int | None = _help(
        None, "memory latents per context; None = the VAM's own (set ACVS's to score the input with --acvs)"
    )
    mesh: MeshConfig = dataclasses.field(
        default_factory=MeshConfig, metadata={"help": "device mesh the VAM samples on (default: params fsdp-sharded)"}
    )

    def __post_init__(self):
        for name in ("num_contexts", "num_steps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"ScoreInputConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("first_context", "num_sampled", "num_perturbed"):
            if getattr(self, name) < 0:
                raise ConfigError(f"ScoreInputConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.perturb_scale < 0:
            raise ConfigError(f"ScoreInputConfig.perturb_scale must be >= 0, got {self.perturb_scale}")
        if self.memory_frames is not None and self.memory_frames < 0:
            raise ConfigError(f"ScoreInputConfig.memory_frames must be >= 0 or None, got {self.memory_frames}")
