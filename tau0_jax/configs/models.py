"""Model configs: the Wan2.2 DiT and VAE, the action branch, VAM, ACVS and the test MLP."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Literal

from tau0_jax.configs.base import ConfigError, register

# ----------------------------------------------------------------------------------------
# Wan2.2 video DiT
# ----------------------------------------------------------------------------------------


@register
class WanConfig:
    """The Wan2.2 video DiT. Field names follow diffusers' `WanTransformer3DModel` config."""

    patch_size: tuple[int, int, int] = (1, 2, 2)
    num_attention_heads: int = 24
    attention_head_dim: int = 128
    in_channels: int = 48
    out_channels: int = 48
    text_dim: int = 4096
    freq_dim: int = 256
    ffn_dim: int = 14336
    num_layers: int = 30
    cross_attn_norm: bool = True
    qk_norm: str = "rms_norm_across_heads"
    eps: float = 1e-6
    rope_max_seq_len: int = 1024
    # ours
    text_len: int = 512  # text is zero-padded to this length, as Wan does
    dtype: str = "float32"  # compute dtype; norms, softmax and time embedding stay fp32
    param_dtype: str = "float32"  # master weights
    attention: Literal["xla", "blockwise", "cudnn", "pallas", "auto"] = "xla"  # tau0_jax.models.attention
    remat: Literal["none", "full", "dots_saveable", "nothing_saveable"] = "full"
    # two-level remat (`wan.scan_blocks`): with G > 1 the layer scan runs as num_layers / G
    # checkpointed groups of G checkpointed layers, so the backward pass keeps num_layers / G + G
    # layer inputs instead of num_layers, for one more forward pass of each group
    remat_group: int = 1
    # text padding to text_len: "one_key" = real keys + one pad key with logit + log(#pads)
    # (exactly Wan's full padded attention, cheaper); "full" = pad literally.
    text_pad: Literal["full", "one_key"] = "one_key"

    def __post_init__(self):
        if self.remat_group < 1 or self.num_layers % self.remat_group:
            raise ConfigError(
                f"WanConfig.remat_group={self.remat_group} must be >= 1 and divide num_layers={self.num_layers}"
            )
        if self.remat_group > 1 and self.remat == "none":
            raise ConfigError(f"WanConfig.remat_group={self.remat_group} needs a remat policy, got remat='none'")

    @property
    def dim(self) -> int:
        return self.num_attention_heads * self.attention_head_dim

    @classmethod
    def ti2v_5b(cls) -> WanConfig:
        return cls()

    @classmethod
    def tiny(cls) -> WanConfig:
        return cls(
            num_attention_heads=2,
            attention_head_dim=16,
            in_channels=8,
            out_channels=8,
            text_dim=24,
            freq_dim=32,
            ffn_dim=64,
            num_layers=2,
            text_len=16,
        )

    @classmethod
    def bench(cls) -> WanConfig:
        """The DiT benchmark config: dim 512, 4 layers, 8 heads, 48 channels."""
        return cls(
            num_attention_heads=8,
            attention_head_dim=64,
            ffn_dim=2048,
            num_layers=4,
            text_len=64,
        )

    @classmethod
    def from_diffusers_config(cls, d: dict, **ours) -> WanConfig:
        """Build from a diffusers `WanTransformer3DModel` `config.json` dict."""
        names = {f.name for f in dataclasses.fields(cls)}
        kwargs = {}
        for k, v in d.items():
            if k.startswith("_") or k not in names:
                continue
            kwargs[k] = tuple(v) if isinstance(v, list) else v
        for k in ("image_dim", "added_kv_proj_dim", "pos_embed_seq_len"):
            if d.get(k) is not None:
                raise ConfigError(
                    f"diffusers config has {k}={d[k]!r}: image/added-KV conditioning "
                    "(Wan I2V-14B style) is not part of Wan2.2-TI2V and not supported"
                )
        if d.get("qk_norm") not in (None, "rms_norm_across_heads"):
            raise ConfigError(f"qk_norm={d.get('qk_norm')!r}: only 'rms_norm_across_heads' is supported")
        kwargs.update(ours)
        return cls(**kwargs)


