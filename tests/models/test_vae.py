"""Wan2.2 VAE: parity with diffusers' AutoencoderKLWan, causal chunking, sharding, input errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from tau0_jax.configs import VAEConfig, WanConfig
from tau0_jax.convert import vae as convert
from tau0_jax.models import params as P
from tau0_jax.models import sharding, vae

CFG = VAEConfig.tiny()


def diffusers_vae(cfg: VAEConfig, seed: int = 0):
    """diffusers' AutoencoderKLWan for `cfg`, random weights, norm gammas and biases randomised too."""
    from diffusers.models.autoencoders.autoencoder_kl_wan import AutoencoderKLWan

    torch.manual_seed(seed)
    model = AutoencoderKLWan(
        base_dim=cfg.base_dim,
        decoder_base_dim=cfg.decoder_base_dim,
        z_dim=cfg.z_dim,
        dim_mult=list(cfg.dim_mult),
        num_res_blocks=cfg.num_res_blocks,
        temperal_downsample=list(cfg.temperal_downsample),
        latents_mean=list(cfg.latents_mean),
        latents_std=list(cfg.latents_std),
        is_residual=True,
        in_channels=cfg.in_channels,
        out_channels=cfg.out_channels,
        patch_size=cfg.patch_size,
        scale_factor_spatial=16,
    ).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("gamma"):
                p.copy_(1.0 + 0.3 * torch.randn_like(p))
            elif name.endswith("bias"):
                p.copy_(0.1 * torch.randn_like(p))
    return model


@pytest.fixture(scope="module")
def reference():
    model = diffusers_vae(CFG)
    return model, convert.from_diffusers(model.state_dict(), CFG)


def _video(t, b=1, hw=(64, 64), seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (b, t, *hw, 3)).astype(np.float32)


def _to_torch(x):  # [B, T, H, W, C] -> [B, C, T, H, W]
    return torch.from_numpy(np.ascontiguousarray(np.moveaxis(x, -1, 1)))


def _from_torch(x):
    return np.moveaxis(x.numpy(), 1, -1)


