"""The Wan2.2 VAE (diffusers' `AutoencoderKLWan(is_residual=True, patch_size=2)`) in JAX.

Channels-last throughout: video `[B, T, H, W, 3]` in [-1, 1], latents `[B, T', H/16, W/16, z]`
with `T' = 1 + (T-1)/4`.

How the causal evaluation works
-------------------------------
Every temporal convolution is causal: kernel 3 in time with 2 frames of padding in front.
Wan evaluates the encoder on the first frame alone and then on 4 frames at a time (the
decoder: one latent frame at a time), carrying for each causal conv the last 2 frames of its
*input* (the "feature cache", `CACHE_T = 2`). Here the cache is a Flax variable collection
`'cache'`: each causal conv keeps `[B, 2, h, w, C_in]`, initialised to zeros (which is exactly
the causal zero padding), and every call replaces it with the last 2 frames of
`concat(cache, input)`. The two resampling convs keep their own state:

- temporal downsample (kernel 3, stride 2, no padding): the first segment passes its first
  frame through unconvolved and convolves the rest; later segments convolve
  `concat(last frame of the previous segment, segment)`.
- temporal upsample (kernel 3 -> 2·C channels interleaved into 2 frames): the first latent
  frame is not doubled and is *not* seen by the temporal conv; later frames are convolved
  causally with zero history before them.

A module call processes one segment; `first=True` marks the segment that starts the clip.
A first segment may hold any `1 + 4k` frames (a later one `4m`), so the whole clip in one
call (`chunked=False`, "one-shot") and the chunked scan (first frame, then `lax.scan` over
4-frame chunks) compute the same function; the test checks that equality, and the parity
test checks the chunked path against diffusers' own chunk loop.

Encode returns the normalised posterior mean `(mu - latents_mean) / latents_std`; decode
takes normalised latents, undoes the normalisation and clamps the video to [-1, 1].
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import jax
import jax.core
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from tau0_jax.configs import VAEConfig
from tau0_jax.models import params as P
from tau0_jax.models.attention import attention
from tau0_jax.models.layers import dtype_of
from tau0_jax.models.sharding import constrain

CACHE_T = 2  # frames of history a causal conv carries between segments

_CONV3D = ("conv_kernel", "conv_kernel", "conv_kernel", "conv_in", "conv_out")
_CONV2D = ("conv_kernel", "conv_kernel", "conv_in", "conv_out")
_DENSE = ("conv_in", "conv_out")
_VIDEO_AXES = ("activation_batch", None, None, None, None)


class VAEInputError(ValueError):
    """Bad input to encode/decode; the message names what is wrong."""


# ----------------------------------------------------------------------------------------
# Pure tensor rearrangements (channels-last versions of diffusers' functions)
# ----------------------------------------------------------------------------------------


def patchify(x: jax.Array, p: int) -> jax.Array:
    """[B, T, H, W, C] -> [B, T, H/p, W/p, C·p·p], channel index = (c, w-offset, h-offset)
    with the h-offset fastest (diffusers/Wan `b c f (h q) (w r) -> b (c r q) f h w`)."""
    b, t, h, w, c = x.shape
    x = x.reshape(b, t, h // p, p, w // p, p, c)  # b t h q w r c
    x = x.transpose(0, 1, 2, 4, 6, 5, 3)  # b t h w c r q
    return x.reshape(b, t, h // p, w // p, c * p * p)


def unpatchify(x: jax.Array, p: int) -> jax.Array:
    """Inverse of `patchify`."""
    b, t, h, w, cpp = x.shape
    c = cpp // (p * p)
    x = x.reshape(b, t, h, w, c, p, p)  # b t h w c r q
    x = x.transpose(0, 1, 2, 6, 3, 5, 4)  # b t h q w r c
    return x.reshape(b, t, h * p, w * p, c)


def avg_down(x: jax.Array, out_channels: int, factor_t: int, factor_s: int) -> jax.Array:
    """diffusers `AvgDown3D`: the parameter-free shortcut of a residual down block.

    Front-pads time to a multiple of `factor_t`, folds each (t, h, w) neighbourhood into
    channels as (c, dt, dh, dw) and averages consecutive groups of `C·f/out` channels.
    """
    pad_t = (factor_t - x.shape[1] % factor_t) % factor_t
    x = jnp.pad(x, ((0, 0), (pad_t, 0), (0, 0), (0, 0), (0, 0)))
    b, t, h, w, c = x.shape
    ft, fs = factor_t, factor_s
    x = x.reshape(b, t // ft, ft, h // fs, fs, w // fs, fs, c)
    x = x.transpose(0, 1, 3, 5, 7, 2, 4, 6)  # b t h w c dt dh dw
    factor = ft * fs * fs
    x = x.reshape(b, t // ft, h // fs, w // fs, out_channels, c * factor // out_channels)
    return x.mean(axis=-1)


def dup_up(x: jax.Array, out_channels: int, factor_t: int, factor_s: int, first: bool) -> jax.Array:
    """diffusers `DupUp3D`: the parameter-free shortcut of a residual up block.

    Repeats every channel `out·f/C` times, unfolds (out, dt, dh, dw) into space-time and, on
    the clip's first segment, drops the `factor_t - 1` leading frames (the first latent
    frame is not doubled in time).
    """
    b, t, h, w, c = x.shape
    ft, fs = factor_t, factor_s
    x = jnp.repeat(x, out_channels * ft * fs * fs // c, axis=-1)
    x = x.reshape(b, t, h, w, out_channels, ft, fs, fs)
    x = x.transpose(0, 1, 5, 2, 6, 3, 7, 4)  # b t dt h dh w dw out
    x = x.reshape(b, t * ft, h * fs, w * fs, out_channels)
    return x[:, ft - 1 :] if first else x


def rms_norm(x: jax.Array, gamma: jax.Array) -> jax.Array:
    """Wan `RMS_norm`: F.normalize over channels (eps 1e-12) times sqrt(C) times gamma, in fp32."""
    xf = x.astype(jnp.float32)
    norm = jnp.sqrt(jnp.sum(xf * xf, axis=-1, keepdims=True))
    y = xf / jnp.maximum(norm, 1e-12) * (x.shape[-1] ** 0.5) * gamma.astype(jnp.float32)
    return y.astype(x.dtype)


# ----------------------------------------------------------------------------------------
# Layers
# ----------------------------------------------------------------------------------------


def _conv(x, kernel, bias, stride, padding):
    nd = kernel.ndim - 2
    spec = ("NDHWC", "DHWIO", "NDHWC") if nd == 3 else ("NHWC", "HWIO", "NHWC")
    y = jax.lax.conv_general_dilated(x, kernel.astype(x.dtype), stride, padding, dimension_numbers=spec)
    return y + bias.astype(y.dtype)


class CausalConv3d(nn.Module):
    """diffusers `WanCausalConv3d` with spatial 'same' padding and a `CACHE_T`-frame cache."""

    features: int
    kernel_size: tuple[int, int, int] = (3, 3, 3)
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):  # x: [B, T, H, W, C_in] -> [B, T, H, W, features]
        kt, kh, kw = self.kernel_size
        kernel = self.param(
            "kernel",
            nn.with_logical_partitioning(nn.initializers.lecun_normal(), _CONV3D),
            (kt, kh, kw, x.shape[-1], self.features),
            unbox=True,
        )
        bias = self.param(
            "bias", nn.with_logical_partitioning(nn.initializers.zeros, ("conv_out",)), (self.features,), unbox=True
        )
        if kt > 1:
            cache = self.variable("cache", "frames", jnp.zeros, (x.shape[0], kt - 1, *x.shape[2:]), x.dtype)
            x = jnp.concatenate([cache.value, x], axis=1)
            cache.value = x[:, -(kt - 1) :]
        pad = [(0, 0), (kh // 2, kh // 2), (kw // 2, kw // 2)]
        return _conv(x, kernel, bias, (1, 1, 1), pad)


class Conv2d(nn.Module):
    """A per-frame 2D conv (the resampling convs), kernel [kh, kw, C_in, C_out]."""

    features: int
    stride: int = 1
    padding: Sequence[tuple[int, int]] = ((1, 1), (1, 1))
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):  # x: [B, T, H, W, C]
        kernel = self.param(
            "kernel",
            nn.with_logical_partitioning(nn.initializers.lecun_normal(), _CONV2D),
            (3, 3, x.shape[-1], self.features),
            unbox=True,
        )
        bias = self.param(
            "bias", nn.with_logical_partitioning(nn.initializers.zeros, ("conv_out",)), (self.features,), unbox=True
        )
        b, t = x.shape[:2]
        y = _conv(x.reshape(b * t, *x.shape[2:]), kernel, bias, (self.stride,) * 2, list(self.padding))
        return y.reshape(b, t, *y.shape[1:])


class Dense(nn.Module):
    """A 1x1 conv over channels (the attention projections), kernel [C_in, C_out]."""

    features: int

    @nn.compact
    def __call__(self, x):
        kernel = self.param(
            "kernel",
            nn.with_logical_partitioning(nn.initializers.lecun_normal(), _DENSE),
            (x.shape[-1], self.features),
            unbox=True,
        )
        bias = self.param(
            "bias", nn.with_logical_partitioning(nn.initializers.zeros, ("conv_out",)), (self.features,), unbox=True
        )
        return x @ kernel.astype(x.dtype) + bias.astype(x.dtype)


class RMSNorm(nn.Module):
    @nn.compact
    def __call__(self, x):
        gamma = self.param(
            "gamma", nn.with_logical_partitioning(nn.initializers.ones, ("norm",)), (x.shape[-1],), unbox=True
        )
        return rms_norm(x, gamma)


class ResidualBlock(nn.Module):
    """norm1 -> SiLU -> conv1 -> norm2 -> SiLU -> conv2, plus a 1x1x1 conv shortcut when widths differ."""

    out_dim: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        h = (
            x
            if x.shape[-1] == self.out_dim
            else CausalConv3d(self.out_dim, (1, 1, 1), self.dtype, name="conv_shortcut")(x)
        )
        x = CausalConv3d(self.out_dim, dtype=self.dtype, name="conv1")(nn.silu(RMSNorm(name="norm1")(x)))
        x = CausalConv3d(self.out_dim, dtype=self.dtype, name="conv2")(nn.silu(RMSNorm(name="norm2")(x)))
        return x + h


class AttentionBlock(nn.Module):
    """Single-head self-attention over the H·W positions of each frame, one head of width C
    through `tau0_jax.models.attention` with kernel `attention` (fp32 logits and softmax)."""

    attention: str = "xla"

    @nn.compact
    def __call__(self, x):  # [B, T, H, W, C]
        b, t, h, w, c = x.shape
        y = RMSNorm(name="norm")(x).reshape(b * t, h * w, c)
        qkv = Dense(3 * c, name="to_qkv")(y)
        q, k, v = (z[:, :, None, :] for z in jnp.split(qkv, 3, axis=-1))  # [BT, HW, 1, C] each
        y = attention(q, k, v, impl=self.attention).reshape(b * t, h * w, c)
        y = Dense(c, name="proj")(y)
        return y.reshape(b, t, h, w, c) + x


class MidBlock(nn.Module):
    """resnet -> attention -> resnet at constant width."""

    dtype: Any = jnp.float32
    attention: str = "xla"

    @nn.compact
    def __call__(self, x):
        dim = x.shape[-1]
        x = ResidualBlock(dim, self.dtype, name="resnets_0")(x)
        x = AttentionBlock(self.attention, name="attentions_0")(x)
        return ResidualBlock(dim, self.dtype, name="resnets_1")(x)


class TemporalConv(nn.Module):
    """A (3,1,1) conv over exactly the frames given: no padding, stride `stride` in time.
    Fewer than 3 frames give an empty result (the parameters still exist)."""

    features: int
    stride: int = 1
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):  # [B, T, H, W, C] -> [B, (T-3)//stride + 1, H, W, features]
        kernel = self.param(
            "kernel",
            nn.with_logical_partitioning(nn.initializers.lecun_normal(), _CONV3D),
            (3, 1, 1, x.shape[-1], self.features),
            unbox=True,
        )
        bias = self.param(
            "bias", nn.with_logical_partitioning(nn.initializers.zeros, ("conv_out",)), (self.features,), unbox=True
        )
        if x.shape[1] < 3:
            return jnp.zeros((x.shape[0], 0, *x.shape[2:4], self.features), x.dtype)
        return _conv(x, kernel, bias, (self.stride, 1, 1), [(0, 0), (0, 0), (0, 0)])


class Downsample(nn.Module):
    """diffusers `WanResample` downsample2d/3d: zero pad bottom/right by 1, 3x3 stride-2 conv
    per frame; then (3d) the stride-2 temporal conv. The first segment passes its first
    frame through and convolves windows starting at frames 0, 2, ...; a later segment
    convolves `concat(last frame of the previous segment, segment)`."""

    temporal: bool
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, first: bool):  # [B, T, H, W, C] -> [B, T', H/2, W/2, C]
        dim = x.shape[-1]
        x = Conv2d(dim, stride=2, padding=((0, 1), (0, 1)), dtype=self.dtype, name="resample")(x)
        if not self.temporal:
            return x
        last = self.variable("cache", "last_frame", jnp.zeros, (x.shape[0], 1, *x.shape[2:]), x.dtype)
        head, body = (x[:, :1], x) if first else (x[:, :0], jnp.concatenate([last.value, x], axis=1))
        last.value = x[:, -1:]
        y = TemporalConv(dim, stride=2, dtype=self.dtype, name="time_conv")(body)
        return jnp.concatenate([head, y], axis=1)


class Upsample(nn.Module):
    """diffusers `WanResample` upsample2d/3d: (3d) a causal temporal conv to 2·C channels
    read as 2 frames (frame 2t+j = channel block j of t), skipped for the clip's first
    frame, which it never sees; then nearest 2x in space and a 3x3 conv, per frame."""

    temporal: bool
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, first: bool):  # [B, T, H, W, C] -> [B, T', 2H, 2W, C]
        b, _, h, w, dim = x.shape
        if self.temporal:
            history = self.variable("cache", "frames", jnp.zeros, (b, CACHE_T, h, w, dim), x.dtype)
            head, rest = (x[:, :1], x[:, 1:]) if first else (x[:, :0], x)
            body = jnp.concatenate([history.value, rest], axis=1)
            history.value = body[:, -CACHE_T:]
            y = TemporalConv(2 * dim, dtype=self.dtype, name="time_conv")(body)  # [B, n, H, W, 2C]
            n = y.shape[1]
            y = y.reshape(b, n, h, w, 2, dim).transpose(0, 1, 4, 2, 3, 5).reshape(b, 2 * n, h, w, dim)
            x = jnp.concatenate([head, y], axis=1)
        x = jnp.repeat(jnp.repeat(x, 2, axis=2), 2, axis=3)  # nearest-exact at scale 2
        return Conv2d(dim, dtype=self.dtype, name="resample")(x)


class ResidualDownBlock(nn.Module):
    """diffusers `WanResidualDownBlock`: resnets (+ downsample) plus the `avg_down` shortcut."""

    out_dim: int
    num_res_blocks: int
    temporal: bool
    down: bool
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, first: bool):
        shortcut = avg_down(x, self.out_dim, 2 if self.temporal else 1, 2 if self.down else 1)
        for j in range(self.num_res_blocks):
            x = ResidualBlock(self.out_dim, self.dtype, name=f"resnets_{j}")(x)
        if self.down:
            x = Downsample(self.temporal, self.dtype, name="downsampler")(x, first)
        return x + shortcut


class ResidualUpBlock(nn.Module):
    """diffusers `WanResidualUpBlock`: num_res_blocks+1 resnets (+ upsample) plus the `dup_up` shortcut."""

    out_dim: int
    num_res_blocks: int
    temporal: bool
    up: bool
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, first: bool):
        shortcut = dup_up(x, self.out_dim, 2 if self.temporal else 1, 2, first) if self.up else None
        for j in range(self.num_res_blocks + 1):
            x = ResidualBlock(self.out_dim, self.dtype, name=f"resnets_{j}")(x)
        if not self.up:
            return x
        return Upsample(self.temporal, self.dtype, name="upsampler")(x, first) + shortcut


class Encoder(nn.Module):
    """Patchified video [B, T, H/p, W/p, C·p²] -> [B, T', H/16, W/16, 2z] (before quant_conv)."""

    cfg: VAEConfig

    @nn.compact
    def __call__(self, x, first: bool):
        cfg, dt = self.cfg, dtype_of(self.cfg.dtype)
        dims = [cfg.base_dim * m for m in (1, *cfg.dim_mult)]
        n = len(cfg.dim_mult)
        x = CausalConv3d(dims[0], dtype=dt, name="conv_in")(x)
        for i in range(n):
            down = i < n - 1
            x = ResidualDownBlock(
                dims[i + 1],
                cfg.num_res_blocks,
                temporal=down and cfg.temperal_downsample[i],
                down=down,
                dtype=dt,
                name=f"down_blocks_{i}",
            )(x, first)
        x = MidBlock(dt, cfg.attention, name="mid_block")(x)
        x = nn.silu(RMSNorm(name="norm_out")(x))
        return CausalConv3d(2 * cfg.z_dim, dtype=dt, name="conv_out")(x)


class Decoder(nn.Module):
    """Latents [B, T', h, w, z] (after post_quant_conv) -> patchified video [B, T, 2^(n-1)·h, ., C·p²]."""

    cfg: VAEConfig

    @nn.compact
    def __call__(self, x, first: bool):
        cfg, dt = self.cfg, dtype_of(self.cfg.dtype)
        dims = [cfg.decoder_base_dim * m for m in (cfg.dim_mult[-1], *cfg.dim_mult[::-1])]
        temporal_up = cfg.temperal_downsample[::-1]
        n = len(cfg.dim_mult)
        x = CausalConv3d(dims[0], dtype=dt, name="conv_in")(x)
        x = MidBlock(dt, cfg.attention, name="mid_block")(x)
        for i in range(n):
            up = i < n - 1
            x = ResidualUpBlock(
                dims[i + 1], cfg.num_res_blocks, temporal=up and temporal_up[i], up=up, dtype=dt, name=f"up_blocks_{i}"
            )(x, first)
        x = nn.silu(RMSNorm(name="norm_out")(x))
        return CausalConv3d(cfg.out_channels, dtype=dt, name="conv_out")(x)


class WanVAE(nn.Module):
    """encoder + quant_conv, post_quant_conv + decoder; each method processes one segment."""

    cfg: VAEConfig

    def setup(self):
        dt = dtype_of(self.cfg.dtype)
        self.encoder = Encoder(self.cfg)
        self.quant_conv = CausalConv3d(2 * self.cfg.z_dim, (1, 1, 1), dt)
        self.post_quant_conv = CausalConv3d(self.cfg.z_dim, (1, 1, 1), dt)
        self.decoder = Decoder(self.cfg)

    def encode_segment(self, x, first: bool):  # [B, T, H/p, W/p, C·p²] -> [B, T', h, w, 2z]
        return self.quant_conv(self.encoder(x, first))

    def decode_segment(self, z, first: bool):  # [B, T', h, w, z] -> [B, T, H/p, W/p, C·p²]
        return self.decoder(self.post_quant_conv(z), first)

    def __call__(self, x, z):  # used by init only
        return self.encode_segment(x, True), self.decode_segment(z, True)


# ----------------------------------------------------------------------------------------
# Parameters
# ----------------------------------------------------------------------------------------


def _flax_init(cfg: VAEConfig, rng: jax.Array):
    s = 2 ** (len(cfg.dim_mult) - 1)  # patchified pixels per latent cell
    x = jnp.zeros((1, 1, s, s, cfg.in_channels), dtype_of(cfg.dtype))
    z = jnp.zeros((1, 1, 1, 1, cfg.z_dim), dtype_of(cfg.dtype))
    return WanVAE(cfg).init(rng, x, z)["params"]


def _is_box(x) -> bool:
    return isinstance(x, nn.Partitioned)


def init_boxed(cfg: VAEConfig, rng: jax.Array):
    """Params boxed with logical axis names (shapes do not depend on the clip size).

    Kernels ~ N(0, 1/fan_in) (fan_in: every axis but the output one), biases 0, RMS-norm
    gammas 1. The structure comes from tracing the Flax modules (`jax.eval_shape`, nothing
    computed); all kernels are slices of one normal draw, because XLA:CPU takes minutes to
    compile ~150 separate threefry draws.
    """
    boxed = jax.eval_shape(functools.partial(_flax_init, cfg), rng)
    flat, treedef = jax.tree_util.tree_flatten_with_path(boxed, is_leaf=_is_box)
    sizes = [int(np.prod(box.value.shape)) for path, box in flat if path[-1].key == "kernel"]
    noise = jax.random.normal(rng, (sum(sizes),), jnp.float32)
    values, offset = [], 0
    for path, box in flat:
        shape, dtype = box.value.shape, box.value.dtype
        if path[-1].key == "kernel":
            n = int(np.prod(shape))
            value = noise[offset : offset + n].reshape(shape) / np.sqrt(np.prod(shape[:-1]))
            offset += n
        else:
            value = (jnp.ones if path[-1].key == "gamma" else jnp.zeros)(shape)
        values.append(box.replace_boxed(value.astype(dtype)))
    return jax.tree_util.tree_unflatten(treedef, values)


_init_jit = jax.jit(init_boxed, static_argnums=0)


def init_params(cfg: VAEConfig, rng: jax.Array):
    return P.unbox(_init_jit(cfg, rng))


# ----------------------------------------------------------------------------------------
# Input checks
# ----------------------------------------------------------------------------------------


def check_video(cfg: VAEConfig, video: Any, *, first: bool = True) -> None:
    """Raise `VAEInputError` naming what is wrong with a video batch for `encode`.

    Shape rules always; the value range only for concrete (non-traced) arrays.
    """
    shape: tuple[int, ...] = tuple(getattr(video, "shape", ()))
    c = cfg.video_channels
    if len(shape) != 5:
        raise VAEInputError(f"video must be [B, T, H, W, {c}] (channels-last), got shape {shape}")
    _, t, h, w, ch = shape
    if ch != c:
        raise VAEInputError(f"video has {ch} channels (shape {shape}); the VAE takes {c} (RGB, channels-last)")
    tc = cfg.temporal_compression
    if first and (t - 1) % tc:
        raise VAEInputError(
            f"video has T={t} frames; the Wan VAE needs T = 1 + {tc}k "
            f"(e.g. {1 + tc * ((t - 1) // tc)} or {1 + tc * ((t - 1) // tc + 1)})"
        )
    if not first and (t == 0 or t % tc):
        raise VAEInputError(f"a continuation segment has T={t} frames; it needs a positive multiple of {tc}")
    s = cfg.spatial_compression
    if h % s or w % s:
        raise VAEInputError(f"video is {h}x{w} (HxW); both must be multiples of {s}")
    dtype = jnp.dtype(getattr(video, "dtype", np.float32))
    if not jnp.issubdtype(dtype, jnp.floating):
        raise VAEInputError(f"video has dtype {dtype}; pass floats in [-1, 1] (e.g. uint8 / 127.5 - 1)")
    if not isinstance(video, jax.core.Tracer) and np.prod(shape) > 0:
        peak = float(jnp.max(jnp.abs(jnp.asarray(video))))
        if not np.isfinite(peak) or peak > cfg.max_abs_input:
            raise VAEInputError(
                f"video values reach |x| = {peak:.4g}; the VAE expects pixels in [-1, 1] "
                f"(limit {cfg.max_abs_input}); was it passed in [0, 255]?"
            )


def check_latents(cfg: VAEConfig, latents: Any) -> None:
    shape = tuple(getattr(latents, "shape", ()))
    if len(shape) != 5 or shape[-1] != cfg.z_dim or shape[1] < 1:
        raise VAEInputError(
            f"latents must be [B, T', h, w, {cfg.z_dim}] (channels-last) with T' >= 1, got shape {shape}"
        )


# ----------------------------------------------------------------------------------------
# Encode / decode
# ----------------------------------------------------------------------------------------


def _stats(cfg: VAEConfig):
    return (jnp.asarray(cfg.latents_mean, jnp.float32), jnp.asarray(cfg.latents_std, jnp.float32))


def _run_chunks(step, state, x: jax.Array, chunk: int):
    """`lax.scan` `step(state, x_chunk) -> (state, y_chunk)` over time chunks of `x` [B, T, ...];
    returns (state, y concatenated over time)."""
    b, t = x.shape[:2]
    n = t // chunk
    xs = jnp.moveaxis(x.reshape(b, n, chunk, *x.shape[2:]), 1, 0)  # [n, B, chunk, ...]
    state, ys = jax.lax.scan(step, state, xs)  # ys: [n, B, chunk', ...]
    ys = jnp.moveaxis(ys, 0, 1)
    return state, ys.reshape(b, n * ys.shape[2], *ys.shape[3:])


def _segment_fn(cfg: VAEConfig, params, method):
    model = WanVAE(cfg)

    def apply(state, x, first):
        out, new_state = model.apply({"params": params, **(state or {})}, x, first, method=method, mutable=["cache"])
        return out, dict(new_state)

    return apply


def _encode_impl(cfg: VAEConfig, params, video, state, chunked: bool):
    apply = _segment_fn(cfg, params, WanVAE.encode_segment)
    x = patchify(constrain(video.astype(dtype_of(cfg.dtype)), _VIDEO_AXES), cfg.patch_size)
    tc = cfg.temporal_compression
    if state is None:  # the clip starts here: first frame alone (or, one-shot, the whole clip)
        if not chunked:
            h, state = apply(None, x, True)
            return h, state
        h, state = apply(None, x[:, :1], True)
        x = x[:, 1:]
    else:
        h = None
    if x.shape[1]:

        def step(carry, chunk):
            out, carry = apply(carry, constrain(chunk, _VIDEO_AXES), False)
            return carry, out

        state, rest = _run_chunks(step, state, x, tc)
        h = rest if h is None else jnp.concatenate([h, rest], axis=1)
    if h is None:
        raise VAEInputError(f"a continuation segment has no frames; it needs a positive multiple of {tc}")
    return h, state


def _normalise(cfg: VAEConfig, h: jax.Array) -> jax.Array:
    mean, std = _stats(cfg)
    mu = h[..., : cfg.z_dim].astype(jnp.float32)  # posterior mean; [..., z:] is log-variance
    return constrain((mu - mean) / std, _VIDEO_AXES)


@functools.partial(jax.jit, static_argnums=(0, 4))
def _encode_jit(cfg: VAEConfig, params, video, state, chunked: bool):
    h, state = _encode_impl(cfg, params, video, state, chunked)
    return _normalise(cfg, h), state


def encode(cfg: VAEConfig, params, video: jax.Array, *, chunked: bool = True) -> jax.Array:
    """Video [B, T, H, W, 3] in [-1, 1], T = 1 + 4k -> normalised latent mean
    [B, 1 + (T-1)/4, H/16, W/16, z] (fp32).

    `chunked=True` (default) runs Wan's causal chunking: the first frame alone, then a
    `lax.scan` over 4-frame chunks carrying the feature cache, so activation memory does not
    grow with T. `chunked=False` runs the whole clip as one segment (same result, more
    memory). Jit-able (shape checks run at trace time, the value-range check only on
    concrete inputs) and batch-parallel: shard `video` over the batch and the result is.
    """
    check_video(cfg, video)
    latents, _ = _encode_jit(cfg, params, video, None, chunked)
    return latents


def encode_stream(cfg: VAEConfig, params, frames: jax.Array, state: dict | None = None):
    """Streaming encode for long episodes / a live camera: `(latents, state)`.

    Start with `state=None` and `1 + 4k` frames, then pass the returned state with each
    further `4m` frames; the concatenated latents equal `encode` of the whole clip.
    """
    check_video(cfg, frames, first=state is None)
    return _encode_jit(cfg, params, frames, state, True)


@functools.partial(jax.jit, static_argnums=(0, 3))
def _decode_jit(cfg: VAEConfig, params, latents, chunked: bool):
    mean, std = _stats(cfg)
    z = constrain((latents.astype(jnp.float32) * std + mean).astype(dtype_of(cfg.dtype)), _VIDEO_AXES)
    apply = _segment_fn(cfg, params, WanVAE.decode_segment)
    if not chunked:
        out, _ = apply(None, z, True)
    else:
        out, state = apply(None, z[:, :1], True)
        if z.shape[1] > 1:

            def step(carry, frame):
                y, carry = apply(carry, constrain(frame, _VIDEO_AXES), False)
                return carry, y

            _, rest = _run_chunks(step, state, z[:, 1:], 1)
            out = jnp.concatenate([out, rest], axis=1)
    video = unpatchify(out.astype(jnp.float32), cfg.patch_size)
    return constrain(jnp.clip(video, -1.0, 1.0), _VIDEO_AXES)


def decode(cfg: VAEConfig, params, latents: jax.Array, *, chunked: bool = True) -> jax.Array:
    """Normalised latents [B, T', h, w, z] -> video [B, 1 + 4(T'-1), 16h, 16w, 3] clamped to
    [-1, 1] (fp32). `chunked=True` decodes one latent frame per `lax.scan` step."""
    check_latents(cfg, latents)
    return _decode_jit(cfg, params, latents, chunked)
