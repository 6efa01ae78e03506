"""Encoding: the streamed, batch-padded, mesh-sharded VAE path equals whole-clip `vae.encode`."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from data_pipeline import encode, synthetic


def test_pixel_pool_encoder_is_causal_with_the_vae_grouping():
    rng = np.random.default_rng(0)
    video = rng.integers(0, 256, (2, 9, 32, 48, 3), dtype=np.uint8)
    z = encode.PixelPoolEncoder(z_dim=8)(video)
    assert z.shape == (2, 3, 2, 3, 8)
    x = video.astype(np.float32) / 127.5 - 1
    np.testing.assert_allclose(z[0, 0, 0, 0, :3], x[0, 0, :16, :16].mean((0, 1)), rtol=1e-5)
    np.testing.assert_allclose(z[0, 2, 1, 2, :3], x[0, 5:9, 16:32, 32:48].mean((0, 1, 2)), rtol=1e-5)
    longer = np.concatenate([video, rng.integers(0, 256, (2, 4, 32, 48, 3), dtype=np.uint8)], 1)
    np.testing.assert_allclose(encode.PixelPoolEncoder(8)(longer)[:, :3], z)  # later frames change nothing


def test_encode_episodes_resizes_views_and_pads_lengths():
    eps = [synthetic.robot_episode(0), synthetic.umi_episode(1)]
    frames = eps[1].frames
    assert frames is not None and eps[1].latent_step is not None
    frames["left_wrist"] = frames["left_wrist"][:41]  # a shorter clip in the same bucket
    eps[1].latent_step = eps[1].latent_step[:11]
    encode.encode_episodes(eps, encode.PixelPoolEncoder(8), view_sizes={"head": (32, 32)}, keep_frames=True)
    n = 1 + (eps[0].num_frames - 1) // 4
    z0, z1 = eps[0].latents, eps[1].latents
    assert z0 is not None and z1 is not None
    assert z0["head"].shape == (n, 2, 2, 8) and z0["left_wrist"].shape == (n, 4, 4, 8)
    assert z1["left_wrist"].shape == (11, 4, 4, 8)
    alone = encode.PixelPoolEncoder(8)(frames["left_wrist"][None])[0]
    np.testing.assert_allclose(z1["left_wrist"], alone)


@pytest.mark.slow
def test_vae_encoder_streams_exactly_like_whole_clip_encode():
    from tau0_jax.configs import VAEConfig
    from tau0_jax.models import vae

    cfg = VAEConfig.tiny()
    params = vae.init_params(cfg, jax.random.key(0))
    enc = encode.VAEEncoder(cfg, params, batch_size=2, chunk_latents=1)  # batch sharded over 2 devices
    rng = np.random.default_rng(1)
    video = rng.integers(0, 256, (3, 9, 32, 32, 3), dtype=np.uint8)  # 3 clips: batch padded to 4
    z = enc(video)
    ref = np.asarray(vae.encode(cfg, params, jnp.asarray(encode.to_unit(video))))
    assert z.shape == ref.shape == (3, 3, 2, 2, 8)
    np.testing.assert_allclose(z, ref, rtol=1e-5, atol=1e-5)
    # the first latent is the first frame encoded alone, as at deployment
    first = np.asarray(vae.encode(cfg, params, jnp.asarray(encode.to_unit(video[:, :1]))))
    np.testing.assert_allclose(z[:, :1], first, rtol=1e-5, atol=1e-5)


def test_make_encoder_loads_a_converted_vae_directory(tmp_path):
    """`--encoder vae:<dir>` uses the weights `tau0 convert-vae` wrote (here: tiny, random)."""
    from data_pipeline.pipeline import make_encoder
    from tau0_jax.configs import VAEConfig
    from tau0_jax.convert import vae as vae_convert
    from tau0_jax.models import vae

    cfg = VAEConfig.tiny()
    params = vae.init_params(cfg, jax.random.key(3))
    vae_convert.save_params(tmp_path / "vae", params, cfg)
    enc = make_encoder(f"vae:{tmp_path / 'vae'}")
    video = np.random.default_rng(0).integers(0, 256, (1, 5, 32, 32, 3), dtype=np.uint8)
    ref = np.asarray(vae.encode(cfg, params, jnp.asarray(encode.to_unit(video))))
    np.testing.assert_allclose(enc(video), ref, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="convert-vae"):
        make_encoder(f"vae:{tmp_path / 'missing'}")