@pytest.mark.parametrize("t", [1, 5, 9])
def test_parity_with_diffusers(reference, t):
    model, params = reference
    video = _video(t, seed=t)
    mean = torch.tensor(CFG.latents_mean).view(1, -1, 1, 1, 1)
    std = torch.tensor(CFG.latents_std).view(1, -1, 1, 1, 1)
    with torch.no_grad():
        mu = model.encode(_to_torch(video)).latent_dist.mean
        want_z = _from_torch((mu - mean) / std)
        want_video = _from_torch(model.decode(mu).sample)  # diffusers decodes un-normalised latents

    z = np.asarray(vae.encode(CFG, params, jnp.asarray(video)))
    assert z.shape == (1, 1 + (t - 1) // 4, 4, 4, CFG.z_dim) == want_z.shape
    assert np.abs(z - want_z).max() <= 1e-4 * np.abs(want_z).max()

    out = np.asarray(vae.decode(CFG, params, jnp.asarray(want_z)))
    assert out.shape == video.shape == want_video.shape
    assert np.mean(np.abs(want_video) < 1) > 0.5  # mostly unclamped: the comparison is not trivial
    assert np.abs(out - want_video).max() <= 1e-4 * np.abs(want_video).max()
    assert out.min() >= -1 and out.max() <= 1


def test_chunked_equals_one_shot(reference):
    _, params = reference
    video = jnp.asarray(_video(9, seed=3))
    z = vae.encode(CFG, params, video)
    z1 = vae.encode(CFG, params, video, chunked=False)
    np.testing.assert_allclose(z, z1, atol=1e-5 * float(jnp.abs(z1).max()))
    v = vae.decode(CFG, params, z)
    v1 = vae.decode(CFG, params, z, chunked=False)
    np.testing.assert_allclose(v, v1, atol=1e-5)


def test_streaming_equals_whole_clip(reference):
    _, params = reference
    video = jnp.asarray(_video(9, seed=4))
    first, state = vae.encode_stream(CFG, params, video[:, :5])
    more, state = vae.encode_stream(CFG, params, video[:, 5:], state)
    whole = vae.encode(CFG, params, video)
    np.testing.assert_allclose(jnp.concatenate([first, more], 1), whole, atol=1e-5 * float(jnp.abs(whole).max()))
    with pytest.raises(vae.VAEInputError, match="multiple of 4"):
        vae.encode_stream(CFG, params, video[:, :3], state)


def test_batch_sharded_encode_equals_unsharded(reference):
    _, params = reference
    video = _video(5, b=2, seed=5)
    mesh = sharding.make_mesh(sharding.MeshConfig(data=2, fsdp=1, tensor=1))
    fn = jax.jit(lambda p, v: vae.encode(CFG, p, v))
    x = jax.device_put(video, sharding.batch_sharding(mesh, 5))
    with sharding.use_mesh(mesh):
        sharded = fn(params, x)
    assert len(sharded.sharding.device_set) == 2 and sharded.sharding.spec[0] is not None
    # per-example reference: the shape the parity test already compiled
    unsharded = np.concatenate([vae.encode(CFG, params, jnp.asarray(video[i : i + 1])) for i in range(2)])
    np.testing.assert_allclose(sharded, unsharded, atol=1e-6)


@pytest.mark.parametrize(
    "shape,dtype,scale,match",
    [
        ((1, 6, 64, 64, 3), np.float32, 1, "T=6 frames"),
        ((1, 5, 40, 64, 3), np.float32, 1, "40x64"),
        ((1, 5, 64, 64, 4), np.float32, 1, "4 channels"),
        ((5, 64, 64, 3), np.float32, 1, "must be"),
        ((1, 5, 64, 64, 3), np.float32, 255, "values reach"),
        ((1, 5, 64, 64, 3), np.uint8, 1, "dtype uint8"),
    ],
)
def test_bad_video_is_rejected(reference, shape, dtype, scale, match):
    _, params = reference
    video = (np.random.default_rng(0).uniform(0, 1, shape) * scale).astype(dtype)
    with pytest.raises(vae.VAEInputError, match=match):
        vae.encode(CFG, params, video)


def test_bad_latents_are_rejected(reference):
    _, params = reference
    with pytest.raises(vae.VAEInputError, match=f"{CFG.z_dim}"):
        vae.decode(CFG, params, jnp.zeros((1, 2, 4, 4, CFG.z_dim + 1)))


def test_wan22_param_count_matches_diffusers_meta():
    from diffusers.models.autoencoders.autoencoder_kl_wan import AutoencoderKLWan

    cfg = VAEConfig.wan22()
    with torch.device("meta"):
        model = AutoencoderKLWan(
            base_dim=cfg.base_dim,
            decoder_base_dim=cfg.decoder_base_dim,
            z_dim=cfg.z_dim,
            is_residual=True,
            in_channels=12,
            out_channels=12,
            patch_size=2,
            temperal_downsample=list(cfg.temperal_downsample),
            latents_mean=list(cfg.latents_mean),
            latents_std=list(cfg.latents_std),
            scale_factor_spatial=16,
        )
    theirs = sum(p.numel() for p in model.parameters())
    ours = P.count(P.abstract_params(vae.init_boxed, cfg))
    assert ours == theirs == 704_688_668


def test_tiny_feeds_tiny_dit():
    assert CFG.z_dim == WanConfig.tiny().in_channels
    assert (CFG.spatial_compression, CFG.temporal_compression) == (16, 4)
    assert (VAEConfig.wan22().spatial_compression, VAEConfig.wan22().temporal_compression) == (16, 4)


def test_wan22_shapes_without_allocating():
    cfg = VAEConfig.wan22()
    abstract = P.abstract_params(vae.init_boxed, cfg)
    video = jax.ShapeDtypeStruct((2, 9, 128, 160, 3), jnp.float32)
    z = jax.eval_shape(lambda p, v: vae.encode(cfg, p, v), abstract, video)
    assert z.shape == (2, 3, 8, 10, 48)
    out = jax.eval_shape(lambda p, l: vae.decode(cfg, p, l), abstract, z)
    assert out.shape == (2, 9, 128, 160, 3)
