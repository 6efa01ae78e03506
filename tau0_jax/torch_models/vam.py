"""The Video Action Model in PyTorch: a diffusers WanTransformer3DModel + the action branch.

Same math as tau0_jax.models.vam / tau0_jax.inference.vam (checked against them in
tests/convert/test_torch_export.py). At video block i the action branch cross-attends to
block i's output hidden states; the video never reads the actions, so for action-only
deployment one video pass (clean context, pure-noise future) is cached as per-block K/V and
every Euler step runs only the action branch.

Layouts: latents [B, C, T, H, V·W] (diffusers'; views side by side along W), u_z [B, T]
flow time per latent frame (0 = clean context), text [B, L, text_dim] umT5 embeddings
(zero-padded to text_len inside), actions [B, H_a, A] (or [B, N, H_a, A] candidates),
u_a [B] (or [B, N]), state / state_mask [B, S], view_mask [B, V]. Flow convention: u = 0
data, u = 1 noise, x_u = (1 − u)·x0 + u·ε, v = ε − x0, Euler x ← x + (u_next − u)·v̂.

    model = Tau0VAM.from_pretrained("export_dir")                  # or tau0_jax.torch_models.from_pretrained
    ctx = Context(context_latents, text, state, state_mask, view_mask, action_mask)   # tau0_jax.base.Context
    actions = model.sample_actions(ctx, action_noise, future_noise, num_steps=10)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import torch
from torch import nn

from tau0_jax.base.context import Context
from tau0_jax.torch_models import backbone as bb
from tau0_jax.torch_models import layout
from tau0_jax.torch_models.action_branch import ActionBlock, ActionBranch

__all__ = ["ActionKV", "Tau0VAM", "euler_sample", "sampling_schedule"]


class ActionKV(NamedTuple):
    """Per-block action cross-attention K/V of one video pass (the action-only cache)."""

    kv: list  # [(k [B, N, D_a], v [B, N, D_a])] one per block
    key_bias: torch.Tensor | None  # [B, N]


def sampling_schedule(num_steps: int, shift: float = 1.0) -> torch.Tensor:
    """Euler grid [num_steps + 1] from u = 1 to 0: linspace (float64), Wan's shift
    σ' = s·σ/(1 + (s − 1)·σ), then float32 (tau0_jax.tasks.flow.sampling_schedule)."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    u = torch.linspace(1.0, 0.0, num_steps + 1, dtype=torch.float64)
    if shift != 1.0:
        u = shift * u / (1 + (shift - 1) * u)
    return u.float()


def euler_sample(velocity_fn, x: torch.Tensor, schedule: torch.Tensor) -> torch.Tensor:
    """x ← x + (u_{k+1} − u_k)·v̂(x, u_k) over the schedule (fp32 step sizes)."""
    for k in range(schedule.shape[0] - 1):
        u, u_next = schedule[k], schedule[k + 1]
        x = (x + (u_next - u) * velocity_fn(x, u)).to(x.dtype)
    return x


def _mask_actions(x, action_mask):
    return x if action_mask is None else torch.where(action_mask > 0, x, 0.0)


