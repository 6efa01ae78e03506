"""Egocentric MP4 + sidecar ingestion (PyAV) on real H.264 files."""

import json

import numpy as np
import pytest

from data_pipeline import ego, synthetic
from data_pipeline.ego import IngestError


def test_mp4_round_trip_with_sidecar(tmp_path):
    frames, sidecar = synthetic.ego_clip(11)
    path = tmp_path / "clip.mp4"
    ego.write_mp4(path, frames, 20.0)
    path.with_suffix(".json").write_text(json.dumps(sidecar))
    ep = ego.ingest_mp4(path)
    assert (ep.source, ep.embodiment, ep.views) == ("ego", "human", ("ego",))
    assert ep.num_frames == frames.shape[0] and (ep.num_frames - 1) % 4 == 0 and ep.frames is not None
    # lossy H.264 at crf 10: close to the source frames, not equal
    err = np.abs(ep.frames["ego"].astype(int) - frames.astype(int)).mean()
    assert err < 4.0, err
    assert ep.instruction == sidecar["instruction"] and ep.outcome == "success"
    assert [s.name for s in ep.segments] == ["reach", "grasp", "place", "release"]
    assert ep.segments[-1].end == ep.num_steps
    assert ep.action_mask.sum() == 0 and ep.state_mask.sum() == 0


def test_resampling_to_20fps_and_4n_plus_1(tmp_path):
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (47, 32, 32, 3), dtype=np.uint8)  # 30 fps, 1.53 s
    ego.write_mp4(tmp_path / "c.mp4", frames, 30.0)
    got, times = ego.read_mp4(tmp_path / "c.mp4")
    np.testing.assert_allclose(times, np.arange(47) / 30.0, atol=1e-3)
    out = ego.resample_frames(got, times, 20.0)
    assert out.shape[0] == 29  # floor(1.533 * 20) + 1 = 31 -> 29 = 4*7 + 1
    np.testing.assert_array_equal(out[3], got[4])  # t = 0.15 s -> frame at 0.1333 s (index 4)


def test_truncated_and_missing_video_are_reported(tmp_path):
    frames, _ = synthetic.ego_clip(12)
    ego.write_mp4(tmp_path / "ok.mp4", frames, 20.0)
    data = (tmp_path / "ok.mp4").read_bytes()
    (tmp_path / "trunc.mp4").write_bytes(data[: len(data) // 3])
    with pytest.raises(IngestError, match=r"trunc\.mp4"):
        ego.ingest_mp4(tmp_path / "trunc.mp4")
    (tmp_path / "empty.mp4").write_bytes(b"")
    with pytest.raises(IngestError, match=r"empty\.mp4"):
        ego.ingest_mp4(tmp_path / "empty.mp4")
    (tmp_path / "ok.json").write_text("{broken")
    with pytest.raises(IngestError, match=r"ok\.json: invalid JSON"):
        ego.ingest_mp4(tmp_path / "ok.mp4")
