"""Ingest + encode throughput of the data pipeline, and bytes on disk per latent frame per view.

Writes a SYNTHETIC raw corpus (ROS 2 + Foxglove MCAP logs, UMI logs, MP4 ego clips; 64x64
views, 3-4 s episodes) into a temporary directory, then times the stages separately:

- ingest: `pipeline.run_ingest` (MCAP/MP4 decode, resampling, episode files), 1 process;
- encode: the tiny Wan VAE (`VAEEncoder.tiny()`, random weights, CPU) in steady state,
  after a warm-up call that compiles its two programs; frames/s counts input video frames;
- build: `pipeline.run_build` end to end (labels, encode, text, shards, index, stats) with
  the warm encoder's compile time excluded by running it with the pixel-pool encoder and
  adding the measured VAE time per frame;
- bytes: shard bytes on disk / (latent frames x views), and the latent payload alone.

`extrapolate(result)` scales to the paper's 27.3 K hours. Run:

    .venv/bin/python experiments/bench/bench_ingest.py
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np
from array_record.python.array_record_module import ArrayRecordReader

from data_pipeline import encode, episode_files, pipeline, synthetic

CORPUS_HOURS = 27_300


def main(n_robot: int = 8, n_failure: int = 2, n_umi: int = 2, n_ego: int = 2, encode_clips: int = 8) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        synthetic.write_raw_corpus(tmp / "raw", n_robot=n_robot, n_failure=n_failure, n_umi=n_umi, n_ego=n_ego)
        t_write = time.perf_counter() - t0

        t0 = time.perf_counter()
        summary = pipeline.run_ingest([tmp / "raw"], tmp / "eps", progress=False)
        t_ingest = time.perf_counter() - t0
        eps = [episode_files.load_episode(p) for p in episode_files.list_episode_files(tmp / "eps")]
        n_eps = len(eps)
        frames = sum(e.num_frames * len(e.views) for e in eps)
        hours = sum(e.duration_s for e in eps) / 3600

        # steady-state tiny-VAE encode of 64x64 clips (compile excluded)
        enc = encode.VAEEncoder.tiny(batch_size=min(encode_clips, 8))
        clips = []
        for e in eps[:encode_clips]:
            assert e.frames is not None  # ingested episodes hold their video
            clips.append(e.frames[e.views[0]][:61])
        clips = np.stack(clips)
        t0 = time.perf_counter()
        enc(clips[:1])
        t_compile = time.perf_counter() - t0
        t0 = time.perf_counter()
        enc(clips)
        t_vae = time.perf_counter() - t0
        vae_fps = clips.shape[0] * clips.shape[1] / t_vae

        t0 = time.perf_counter()
        pipeline.run_build(tmp / "eps", tmp / "shards", encoder="pixel-pool", progress=False)
        t_build_rest = time.perf_counter() - t0
        info = pipeline.inspect(tmp / "shards")
        record_bytes = _record_bytes(tmp / "shards")
        lat_frames = sum(r["latent_frames"] for k, r in info["rows"].items() if k.startswith("source="))
        h, w, z = info["latent_shape"]

    t_build = t_build_rest + frames / vae_fps
    return {
        "episodes": n_eps,
        "hours": hours,
        "video_frames_all_views": frames,
        "files_skipped": len(summary.files_skipped),
        "write_raw_s": t_write,
        "ingest_s": t_ingest,
        "ingest_episodes_per_s": n_eps / t_ingest,
        "ingest_frames_per_s": frames / t_ingest,
        "vae_tiny_compile_s": t_compile,
        "vae_tiny_frames_per_s": vae_fps,
        "build_s_excl_vae": t_build_rest,
        "build_s_with_vae": t_build,
        "end_to_end_episodes_per_s": n_eps / (t_ingest + t_build),
        "end_to_end_frames_per_s": frames / (t_ingest + t_build),
        "shard_bytes": info["shard_bytes"],
        "bytes_on_disk_per_latent_frame_per_view": info["shard_bytes"] / lat_frames,
        "record_bytes_per_latent_frame_per_view": record_bytes / lat_frames,  # before zstd, no file padding
        "latent_payload_bytes_per_frame_per_view": h * w * z * 2,  # float16
        "latent_shape": [h, w, z],
        "extrapolation": extrapolate(hours, n_eps, frames, t_ingest, t_build, h * w * z * 2),
    }


def _record_bytes(directory: Path) -> int:
    """Sum of the (uncompressed) record sizes: the on-disk size minus ArrayRecord's per-file
    block rounding, which dominates tiny shards (a file is at least 128 KiB)."""
    total = 0
    for p in sorted(directory.glob("*.array_record")):
        r = ArrayRecordReader(str(p))
        total += sum(len(x) for x in r.read_all())
        r.close()
    return total


def extrapolate(hours: float, n_eps: int, frames: int, t_ingest: float, t_build: float, payload: int) -> dict:
    """Scale the measured 2-core rates to 27.3 K hours (same views per hour as the sample)."""
    scale = CORPUS_HOURS / hours
    views_per_episode = frames / n_eps / (hours * 3600 / n_eps * 20)
    wan_payload = 16 * 16 * 48 * 2  # Wan2.2 latent of a 256x256 view, float16
    latents = CORPUS_HOURS * 3600 * 5 * views_per_episode  # 5 latent frames per second per view
    return {
        "views_per_episode": views_per_episode,
        "core_hours_ingest_2core_rate": scale * t_ingest * 2 / 3600,
        "core_hours_ingest_plus_tiny_vae": scale * (t_ingest + t_build) * 2 / 3600,
        "latent_frames_total": latents,
        "disk_tb_tiny_latents": latents * payload / 1e12,
        "disk_tb_wan22_256px_fp16": latents * wan_payload / 1e12,
    }


if __name__ == "__main__":
    print(json.dumps(main(), indent=1))
