"""Decoded video out: MP4 through PyAV and the multi-view contact sheet."""

import av
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from tau0_jax.base import video_io
from tau0_jax.configs import VAEConfig
from tau0_jax.models import vae


def test_decoded_clip_mp4_reads_back(tmp_path):
    cfg = VAEConfig.tiny()
    params = vae.init_params(cfg, jax.random.key(0))
    latents = jax.random.normal(jax.random.key(1), (1, 3, 2, 4, cfg.z_dim))  # 9 frames of 32x64
    video = np.asarray(vae.decode(cfg, params, latents))[0]
    assert video.shape == (9, 32, 64, 3)
    path = video_io.write_mp4(tmp_path / "clip.mp4", video, fps=20)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        assert (stream.codec_context.width, stream.codec_context.height) == (64, 32)
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
    assert len(frames) == 9 and frames[0].shape == (32, 64, 3)
    back = video_io.read_mp4(path)
    assert back.shape == (9, 32, 64, 3) and back.dtype == np.uint8


def test_mp4_keeps_the_picture(tmp_path):
    t = np.linspace(-1, 1, 5)[:, None, None, None]
    ramp = np.broadcast_to(np.linspace(-1, 1, 48)[None, None, :, None], (5, 32, 48, 3)) * 0.5 + 0.4 * t
    back = video_io.read_mp4(video_io.write_mp4(tmp_path / "ramp.mp4", ramp, crf=10)).astype(np.float32)
    assert np.abs(back - video_io.to_uint8(ramp)).mean() < 3  # H.264 at crf 10: a few levels


def test_mp4_rejects_odd_size_and_bad_shape(tmp_path):
    with pytest.raises(ValueError, match="even"):
        video_io.write_mp4(tmp_path / "odd.mp4", np.zeros((2, 31, 32, 3), np.uint8))
    with pytest.raises(ValueError, match=r"\[T, H, W, 3\]"):
        video_io.write_mp4(tmp_path / "bad.mp4", np.zeros((2, 32, 32), np.uint8))


def test_contact_sheet_lays_out_views_by_frames(tmp_path):
    views, frames, h, w = 3, 4, 8, 10
    # view v, frame f has the constant value 10*v + f (uint8), canvas concatenated along W
    canvas = np.concatenate(
        [
            np.full((frames, h, w, 3), 0, np.uint8) + (10 * v + np.arange(frames))[:, None, None, None].astype(np.uint8)
            for v in range(views)
        ],
        axis=2,
    )
    path = video_io.write_contact_sheet(tmp_path / "sheet.png", canvas, views, gap=2)
    sheet = np.asarray(Image.open(path))
    assert sheet.shape == (views * h + (views - 1) * 2, frames * w + (frames - 1) * 2, 3)
    for v in range(views):
        for f in range(frames):
            y, x = v * (h + 2), f * (w + 2)
            assert np.all(sheet[y : y + h, x : x + w] == 10 * v + f)
    assert np.all(sheet[h : h + 2] == 255)  # white gap between rows

    some = video_io.contact_sheet(canvas, views, frames=[0, -1], view_present=[True, False, True])
    assert some.shape[1] == 2 * w + 2
    assert np.all(some[h + 2 : 2 * h + 2, :w] == 128)  # absent view: grey
    assert np.all(some[:h, w + 2 :] == 3)  # last frame of view 0


def test_contact_sheet_errors():
    with pytest.raises(ValueError, match="not divisible by num_views=3"):
        video_io.contact_sheet(np.zeros((2, 8, 20, 3), np.uint8), 3)
    with pytest.raises(ValueError, match="out of range"):
        video_io.contact_sheet(np.zeros((2, 8, 20, 3), np.uint8), 2, frames=[5])


def test_to_uint8_maps_the_range():
    x = jnp.array([-1.0, 0.0, 1.0, 3.0])
    np.testing.assert_array_equal(video_io.to_uint8(x), [0, 128, 255, 255])