# ----------------------------------------------------------------------------------------
# Wan2.2 VAE
# ----------------------------------------------------------------------------------------

# Per-channel statistics of the Wan2.2 VAE latent (48 channels), copied from the Wan2.2
# release (wan/modules/vae2_2.py, `Wan2_2_VAE.__init__`: `mean`, `std`); the
# Wan-AI/Wan2.2-TI2V-5B-Diffusers `vae/config.json` carries the same `latents_mean` /
# `latents_std`. Normalised latent = (mu - mean) / std.
WAN22_LATENTS_MEAN: tuple[float, ...] = (
    -0.2289,
    -0.0052,
    -0.1323,
    -0.2339,
    -0.2799,
    0.0174,
    0.1838,
    0.1557,
    -0.1382,
    0.0542,
    0.2813,
    0.0891,
    0.1570,
    -0.0098,
    0.0375,
    -0.1825,
    -0.2246,
    -0.1207,
    -0.0698,
    0.5109,
    0.2665,
    -0.2108,
    -0.2158,
    0.2502,
    -0.2055,
    -0.0322,
    0.1109,
    0.1567,
    -0.0729,
    0.0899,
    -0.2799,
    -0.1230,
    -0.0313,
    -0.1649,
    0.0117,
    0.0723,
    -0.2839,
    -0.2083,
    -0.0520,
    0.3748,
    0.0152,
    0.1957,
    0.1433,
    -0.2944,
    0.3573,
    -0.0548,
    -0.1681,
    -0.0667,
)
WAN22_LATENTS_STD: tuple[float, ...] = (
    0.4765,
    1.0364,
    0.4514,
    1.1677,
    0.5313,
    0.4990,
    0.4818,
    0.5013,
    0.8158,
    1.0344,
    0.5894,
    1.0901,
    0.6885,
    0.6165,
    0.8454,
    0.4978,
    0.5759,
    0.3523,
    0.7135,
    0.6804,
    0.5833,
    1.4146,
    0.8986,
    0.5659,
    0.7069,
    0.5338,
    0.4889,
    0.4917,
    0.4069,
    0.4999,
    0.6866,
    0.4093,
    0.5709,
    0.6065,
    0.6415,
    0.4944,
    0.5726,
    1.2042,
    0.5458,
    1.6887,
    0.3971,
    1.0600,
    0.3943,
    0.5537,
    0.5444,
    0.4089,
    0.7468,
    0.7744,
)


