"""The Action-Conditioned Video Simulator in PyTorch (JAX original: tau0_jax.models.acvs).

ACVS = a diffusers WanTransformer3DModel backbone + ψ_D/ψ_6D action conditioning + a dense
reward head. The chunk [B, H_a, A] is cut into H_v blocks of k = H_a / H_v actions, one
per future latent frame; block ℓ (values zeroed where the mask is 0, then the mask) is
flattened to b_ℓ ∈ R^{2·k·A} and conditions frame ℓ:

    e'_ℓ  = e_ℓ + ψ_D(b_ℓ),    e0'_ℓ = time_projection(e'_ℓ) + ψ_6D(b_ℓ)      (context frames: no term)

The reward head is itself a small WanTransformer3DModel (patch 1×1×1, one channel, one
token per reward step, `reward_head/`): block i cross-attends to
text_embedder(standardize(output of video block read_blocks[i])) and its head gives v̂_r.

Tensor names of `action_conditioning/` (ψ are Linear -> GELU(tanh) -> Linear, fp32):
    psi_d_0.{weight [hidden_d, 2kA], bias}    psi_d_2.{weight [D, hidden_d], bias}
    psi_6d_0.{weight [hidden_6d, 2kA], bias}  psi_6d_2.{weight [6D, hidden_6d], bias}

Layouts as in tau0_jax.torch_models.vam: latents [B, C, T, H, V·W], u_z [B, T],
rewards_noisy [B, H_a] at flow time u_r [B].
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from tau0_jax.torch_models import backbone as bb
from tau0_jax.torch_models import layout
from tau0_jax.torch_models.action_branch import linear32

__all__ = ["ActionConditioning", "Tau0ACVS", "action_blocks"]


class ActionConditioning(nn.Module):
    """ψ_D: b -> D (added to e) and ψ_6D: b -> 6·D (added to e0), in fp32."""

    def __init__(self, block_features: int, dim: int, hidden_d: int, hidden_6d: int):
        super().__init__()
        self.dim = dim
        self.psi_d_0, self.psi_d_2 = nn.Linear(block_features, hidden_d), nn.Linear(hidden_d, dim)
        self.psi_6d_0, self.psi_6d_2 = nn.Linear(block_features, hidden_6d), nn.Linear(hidden_6d, 6 * dim)

    def forward(self, blocks):  # [B, H_v, 2kA] -> ([B, H_v, D], [B, H_v, 6, D])
        mlp = lambda l0, l2: linear32(l2, F.gelu(linear32(l0, blocks), approximate="tanh"))
        return mlp(self.psi_d_0, self.psi_d_2), mlp(self.psi_6d_0, self.psi_6d_2).unflatten(-1, (6, self.dim))


def action_blocks(actions, action_mask, future_frames: int) -> torch.Tensor:
    """[B, H_a, A] actions and mask -> [B, H_v, 2·k·A]: per block, the k actions (zeroed where
    masked) step-major, then their mask the same way."""
    b, h, a = actions.shape
    if h % future_frames:
        raise ValueError(f"action horizon {h} does not divide into {future_frames} future frames")
    mask = action_mask.float()
    values = torch.where(mask > 0, actions.float(), 0.0)
    per_frame = lambda x: x.reshape(b, future_frames, (h // future_frames) * a)
    return torch.cat([per_frame(values), per_frame(mask)], dim=-1)


class Tau0ACVS(nn.Module, layout.Exported):
    """ACVS for inference. `config` is the export's tau0_config.json dict."""

    kind = "acvs"

    def __init__(self, config: dict, transformer, action_cond: ActionConditioning, reward_head):
        super().__init__()
        self.config = config
        model = config["model_config"]
        self.text_len = model["video"]["text_len"]
        self.memory_frames, self.future_frames = model["memory_frames"], model["future_frames"]
        self.n_context = self.memory_frames + 1
        self.action_horizon, self.action_dim = model["action_horizon"], model["action_dim"]
        self.read_blocks = tuple(model["reward"]["read_blocks"])
        self.reward_eps = model["reward"]["eps"]
        self.transformer = transformer
        self.action_cond = action_cond
        self.reward_head = reward_head

    @classmethod
    def _from_parts(cls, path: Path, config: dict, dtype, transformer) -> Tau0ACVS:
        """The reward head and action conditioning of an export directory of kind "acvs"."""
        model, comps = config["model_config"], config["components"]
        video = model["video"]
        reward_dir = path / comps["reward_head"]
        reward_head = layout.load_transformer(reward_dir, config["wan_configs"]["reward_head"], dtype)
        dim = video["num_attention_heads"] * video["attention_head_dim"]
        if model["action_horizon"] % model["future_frames"]:
            raise layout.ExportFormatError(
                f"{path / layout.CONFIG_FILE}: action_horizon={model['action_horizon']} "
                f"does not divide into future_frames={model['future_frames']}"
            )
        k = model["action_horizon"] // model["future_frames"]
        action_cond = ActionConditioning(
            2 * k * model["action_dim"], dim, model["psi_d_hidden"], model["psi_6d_hidden"]
        ).to(dtype)
        layout.load_strict(action_cond, path / comps["action_conditioning"])
        if reward_head.config["num_layers"] != len(model["reward"]["read_blocks"]):
            raise layout.ExportFormatError(
                f"{reward_dir}/config.json has num_layers={reward_head.config['num_layers']}, but "
                f"reward.read_blocks={model['reward']['read_blocks']} in {layout.CONFIG_FILE} needs one per read block"
            )
        return cls(config, transformer, action_cond.eval(), reward_head)

    def save_pretrained(self, path: str | Path) -> Path:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        comps = self.config["components"]
        self.transformer.save_pretrained(str(path / comps["transformer"]), safe_serialization=True)
        self.reward_head.save_pretrained(str(path / comps["reward_head"]), safe_serialization=True)
        layout.write_tensors(self.action_cond.state_dict(), path / comps["action_conditioning"])
        dtype = str(self.action_cond.psi_d_0.weight.dtype).replace("torch.", "")
        (path / layout.CONFIG_FILE).write_text(json.dumps({**self.config, "dtype": dtype}, indent=1))
        return path

    def conditioning(self, u_z, actions, action_mask):
        """Per-frame (e' [B, T, D], e0' [B, T, 6, D]) with the action terms on the future frames."""
        if actions.ndim != 3 or tuple(actions.shape[1:]) != (self.action_horizon, self.action_dim):
            raise ValueError(
                f"actions must be [B, H_a={self.action_horizon}, A={self.action_dim}], got {tuple(actions.shape)}"
            )
        if action_mask.shape != actions.shape:
            raise ValueError(f"action_mask {tuple(action_mask.shape)} must match actions {tuple(actions.shape)}")
        m = self.transformer
        e = bb.time_embedding(m, u_z)
        psi_d, psi_6d = self.action_cond(action_blocks(actions, action_mask, self.future_frames))
        n_ctx = e.shape[1] - self.future_frames
        if n_ctx != self.n_context:
            raise ValueError(
                f"u_z {tuple(u_z.shape)} has {e.shape[1]} frames; ACVS takes n_context + "
                f"future_frames = {self.n_context} + {self.future_frames}"
            )
        pad = lambda x: F.pad(x, (0, 0) * (x.ndim - 2) + (n_ctx, 0))  # zeros on the context frames
        e = e.float() + pad(psi_d)
        return e, bb.time_projection(m, e).float() + pad(psi_6d)

    def reward(self, rewards_noisy, u_r, features) -> torch.Tensor:
        """v̂_r [B, H_a] from the read-block features [[B, N, D]] (tau0_jax.models.reward_head)."""
        m = self.reward_head
        b, h = rewards_noisy.shape
        if h != self.action_horizon or tuple(u_r.shape) != (b,):
            raise ValueError(
                f"rewards_noisy must be [B, H_a={self.action_horizon}] and u_r [B], "
                f"got {tuple(rewards_noisy.shape)} and {tuple(u_r.shape)}"
            )
        e = bb.time_embedding(m, u_r.float()[:, None].expand(b, h))  # one u_r per reward token
        e0 = bb.time_projection(m, e)
        lat = rewards_noisy.float()[:, None, :, None, None]  # [B, 1, H_a, 1, 1]
        x, grid = bb.patch_embed(m, lat)
        embedder = m.condition_embedder.text_embedder
        contexts = [
            embedder(F.layer_norm(f.float(), (f.shape[-1],), eps=self.reward_eps).to(embedder.linear_1.weight.dtype))
            for f in features
        ]
        x = list(bb.run_blocks(m, x, contexts, e0, m.rope(lat), grid))[-1]  # one block per read block
        return bb.head(m, x, e, grid).reshape(b, h)

    def forward(self, latents, u_z, text, actions, action_mask, rewards_noisy, u_r, *, view_mask=None):
        """(v̂_z [B, C, T, H, W], v̂_r [B, H_a]), fp32."""
        m = self.transformer
        latents = bb.mask_missing_views(latents, view_mask)
        e, e0 = self.conditioning(u_z, actions, action_mask)
        context = bb.text_context(m, text, self.text_len)
        x, grid = bb.patch_embed(m, latents)
        if grid[0] != u_z.shape[1]:
            raise ValueError(
                f"u_z {tuple(u_z.shape)} does not match the {grid[0]} latent frames of {tuple(latents.shape)}"
            )
        features = []
        h = x  # the last block's output hidden states
        for i, h in enumerate(bb.run_blocks(m, x, context, e0, m.rope(latents), grid)):
            if i in self.read_blocks:
                features.append(h)
        return bb.head(m, h, e, grid), self.reward(rewards_noisy, u_r, features)
