"""The model side of one policy decision, in JAX (a training checkpoint on a device mesh) or
in PyTorch (an export). Both take the same NumPy inputs and the same explicit noises, so a
JAX policy and a PyTorch policy with the same seed return the same chunk.

    propose(inputs, action_noise [N, H_a, A], future_noise [H_v, h, V·w, z]) -> (candidates [N, H_a, A], cache)
        one video pass over [clean context, pure-noise future] (u_z = [0 … 0, 1 … 1]); every
        block's action cross-attention K/V cached; N chunks Euler-sampled from that cache
        (paper §4.3 action-only deployment; tau0_jax.inference.vam.build_cache + sample_from_cache),
        guided by CFG / ACG when the JAX backend has a `guidance` (the cache returned for RCS
        is the plain conditional one: RCS scores with the unguided field)
    score(cache, inputs, candidates, u [K], eps [K, H_a, A]) -> S_RCS [N]
        against the same cache (tau0_jax.inference.rcs.scores_from_cache)
    rollouts / rectify (JAX only): ACVS rollouts of the candidates and the LAR re-query
        (tau0_jax.inference.ttc.rollout_values / rectify)

The JAX stages are jit-compiled once per (model config, shapes): a policy compiles on its
first decision (the ACVS and LAR stages on the first decision that takes that branch) and
reuses the programs for every later one; `compiled_programs()` counts them.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import numpy as np

from tau0_jax.base.context import Context
from tau0_jax.configs import ACVSConfig, GuidanceConfig, VAMConfig
from tau0_jax.inference import guidance as guidance_lib
from tau0_jax.inference import rcs, ttc
from tau0_jax.inference import vam as vam_inference
from tau0_jax.models import sharding
from tau0_jax.models.acvs import ACVS
from tau0_jax.models.vam import VAM

__all__ = ["JaxBackend", "TorchBackend", "decision_context", "window_context"]


def decision_context(
    context_latents: np.ndarray,
    text: np.ndarray,
    state: np.ndarray,
    state_mask: np.ndarray,
    view_mask: np.ndarray,
    action_mask: np.ndarray,
) -> Context:
    """One decision's `Context` (NumPy, no batch dim): context_latents [n, h, V·w, z] (memory +
    current, n = the longest context a model needs), text [L, D] padded, state and state_mask
    [37] (normalised), view_mask [V], action_mask [H_a, 37]."""
    return Context(context_latents, text, state, state_mask, view_mask, action_mask)


def window_context(sample: dict[str, np.ndarray], n_context: int, action_mask: np.ndarray) -> Context:
    """`decision_context` of a training-loader window (tau0_jax.base.fields, no batch dim): its
    first `n_context` latents, text, state and views, with the embodiment's `action_mask`."""
    return decision_context(
        context_latents=sample["latents"][:n_context],
        text=sample["text"],
        state=sample["state"],
        state_mask=sample["state_mask"],
        view_mask=sample["view_mask"],
        action_mask=action_mask,
    )


@functools.partial(jax.jit, static_argnames=("num_steps", "shift", "guidance"))
def _propose(
    vam: VAM, ctx: Context, action_noise, future_noise, *, num_steps: int, shift: float, guidance: GuidanceConfig | None
):
    """Candidates (guided by `guidance`) and the plain conditional cache RCS scores against."""
    return vam_inference.sample_proposals(
        vam, ctx, action_noise, future_noise, num_steps=num_steps, shift=shift, guidance=guidance
    )


@functools.partial(jax.jit, static_argnames=("contrast",))
def _score(vam: VAM, cache, ctx: Context, candidates, u, eps, weights, *, contrast: rcs.Contrast):
    return rcs.scores_from_cache(vam, cache, ctx, candidates, u, eps, weights=weights, contrast=contrast)