@register
class VAEConfig:
    """The Wan2.2 VAE. Field names follow diffusers' `AutoencoderKLWan(is_residual=True)`
    config (including its spelling `temperal_downsample`); `in_channels`/`out_channels`
    count channels *after* the pixel patchify (3·p·p = 12), as diffusers does."""

    base_dim: int = 160  # encoder width
    decoder_base_dim: int = 256
    z_dim: int = 48
    dim_mult: tuple[int, ...] = (1, 2, 4, 4)
    num_res_blocks: int = 2
    temperal_downsample: tuple[bool, ...] = (False, True, True)
    in_channels: int = 12
    out_channels: int = 12
    patch_size: int = 2
    latents_mean: tuple[float, ...] = WAN22_LATENTS_MEAN
    latents_std: tuple[float, ...] = WAN22_LATENTS_STD
    # ours
    dtype: str = "float32"  # compute dtype of the convolutions; norms and attention softmax stay fp32
    # kernel of the mid blocks' single-head attention (tau0_jax.models.attention); that head is
    # C = 640 wide at Wan2.2's widths, more than cuDNN's flash kernel (and so `auto` on a GPU) takes
    attention: Literal["xla", "blockwise", "cudnn", "pallas", "auto"] = "xla"
    max_abs_input: float = 1.5  # encode rejects (concrete) pixels with |x| above this

    def __post_init__(self):
        if len(self.latents_mean) != self.z_dim or len(self.latents_std) != self.z_dim:
            raise ConfigError(
                f"VAEConfig: latents_mean ({len(self.latents_mean)}) and latents_std "
                f"({len(self.latents_std)}) must have z_dim={self.z_dim} entries"
            )
        if len(self.temperal_downsample) != len(self.dim_mult) - 1:
            raise ConfigError(
                f"VAEConfig: temperal_downsample {self.temperal_downsample} needs "
                f"len(dim_mult)-1={len(self.dim_mult) - 1} entries"
            )
        if self.in_channels % self.patch_size**2 or self.out_channels % self.patch_size**2:
            raise ConfigError(
                f"VAEConfig: in/out_channels ({self.in_channels}, {self.out_channels}) "
                f"must be multiples of patch_size**2={self.patch_size**2}"
            )

    @property
    def spatial_compression(self) -> int:
        """Pixels per latent cell along H and W: patchify, then one 2x per down block."""
        return self.patch_size * 2 ** (len(self.dim_mult) - 1)

    @property
    def temporal_compression(self) -> int:
        """Frames per latent frame after the first (the first frame is encoded alone)."""
        return 2 ** sum(bool(t) for t in self.temperal_downsample)

    @property
    def video_channels(self) -> int:
        return self.in_channels // self.patch_size**2

    @classmethod
    def wan22(cls) -> VAEConfig:
        return cls()

    @classmethod
    def tiny(cls) -> VAEConfig:
        """Tiny widths and one resnet per block (for compile time), same structure and
        compression (16x spatial, 4x temporal); z_dim 8 feeds `WanConfig.tiny()` (in_channels 8).
        Its latent stats are the first 8 Wan2.2 ones, so normalisation is exercised with
        non-trivial values."""
        return cls(
            base_dim=8,
            decoder_base_dim=16,
            z_dim=8,
            num_res_blocks=1,
            latents_mean=WAN22_LATENTS_MEAN[:8],
            latents_std=WAN22_LATENTS_STD[:8],
        )

    @classmethod
    def from_diffusers_config(cls, d: dict, **ours) -> VAEConfig:
        """Build from a diffusers `AutoencoderKLWan` `config.json` dict (Wan2.2 style only)."""
        if not d.get("is_residual", False):
            raise ConfigError(
                "diffusers AutoencoderKLWan config has is_residual=False: that is the "
                "Wan2.1 VAE; only the Wan2.2 (is_residual=True) VAE is supported"
            )
        if d.get("patch_size") is None:
            raise ConfigError(
                "diffusers AutoencoderKLWan config has patch_size=None; the Wan2.2 VAE "
                "needs a pixel patchify (patch_size=2)"
            )
        if d.get("attn_scales"):
            raise ConfigError(
                f"attn_scales={d['attn_scales']!r}: the residual Wan VAE has no "
                "attention outside the mid blocks; only [] is supported"
            )
        names = {f.name for f in dataclasses.fields(cls)}
        kwargs: dict[str, Any] = {
            k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if not k.startswith("_") and k in names
        }
        if kwargs.get("decoder_base_dim") is None:
            kwargs["decoder_base_dim"] = kwargs.get("base_dim", 96)
        kwargs.update(ours)
        cfg = cls(**kwargs)
        for key, ours_value in (
            ("scale_factor_spatial", cfg.spatial_compression),
            ("scale_factor_temporal", cfg.temporal_compression),
        ):
            if d.get(key) is not None and d[key] != ours_value:
                raise ConfigError(f"diffusers config {key}={d[key]} disagrees with the architecture ({ours_value})")
        return cfg


# ----------------------------------------------------------------------------------------
# Video Action Model: the action DiT branch and the VAM
# ----------------------------------------------------------------------------------------