class Tau0VAM(nn.Module, layout.Exported):
    """VAM for inference. `config` is the export's tau0_config.json dict."""

    kind = "vam"

    def __init__(self, config: dict, transformer, action: ActionBranch):
        super().__init__()
        self.config = config
        model = config["model_config"]
        self.text_len = model["video"]["text_len"]
        self.n_context, self.future_frames = model["n_context"], model["future_frames"]
        self.transformer = transformer
        self.action = action

    # ------------------------------------------------------------------ loading / saving

    @classmethod
    def _from_parts(cls, path: Path, config: dict, dtype, transformer) -> Tau0VAM:
        """The action branch of an export directory of kind "vam" beside its transformer."""
        video = config["model_config"]["video"]
        action = ActionBranch(
            config["model_config"]["action"],
            num_layers=video["num_layers"],
            context_dim=video["num_attention_heads"] * video["attention_head_dim"],
        ).to(dtype)
        layout.load_strict(action, path / config["components"]["action_branch"])
        return cls(config, transformer, action.eval())

    def save_pretrained(self, path: str | Path) -> Path:
        """Write the same layout (e.g. after fine-tuning in PyTorch; tau0_jax.export.torch_export
        reads it back into JAX params)."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        comps = self.config["components"]
        self.transformer.save_pretrained(str(path / comps["transformer"]), safe_serialization=True)
        layout.write_tensors(self.action.state_dict(), path / comps["action_branch"])
        dtype = str(self.action.action_embedding.weight.dtype).replace("torch.", "")
        config = {**self.config, "dtype": dtype}
        (path / layout.CONFIG_FILE).write_text(json.dumps(config, indent=1))
        return path

    # ------------------------------------------------------------------ the joint pass

    def _video_stem(self, latents, u_z, text, view_mask):
        m = self.transformer
        latents = bb.mask_missing_views(latents, view_mask)
        e = bb.time_embedding(m, u_z)  # [B, T, D]
        e0 = bb.time_projection(m, e)  # [B, T, 6, D]
        context = bb.text_context(m, text, self.text_len)
        x, grid = bb.patch_embed(m, latents)
        if u_z.shape != (latents.shape[0], grid[0]):
            raise ValueError(f"u_z must be [B, T] = ({latents.shape[0]}, {grid[0]}), got {tuple(u_z.shape)}")
        return x, e, e0, context, grid, m.rope(latents)

    def forward_candidates(self, latents, u_z, text, actions_noisy, u_a, state, state_mask, *, view_mask=None):
        """(v̂_z [B, C, T, H, W], v̂_a [B, N, H_a, A]) for N action candidates sharing the video."""
        x, e, e0, context, grid, rope = self._video_stem(latents, u_z, text, view_mask)
        key_bias = bb.key_bias_of_views(view_mask, grid)
        y, e_a, e0_a = self.action.embed(actions_noisy, u_a, state, state_mask)
        rope_a = self.action.rope(y.device)
        h = x  # the last video block's output hidden states
        for h, block in zip(
            bb.run_blocks(self.transformer, x, context, e0, rope, grid), self.action.blocks, strict=True
        ):
            assert isinstance(block, ActionBlock)  # an nn.ModuleList yields its items as plain nn.Module
            k, v = block.kv(h)
            y = block(y, e0_a, rope_a, k, v, key_bias)
        return bb.head(self.transformer, h, e, grid), self.action.output(y, e_a)

    def forward(self, latents, u_z, text, actions_noisy, u_a, state, state_mask, *, view_mask=None):
        """(v̂_z [B, C, T, H, W], v̂_a [B, H_a, A]) of paper Eq. 2, L_VAM (fp32)."""
        v_z, v_a = self.forward_candidates(
            latents, u_z, text, actions_noisy[:, None], u_a[:, None], state, state_mask, view_mask=view_mask
        )
        return v_z, v_a[:, 0]

    # ------------------------------------------------------------------ action-only sampling

    def build_cache(self, ctx: Context, *, future_noise=None, future_latents=None) -> ActionKV:
        """One video pass over [context (u = 0), future] -> per-block action K/V.

        ctx.context_latents [B, C, n_context, H, W]; exactly one of future_noise (pure noise at
        u = 1, action-only) or future_latents (a clean future at u = 0, the LAR re-query),
        each [B, C, H_v, H, W]."""
        if (future_noise is None) == (future_latents is None):
            raise ValueError("build_cache needs exactly one of future_noise or future_latents")
        future, u_future = (future_noise, 1.0) if future_latents is None else (future_latents, 0.0)
        assert future is not None  # exactly one of the two is given (checked above)
        context_latents = ctx.context_latents
        if context_latents.ndim != 5 or context_latents.shape[2] != self.n_context:
            raise ValueError(
                f"context_latents must be [B, C, n_context={self.n_context}, H, W], got {tuple(context_latents.shape)}"
            )
        b, hv = future.shape[0], future.shape[2]
        latents = torch.cat([context_latents, future.to(context_latents.dtype)], dim=2)
        u_z = torch.cat([torch.zeros(b, self.n_context), torch.full((b, hv), u_future)], dim=1).to(latents.device)
        x, _e, e0, context, grid, rope = self._video_stem(latents, u_z, ctx.text, ctx.view_mask)
        kv = []
        for h, block in zip(
            bb.run_blocks(self.transformer, x, context, e0, rope, grid), self.action.blocks, strict=True
        ):
            assert isinstance(block, ActionBlock)  # an nn.ModuleList yields its items as plain nn.Module
            kv.append(block.kv(h))
        return ActionKV(kv, bb.key_bias_of_views(ctx.view_mask, grid))

    def action_velocity_from_cache(self, cache: ActionKV, ctx: Context, actions_noisy, u_a):
        """v̂_a [B, N, H_a, A] of N evaluations against one cache; u_a [B, N], [B, 1] or a scalar."""
        b, n = actions_noisy.shape[:2]
        u_a = torch.as_tensor(u_a, dtype=torch.float32, device=actions_noisy.device)
        if u_a.ndim not in (0, 2):
            raise ValueError(f"u_a must be a scalar, [B, 1] or [B, N], got shape {tuple(u_a.shape)}")
        u_a = u_a.expand(b, n)
        return self.action.forward_from_kv(cache.kv, cache.key_bias, actions_noisy, u_a, ctx.state, ctx.state_mask)

    def sample_from_cache(
        self, cache: ActionKV, ctx: Context, action_noise, *, num_steps: int = 10, shift: float = 1.0
    ):
        """Euler-sample action chunks [B, N, H_a, A] from pure noise action_noise [B, N, H_a, A];
        the dims ctx.action_mask [B, H_a, A] marks absent stay 0."""
        mask = None if ctx.action_mask is None else ctx.action_mask[:, None]

        def velocity(a, u):
            return self.action_velocity_from_cache(cache, ctx, _mask_actions(a, mask), u)

        out = euler_sample(
            velocity,
            _mask_actions(action_noise.float(), mask),
            sampling_schedule(num_steps, shift).to(action_noise.device),
        )
        return _mask_actions(out, mask)

    @torch.no_grad()
    def rcs_scores_from_cache(self, cache: ActionKV, ctx: Context, candidates, u, eps, weights=None):
        """S_RCS [B, N] of candidates [B, N, H_a, A] against one cache (paper §6.1; the math of
        tau0_jax.inference.rcs.scores_from_cache): the K flow times u [K] and noises
        eps [K, H_a, A] are shared by every candidate, x_ik = (1 − u_k)·a_i + u_k·ε_k, and
        S = −mean_k w_k · masked_mean_{h,a} (v̂_a(x_ik, u_k) − (ε_k − a_i))², weights w [K]
        (None: ones, the paper's mean). ctx.action_mask broadcastable to [B, H_a, A] (None:
        every dim counts)."""
        action_mask = ctx.action_mask
        b, n, h, a = candidates.shape
        k = u.shape[0]
        if tuple(eps.shape) != (k, h, a):
            raise ValueError(f"eps must be [K={k}, H_a={h}, A={a}], got {tuple(eps.shape)}")
        dev = candidates.device
        mask = (
            torch.ones(b, h, a, device=dev)
            if action_mask is None
            else torch.as_tensor(action_mask, dtype=torch.float32, device=dev).expand(b, h, a)
        )
        m = mask[:, None, None]  # [B, 1, 1, H, A]
        a0 = torch.where(m > 0, candidates[:, :, None].float(), 0.0)  # [B, N, 1, H, A]
        noise = torch.where(m > 0, eps.float().to(dev)[None, None], 0.0)  # [B, 1, K, H, A]
        ue = u.float().to(dev)[None, None, :, None, None]
        x = torch.where(m > 0, (1 - ue) * a0 + ue * noise, 0.0)  # [B, N, K, H, A]
        u_flat = u.float().to(dev)[None, None, :].expand(b, n, k).reshape(b, n * k)
        v = self.action_velocity_from_cache(cache, ctx, x.reshape(b, n * k, h, a), u_flat)
        sq = torch.square(v.float().reshape(b, n, k, h, a) - (noise - a0)) * m
        err = sq.sum(dim=(-2, -1)) / mask.sum(dim=(-2, -1)).clamp(min=1.0)[:, None, None]
        if weights is not None:
            err = err * torch.as_tensor(weights, dtype=torch.float32, device=dev)
        return -err.mean(dim=-1)

    @torch.no_grad()
    def sample_actions(self, ctx: Context, action_noise, future, *, num_steps: int = 10, shift: float = 1.0):
        """Action-only deployment (paper §4.3): one cached video pass, then `num_steps` action
        steps. action_noise [B, N, H_a, A], future (pure noise) [B, C, H_v, H, W] -> actions
        [B, N, H_a, A]. The signature of tau0_jax.inference.vam's samplers, less the model."""
        cache = self.build_cache(ctx, future_noise=future)
        return self.sample_from_cache(cache, ctx, action_noise, num_steps=num_steps, shift=shift)

    @torch.no_grad()
    def sample_actions_future_conditioned(
        self, ctx: Context, action_noise, future, *, num_steps: int = 10, shift: float = 1.0
    ):
        """LAR re-query: a clean future [B, C, H_v, H, W] enters at u_z = 0; returns actions [B, N, H_a, A]."""
        cache = self.build_cache(ctx, future_latents=future)
        return self.sample_from_cache(cache, ctx, action_noise, num_steps=num_steps, shift=shift)