class JaxBackend:
    """VAM (and ACVS) params on a mesh; inputs replicated, stages traced under `use_mesh`."""

    name = "jax"

    def __init__(
        self,
        vam_cfg: VAMConfig,
        vam_params,
        mesh,
        *,
        acvs_cfg: ACVSConfig | None = None,
        acvs_params: Any = None,
        num_steps: int = 10,
        shift: float = 1.0,
        acvs_num_steps: int = 10,
        lar_future_time: float = 0.0,
        guidance: GuidanceConfig | None = None,
    ):
        guidance_lib.check(vam_cfg, guidance)
        self.guidance = None if guidance is None or guidance.is_plain else guidance
        self.cfg, self.mesh = vam_cfg, mesh
        self.vam = VAM(vam_cfg, vam_params)
        self.acvs = None if acvs_cfg is None else ACVS(acvs_cfg, acvs_params)
        self.num_steps, self.shift, self.acvs_num_steps = num_steps, shift, acvs_num_steps
        self.lar_future_time = lar_future_time
        self._rep = sharding.replicated(mesh)

    def _put(self, x) -> jax.Array:
        return jax.device_put(np.asarray(x, np.float32), self._rep)

    def _context(self, inp: Context, frames: int) -> Context:
        return Context(
            context_latents=self._put(inp.context_latents[-frames:][None]),
            text=self._put(inp.text[None]),
            state=self._put(inp.state[None]),
            state_mask=self._put(inp.state_mask[None]),
            view_mask=self._put(inp.view_mask[None]),
            action_mask=self._put(inp.action_mask[None]),
        )

    def propose(self, inp: Context, action_noise: np.ndarray, future_noise: np.ndarray):
        ctx = self._context(inp, self.cfg.n_context)
        with sharding.use_mesh(self.mesh):
            candidates, cache = _propose(
                self.vam,
                ctx,
                self._put(action_noise[None]),
                self._put(future_noise[None]),
                num_steps=self.num_steps,
                shift=self.shift,
                guidance=self.guidance,
            )
        return np.asarray(candidates[0]), (cache, ctx)

    def score(
        self,
        handle,
        inp: Context,
        candidates: np.ndarray,
        u: np.ndarray,
        eps: np.ndarray,
        weights: np.ndarray,
        contrast: rcs.Contrast = "none",
    ) -> np.ndarray:
        cache, ctx = handle
        put = self._put
        with sharding.use_mesh(self.mesh):
            s = _score(self.vam, cache, ctx, put(candidates[None]), put(u), put(eps), put(weights), contrast=contrast)
        return np.asarray(s[0], np.float64)

    def rollouts(self, inp: Context, candidates: np.ndarray, seed: int, num_steps: int | None = None):
        """(futures [N, H_v, h, V·w, z], rewards [N, H_a], J [N]) of ACVS on the candidates, with
        `num_steps` Euler steps (None: this backend's `acvs_num_steps`)."""
        assert self.acvs is not None
        ctx = self._context(inp, inp.context_latents.shape[0])
        with sharding.use_mesh(self.mesh):
            futures, rewards, values = ttc.rollout_values(
                self.acvs,
                ctx,
                self._put(candidates[None]),
                jax.random.key(seed),
                vam_cfg=self.cfg,
                num_steps=self.acvs_num_steps if num_steps is None else num_steps,
            )
        return np.asarray(futures[0]), np.asarray(rewards[0]), np.asarray(values[0], np.float64)

    def rectify(self, inp: Context, future: np.ndarray, seed: int, future_time: float | None = None) -> np.ndarray:
        """LAR: the chunk [H_a, A] re-sampled with `future` [H_v, h, V·w, z] as its condition at
        u_z = future_time (None: this backend's `lar_future_time`; 0: clean, the paper's)."""
        ctx = self._context(inp, self.cfg.n_context)
        with sharding.use_mesh(self.mesh):
            out = ttc.rectify(
                self.vam,
                ctx,
                self._put(future[None]),
                jax.random.key(seed),
                num_steps=self.num_steps,
                shift=self.shift,
                future_time=self.lar_future_time if future_time is None else future_time,
            )
        return np.asarray(out[0])

    def compiled_programs(self) -> int:
        """Programs compiled for the decision stages so far: proposals, RCS, ACVS rollouts and
        the LAR query (each compiles on its first call for a config and shapes, not per call).
        The counters are jit's caches, shared by every backend in the process."""
        stages = (_propose, _score, ttc.rollout_values, ttc.rectify)
        return sum(stage._cache_size() for stage in stages)  # type: ignore[attr-defined]  # jit's cache counter


class TorchBackend:
    """A `tau0_jax.torch_models.Tau0VAM` of an export (layouts: diffusers' [B, C, T, H, W])."""

    name = "torch"

    def __init__(self, model, *, num_steps: int = 10, shift: float = 1.0, device: str = "cpu"):
        self.model, self.num_steps, self.shift, self.device = model, num_steps, shift, device
        self.n_context = model.n_context

    def _t(self, x):
        # torch is imported by the PyTorch policy only (the model is already a torch module)
        import torch

        return torch.from_numpy(np.array(x, np.float32)).to(self.device)  # a writable copy

    def _video(self, x: np.ndarray):
        """[T, h, W, z] -> torch [1, z, T, h, W]."""
        return self._t(np.moveaxis(x, -1, 0)[None])

    def _inputs(self, inp: Context) -> Context:
        return Context(
            self._video(inp.context_latents[-self.n_context :]),
            self._t(inp.text[None]),
            self._t(inp.state[None]),
            self._t(inp.state_mask[None]),
            self._t(inp.view_mask[None]),
            self._t(inp.action_mask[None]),
        )

    def propose(self, inp: Context, action_noise: np.ndarray, future_noise: np.ndarray):
        import torch  # see _t

        ctx = self._inputs(inp)
        with torch.no_grad():
            cache = self.model.build_cache(ctx, future_noise=self._video(future_noise))
            out = self.model.sample_from_cache(
                cache, ctx, self._t(action_noise[None]), num_steps=self.num_steps, shift=self.shift
            )
        return out[0].float().cpu().numpy(), (cache, ctx)

    def score(
        self,
        handle,
        inp: Context,
        candidates: np.ndarray,
        u: np.ndarray,
        eps: np.ndarray,
        weights: np.ndarray,
        contrast: rcs.Contrast = "none",
    ) -> np.ndarray:
        import torch  # see _t

        cache, ctx = handle
        args = (self._t(candidates[None]), self._t(u), self._t(eps), self._t(weights))
        with torch.no_grad():
            s = self.model.rcs_scores_from_cache(cache, ctx, *args)
            if contrast == "state":  # the contrast rule of tau0_jax.inference.rcs.scores_from_cache
                s = s - self.model.rcs_scores_from_cache(cache, ctx._replace(state_mask=ctx.state_mask * 0), *args)
            elif contrast != "none":
                raise ValueError(f"RCS contrast {contrast!r} is not one of {rcs.CONTRASTS}")
        return s[0].double().cpu().numpy()

    def compiled_programs(self) -> int:
        return 0