@register
class TimeSamplerConfig:
    """Training flow-time sampler (tau0_jax.tasks.flow.sample_time). u = 0 data, u = 1 noise.

    kind: "uniform" U(0,1); "logit_normal" sigmoid(N(logit_mean, logit_std));
    "beta": π0's Beta(beta_a, beta_b) on the noise side, u = 1 − beta_max·(1 − x),
    x ~ Beta(beta_a, beta_b) (Beta(1.5, 1) favours noisy times). `shift` then applies
    Wan's shift σ' = s·σ / (1 + (s − 1)·σ) (1.0 = none).
    """

    kind: Literal["uniform", "logit_normal", "beta"] = "uniform"
    shift: float = 1.0
    logit_mean: float = 0.0
    logit_std: float = 1.0
    beta_a: float = 1.5
    beta_b: float = 1.0
    beta_max: float = 0.999


@register
class ActionConfig:
    """The DiT-style action branch: one block per video block (docs/design.md "Video Action Model").

    Width = num_attention_heads · attention_head_dim. Tokens: [state, a_1 .. a_H] with 1D
    RoPE positions 0..H (state at 0, flow time u = 0, output dropped)."""

    num_attention_heads: int = 14
    attention_head_dim: int = 64
    ffn_dim: int = 3584
    horizon: int = 30  # H_a: actions per chunk (the paper's deployment chunk)
    action_dim: int = 37  # A: unified padded action vector (tau0_jax.base.schema.ACTION_DIM)
    state_dim: int = 37  # S: unified padded state vector (tau0_jax.base.schema.STATE_DIM)
    freq_dim: int = 256
    eps: float = 1e-6
    rope_theta: float = 10000.0
    time: TimeSamplerConfig = dataclasses.field(
        default_factory=lambda: TimeSamplerConfig(kind="beta")
    )  # π0's Beta(1.5, 1)
    dtype: str = "float32"  # compute dtype; norms, softmax and time embedding stay fp32
    param_dtype: str = "float32"
    attention: Literal["xla", "blockwise", "cudnn", "pallas", "auto"] = "xla"  # tau0_jax.models.attention

    @property
    def dim(self) -> int:
        return self.num_attention_heads * self.attention_head_dim

    @classmethod
    def tau0_0p5b(cls) -> ActionConfig:
        """≈0.5 B parameters on the 30-block Wan2.2-TI2V-5B backbone (width 896)."""
        return cls()

    @classmethod
    def tiny(cls) -> ActionConfig:
        return cls(
            num_attention_heads=2, attention_head_dim=8, ffn_dim=32, horizon=8, action_dim=5, state_dim=4, freq_dim=16
        )


@register
class VAMConfig:
    """Video Action Model = Wan video branch + action branch (paper §4, Eq. 1).

    Training noise regimes (per sample, probabilities `regime_probs`, summing to 1):
      0 independent: u_z ~ video_time, u_a ~ action.time;
      1 action-only deployment: u_z = 1 (pure-noise future), u_a ~ action.time;
      2 clean future (LAR re-query): u_z = 0 on the future too, its video term masked;
      3 tied (rollout deployment, `inference.vam.sample_rollout`): u_z = u_a ~ action.time
        on the future frames.
    The first `n_context` latent frames are clean context (u = 0) in every regime.
    `regime_probs` has 4 entries in that order, or 3 (configs written before the tied
    regime; tied then has probability 0, and the config round-trips unchanged). The default
    keeps those 3, so existing runs resume unchanged; a run that deploys rollouts sets e.g.
    `regime_probs=(0.7,0.1,0.1,0.1)`.

    Condition dropout (for classifier-free guidance, `inference.guidance`): per sample and
    independently, the text is replaced by the unconditional text with probability
    `text_dropout` and the state token by the unconditional state with `state_dropout`.
    The unconditional text is the zero-length text: every row of the padded embedding is
    zero, as Wan's padding makes the rows after the last token (it is not umT5("") and not
    Wan's negative prompt). The unconditional state is state_mask = 0 everywhere (the
    action branch then sees zeros and an all-zero mask). Both 0 (off) by default; a
    checkpoint trained with both 0 refuses CFG.
    """

    kind: ClassVar[str] = "vam"  # the training task (tau0_jax.tasks.registry)

    video: WanConfig = dataclasses.field(default_factory=WanConfig.ti2v_5b)
    action: ActionConfig = dataclasses.field(default_factory=ActionConfig.tau0_0p5b)
    n_context: int = 3  # clean context latent frames (memory + current)
    future_frames: int = 5  # H_v
    regime_probs: tuple[float, ...] = (0.8, 0.1, 0.1)  # independent, u_z=1, u_z=0[, tied]
    video_time: TimeSamplerConfig = dataclasses.field(default_factory=lambda: TimeSamplerConfig(kind="logit_normal"))
    lambda_z: float = 1.0
    lambda_a: float = 1.0
    text_dropout: float = 0.0  # P(text -> the zero-length text) per sample (CFG)
    state_dropout: float = 0.0  # P(state -> no state, state_mask = 0) per sample (CFG)

    def __post_init__(self):
        for name in ("text_dropout", "state_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ConfigError(f"VAMConfig.{name} must be in [0, 1), got {getattr(self, name)}")
        if (
            len(self.regime_probs) not in (3, 4)
            or any(p < 0 for p in self.regime_probs)
            or abs(sum(self.regime_probs) - 1.0) > 1e-6
        ):
            raise ConfigError(
                f"VAMConfig.regime_probs must be 4 (or, as before the tied regime, 3) non-negative "
                f"numbers summing to 1 (independent, u_z=1, u_z=0, tied u_z=u_a), got {self.regime_probs}"
            )
        if self.n_context < 1 or self.future_frames < 1:
            raise ConfigError(
                f"VAMConfig: n_context ({self.n_context}) and future_frames ({self.future_frames}) must be >= 1"
            )

    @property
    def num_frames(self) -> int:
        return self.n_context + self.future_frames

    @classmethod
    def tau0_5p5b(cls) -> VAMConfig:
        """Wan2.2-TI2V-5B + the 0.5 B action branch conditioned on the current observation
        only (paper Eq. 1, F_θ(o_t, p, s_t): one clean context latent), H_v = 5, H_a = 30.
        Memory frames stay an option (`n_context` > 1); ACVS keeps its memory (Eq. 3).

        Regimes (independent 0.3, u_z = 1 0.5, clean future 0.1, tied 0.1): half the samples
        train the action-only regime that proposals and RCS run, a tenth the tied one of
        rollouts. In the closed-loop comparison (experiments/README.md, "Training regime
        mix") this mix scored 19/40 against the class default's 17/40 (drawer-open 16/20 vs
        11/20), nominally better, not separated at 40 episodes."""
        return cls(n_context=1, regime_probs=(0.3, 0.5, 0.1, 0.1))

    @classmethod
    def tiny(cls) -> VAMConfig:
        return cls(video=WanConfig.tiny(), action=ActionConfig.tiny(), n_context=2, future_frames=2)

    @classmethod
    def bench(cls) -> VAMConfig:
        """The DiT bench config (WanConfig.bench()) with a matching action branch."""
        return cls(
            video=WanConfig.bench(),
            action=ActionConfig(num_attention_heads=4, attention_head_dim=64, ffn_dim=1024),
            n_context=1,
            future_frames=5,
        )


# ----------------------------------------------------------------------------------------
# Action-Conditioned Video Simulator (paper §5)
# ----------------------------------------------------------------------------------------


@register
class RewardHeadConfig:
    """The ACVS reward head: a small flow-matching transformer over the H_a reward tokens.

    Reward layer i cross-attends to the output hidden states of video block `read_blocks[i]`
    (so the head has `len(read_blocks)` layers), with AdaLN from its own embedding of u_r.
    """

    width: int = 512
    num_heads: int = 8
    ffn_dim: int = 2048
    read_blocks: tuple[int, ...] = (9, 19, 29)  # video blocks (0-based) whose outputs it reads
    freq_dim: int = 256  # sinusoid width of the u_r time embedding
    eps: float = 1e-6

    @classmethod
    def tiny(cls) -> RewardHeadConfig:
        return cls(width=16, num_heads=2, ffn_dim=32, read_blocks=(0, 1), freq_dim=16)


@register
class ACVSConfig:
    """ACVS = the Wan backbone + action conditioning (ψ_D, ψ_6D) + a dense reward head.

    Frames: `n_context = memory_frames + 1` clean context latent frames (M memory frames and
    the current observation) followed by `future_frames` (H_v) noised future latent frames.
    The H_a-step action chunk is cut into H_v blocks of `actions_per_frame = H_a / H_v`
    consecutive actions, one per future latent frame (docs/design.md "Time geometry and latent
    encoding"; tau0_jax.configs.data.WindowGeometry cuts the training windows the same way).
    Training draws u_z (one per sample, on the future frames) and u_r independently.
    """

    kind: ClassVar[str] = "acvs"  # the training task (tau0_jax.tasks.registry)

    video: WanConfig = dataclasses.field(default_factory=WanConfig.ti2v_5b)
    reward: RewardHeadConfig = dataclasses.field(default_factory=RewardHeadConfig)
    memory_frames: int = 2  # M
    future_frames: int = 5  # H_v
    action_horizon: int = 30  # H_a
    action_dim: int = 37  # A, the unified padded action vector (tau0_jax.base.schema.ACTION_DIM)
    psi_d_hidden: int = 3072  # hidden width of ψ_D (block -> D, added to e)
    psi_6d_hidden: int = 3072  # hidden width of ψ_6D (block -> 6D, added to e0)
    lambda_z: float = 1.0
    lambda_r: float = 1.0
    video_time: TimeSamplerConfig = dataclasses.field(  # training u_z
        default_factory=lambda: TimeSamplerConfig(kind="logit_normal")
    )
    reward_time: TimeSamplerConfig = dataclasses.field(default_factory=TimeSamplerConfig)  # training u_r (uniform)
    sampling_shift: float = 5.0  # Wan's schedule shift for rollouts (video and reward jointly)

    @property
    def n_context(self) -> int:
        return self.memory_frames + 1

    @property
    def num_frames(self) -> int:
        return self.n_context + self.future_frames

    @property
    def actions_per_frame(self) -> int:
        """H_a / H_v; raises ConfigError when the horizon does not divide into the frames."""
        if self.future_frames <= 0 or self.action_horizon % self.future_frames:
            raise ConfigError(
                f"ACVSConfig: action_horizon={self.action_horizon} does not divide into "
                f"future_frames={self.future_frames} equal action blocks"
            )
        return self.action_horizon // self.future_frames

    @classmethod
    def tau0_5b(cls) -> ACVSConfig:
        return cls()

    @classmethod
    def tiny(cls) -> ACVSConfig:
        return cls(
            video=WanConfig.tiny(),
            reward=RewardHeadConfig.tiny(),
            memory_frames=1,
            future_frames=2,
            action_horizon=8,
            action_dim=3,
            psi_d_hidden=16,
            psi_6d_hidden=24,
        )


@register
class MLPConfig:
    """The two-layer MLP of tau0_jax.models.mlp (sharding tests, the smallest training task)."""

    kind: ClassVar[str] = "mlp"  # the training task (tau0_jax.tasks.registry)
    features: int = 16
    hidden: int = 32

    @classmethod
    def tiny(cls) -> MLPConfig:
        return cls()
