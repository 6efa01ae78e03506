"""Loader throughput at two sizes: the tiny geometry, and the paper's window against the pod.

tiny: a small shard set of random episodes in a temporary directory, written with the shard
writer of data_pipeline.shards (20 Hz control = video rate, as WindowGeometry.tiny() expects;
2 views of [4, 4, 8] latents like the tiny Wan config; 24-dim text); `Loader.iterator()` is
timed after a warm-up (the first batches include worker start-up), in-process and with 2
mp_prefetch workers.

paper: the pod experiments' own loader configs (experiments.pod.loader: the mixture by hours,
the 30 Hz window, text_len 64), only their shard directories replaced by one random shard
set per source in a temporary directory: 3 views of 16x20 latents x 48 channels (pod.BATCH),
float16 on disk as the shard writer stores them; 30 Hz control over 20 fps video; actions and
state in the 37-dim unified vector (robot: agibot_g01, the dual-arm embodiment that fills the
most of it; umi; human ego clips in the head slot; arx failure rollouts); 16 instructions of
64 x 4096 (umT5-XXL width; the shard writer stores text float32, at its true length, and the
loader pads it to text_len). Episodes hold 80..199 latents (16..40 s), so a window reads its
episode record plus the 64-latent records it overlaps, as on the pod. The window is ACVS's
(acvs_pretrain_5b: 2 memory + current + 5 future = 8 latent frames, 30 actions); VAM's
(vam_pretrain_5p5b: 6 latent frames) is a sub-window of it, so its rate is a lower bound
for VAM's. Measured in-process with one read thread (`num_workers=0`: one core):
samples/s of wall time and samples per CPU-second of this process (the per-core figure
that a machine shared with other jobs still gives), and with 2 mp_prefetch workers (wall).

It is compared with what the pod step consumes per host (`pod_demand`): projected step time
= analytic model FLOPs per device per step (the planner's: train_flops_per_sample x global
batch / devices) / (MFU 0.45 x the accelerator's bf16 dense peak), demand = global batch /
hosts / step time. Ratio = loader samples/s per host / demand per host, where loader
throughput per host = samples per core-second x the cores the loader gets (1, and the pod
loader's `num_workers` = 8 worker processes, one core each, linear scaling assumed).

    .venv/bin/python experiments/bench/bench_loader.py [tiny|paper]   (default: both)
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from data_pipeline.loader import Loader, LoaderConfig
from data_pipeline.shards import write_shard_set
from experiments import acvs_pretrain_5b, pod, vam_pretrain_5p5b
from tau0_jax.base.schema import EMBODIMENT, Episode, Segment
from tau0_jax.configs import ExperimentConfig, WindowGeometry
from tau0_jax.train import plan

LATENT = (4, 4, 8)
SOURCES = (
    ("robot", "franka_dual", ("head", "left_wrist"), 24),
    ("umi", "umi", ("left_wrist",), 8),
    ("ego", "human", ("head",), 8),
    ("failure", "arx", ("head", "left_wrist"), 8),
)


def random_episode(
    rng,
    eid,
    source,
    embodiment,
    views,
    num_latents=60,
    text_id="t0",
    *,
    hz: float = 20.0,
    fps: float = 20.0,
    latent: tuple[int, ...] = LATENT,
) -> Episode:
    """A random encoded episode: `hz` control over `fps` video, latents [num_latents, *latent]
    per view, stored rewards in [0, 1)."""
    T = round(hz / fps * 4 * (num_latents - 1)) + 1  # control steps up to the last latent
    m = np.tile(EMBODIMENT[embodiment].mask(), (T, 1))
    return Episode(
        episode_id=eid,
        source=source,
        embodiment=embodiment,
        control_hz=hz,
        video_fps=fps,
        timestamps=np.arange(T) / hz,
        state=rng.normal(size=m.shape).astype(np.float32) * m,
        state_mask=m,
        actions=rng.normal(size=m.shape).astype(np.float32) * m,
        action_mask=m,
        views=tuple(views),
        latents={v: rng.standard_normal((num_latents, *latent), np.float32) for v in views},
        rewards=rng.uniform(0, 1, T).astype(np.float32),
        reward_mask=np.ones(T, np.float32),
        text_id=text_id if source != "ego" else "",
        instruction="pick up the block",
    )


def build(directory) -> None:
    rng = np.random.default_rng(0)
    eps = [
        random_episode(rng, f"{source}{i:03d}", source, emb, views)
        for source, emb, views, n in SOURCES
        for i in range(n)
    ]
    texts = {"t0": ("pick up the block", rng.normal(size=(7, 24)).astype(np.float32))}
    write_shard_set(directory, eps, texts, episodes_per_shard=16)


def rate(cfg: LoaderConfig, warmup: int = 3, batches: int = 40) -> dict:
    """Samples/s of `Loader.iterator()` after `warmup` batches, samples per CPU-second of this
    process (all its threads: with num_workers=0 every cycle the loader spent) and start-up."""
    t0 = time.perf_counter()
    it = Loader(cfg, process_index=0, process_count=1).iterator()
    for _ in range(warmup):
        next(it)
    t1, c1 = time.perf_counter(), time.process_time()
    for _ in range(batches):
        next(it)
    t2, c2 = time.perf_counter(), time.process_time()
    it.close()
    n = batches * cfg.global_batch_size
    return {"samples_per_s": n / (t2 - t1), "samples_per_cpu_s": n / (c2 - c1), "startup_s": t1 - t0}


def tiny(global_batch_size: int = 8, batches: int = 40) -> dict:
    with tempfile.TemporaryDirectory() as d:
        build(d)
        base = LoaderConfig(
            shard_dirs=(d,),
            geometry=WindowGeometry.tiny(),
            global_batch_size=global_batch_size,
            weights=(0.6, 0.2, 0.1, 0.1),
            text_len=16,
        )
        inproc = rate(LoaderConfig(**{**base.__dict__, "num_workers": 0}), batches=batches)
        workers = rate(LoaderConfig(**{**base.__dict__, "num_workers": 2, "read_threads": 1}), batches=batches)
    return {
        "geometry": "WindowGeometry.tiny() (M=1, H_v=2, H_a=8), latents 2 views x [4, 4, 8], text [16, 24]",
        "global_batch_size": global_batch_size,
        "in_process_samples_per_s": round(inproc["samples_per_s"], 1),
        "mp_prefetch_2_workers_samples_per_s": round(workers["samples_per_s"], 1),
        "mp_prefetch_startup_s": round(workers["startup_s"], 2),
    }


# -- the paper's window against the pod ---------------------------------------------------

PAPER_LATENT = (pod.BATCH.latent_height, pod.BATCH.latent_width, 48)  # 16x20 latents, Wan2.2's 48 channels
PAPER_TEXT_DIM = 4096  # umT5-XXL
PAPER_TEXT_LEN = 64  # stored length of each instruction (= pod.BATCH.text_len: nothing is truncated)
PAPER_INSTRUCTIONS = 16
PAPER_HZ, PAPER_FPS = 30.0, 20.0  # WindowGeometry.paper_30hz: 1.5 control steps per video frame
# (source, embodiment, views, episodes): every source of the pod mixture (ego clips fill the
# head slot, LoaderConfig.view_slots), so the canvas has the 3 views head/left_wrist/right_wrist
PAPER_SOURCES = (
    ("robot", "agibot_g01", ("head", "left_wrist", "right_wrist"), 12),
    ("umi", "umi", ("left_wrist",), 4),
    ("ego", "human", ("ego",), 4),
    ("failure", "arx", ("head", "left_wrist", "right_wrist"), 4),
)
PAPER_LATENTS_PER_EPISODE = (80, 200)  # [low, high): 16..40 s episodes at 5 latents/s

# bf16 dense peak per chip, chips per host and vCPUs per host of the accelerators the pod
# experiments name (experiments/pod.py: peak_flops_per_device 459e12; README: 989e12 on H100)
ACCELERATORS = {
    # TPU v5p: 459 TFLOP/s bf16 per chip; a v5p VM host (ct5p-hightpu-4t) has 4 chips and
    # 208 vCPUs (cloud.google.com/tpu/docs/v5p, "System architecture")
    "tpu_v5p": {"peak_bf16_flops": 459e12, "chips_per_host": 4, "host_vcpus": 208},
    # H100 SXM5: 989 TFLOP/s dense bf16 (1,979 with 2:4 sparsity; NVIDIA H100 datasheet), 8 GPUs
    # per node; vCPUs: the SLURM example's --cpus-per-task=96 (experiments/README.md)
    "h100_sxm": {"peak_bf16_flops": 989e12, "chips_per_host": 8, "host_vcpus": 96},
}
POD_ACCELERATOR = "tpu_v5p"
POD_DEVICES = 256  # the recommended run (v5p-512: 256 chips, 64 hosts; experiments/README.md)
POD_MFU = 0.45
GOAL_LOADER_OVER_DEMAND = 5.0  # goal: loader throughput per host >= 5x the pod step's demand


def pod_demand(
    cfg: ExperimentConfig, *, devices: int, accelerator: str = POD_ACCELERATOR, mfu: float = POD_MFU
) -> dict:
    """Samples/s one host of the pod consumes: global batch / hosts / projected step time, with
    step time = the planner's analytic model FLOPs per device per step / (mfu x bf16 peak).

    (It does not depend on `devices` at a fixed chips-per-host: demand per host = chips per
    host x mfu x peak / FLOPs per sample.)"""
    acc = ACCELERATORS[accelerator]
    flops_per_device = plan.model_flops_per_device(cfg, devices)  # what `tau0 plan` reports
    step_s = flops_per_device / (mfu * acc["peak_bf16_flops"])
    hosts = devices / acc["chips_per_host"]
    return {
        "experiment": cfg.name,
        "accelerator": accelerator,
        "devices": devices,
        "hosts": hosts,
        "mfu": mfu,
        "train_flops_per_sample": flops_per_device * devices / cfg.train.global_batch,
        "model_flops_per_device_per_step": flops_per_device,
        "projected_step_s": step_s,
        "samples_per_s_per_host": cfg.train.global_batch / hosts / step_s,
    }


def paper_episode(rng, eid: str, source: str, embodiment: str, views, num_latents: int, text_id: str) -> Episode:
    """A random encoded episode at the paper's sizes (30 Hz control over 20 fps video, latents
    [num_latents, 16, 20, 48] per view) labelled by three subtask segments instead of stored
    rewards (the last one failed for a failure rollout), so the loader's reward labels have
    work to do."""
    ep = random_episode(
        rng, eid, source, embodiment, views, num_latents, text_id, hz=PAPER_HZ, fps=PAPER_FPS, latent=PAPER_LATENT
    )
    T = ep.num_steps
    cuts = np.linspace(0, T, 4).astype(int)
    failed = source == "failure"
    segments = [
        Segment(f"sub{k}", int(cuts[k]), int(cuts[k + 1]), (k + 1) / 3, success=not (failed and k == 2))
        for k in range(3)
    ]
    return dataclasses.replace(
        ep,
        rewards=np.zeros(T, np.float32),
        reward_mask=np.zeros(T, np.float32),
        segments=segments,
        outcome="failure" if failed else "success",
        instruction=f"instruction {text_id}",
    )


def build_paper(root, *, sources=PAPER_SOURCES, latents_per_episode=PAPER_LATENTS_PER_EPISODE, seed: int = 0) -> dict:
    """One shard set per source under `root` (root/<source>, as the pod's SHARD_ROOT/<source>);
    returns {"bytes": on disk, "episodes", "windows_acvs": ACVS windows over all sources}."""
    rng = np.random.default_rng(seed)
    texts = {
        f"t{i}": (f"instruction t{i}", rng.standard_normal((PAPER_TEXT_LEN, PAPER_TEXT_DIM), np.float32))
        for i in range(PAPER_INSTRUCTIONS)
    }
    geometry = pod.geometry(acvs_pretrain_5b.model())
    episodes = windows = 0
    for source, embodiment, views, n in sources:
        eps = [
            paper_episode(
                rng,
                f"{source}{i:03d}",
                source,
                embodiment,
                views,
                int(rng.integers(*latents_per_episode)),
                f"t{i % 16}",
            )
            for i in range(n)
        ]
        used = {ep.text_id for ep in eps if ep.text_id}
        write_shard_set(Path(root) / source, eps, {k: texts[k] for k in used}, episodes_per_shard=8)
        episodes += n
        windows += sum(geometry.num_windows(ep.num_latents, ep.num_steps) for ep in eps)
    size = sum(p.stat().st_size for p in Path(root).rglob("*") if p.is_file())
    return {"bytes": size, "episodes": episodes, "windows_acvs": windows}


def pod_loader(cfg: ExperimentConfig, root, **changes) -> LoaderConfig:
    """The experiment's own LoaderConfig with its shard directories moved under `root`."""
    assert cfg.data is not None
    dirs = tuple(str(Path(root) / Path(d).name) for d in cfg.data.shard_dirs)
    return dataclasses.replace(cfg.data, shard_dirs=dirs, **changes)


def paper(batch: int = 16, batches: int = 12, workers: int = 2, worker_batches: int = 8) -> dict:
    """The paper window's loader rate (module docstring) against the pod's per-host demand."""
    acvs_cfg, vam_cfg = acvs_pretrain_5b.config(), vam_pretrain_5p5b.config()
    data = acvs_cfg.data
    assert data is not None  # the pod experiments train from the loader
    demand = {c.name: pod_demand(c, devices=POD_DEVICES) for c in (vam_cfg, acvs_cfg)}
    other = {
        f"{c.name}@h100_sxm": pod_demand(c, devices=POD_DEVICES, accelerator="h100_sxm") for c in (vam_cfg, acvs_cfg)
    }
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        built = build_paper(d)
        build_s = time.perf_counter() - t0
        one = rate(
            pod_loader(acvs_cfg, d, global_batch_size=batch, num_workers=0, read_threads=1), warmup=2, batches=batches
        )
        mp = rate(
            pod_loader(acvs_cfg, d, global_batch_size=batch, num_workers=workers, read_threads=1),
            warmup=2,
            batches=worker_batches,
        )
    per_core = one["samples_per_cpu_s"]
    all_demand = {**demand, **other}
    worst = max(demand.values(), key=lambda r: r["samples_per_s_per_host"])  # VAM's: fewer FLOPs per sample
    need = worst["samples_per_s_per_host"]
    acc = ACCELERATORS[POD_ACCELERATOR]
    g = data.geometry
    return {
        "paper_window": (
            f"{acvs_cfg.name}'s loader (experiments.pod.loader): {g.num_frames} latent frames "
            f"(M={g.memory_frames}, current, H_v={g.future_frames}) x 3 views x {list(PAPER_LATENT)}, "
            f"{g.action_horizon} actions x 37, text [{data.text_len}, {PAPER_TEXT_DIM}]; mixture by hours "
            f"{tuple(data.weights)}; batch {batch}; latents float16 / text float32 on disk"
        ),
        "paper_shards_bytes": built["bytes"],
        "paper_shards_episodes": built["episodes"],
        "paper_shards_windows": built["windows_acvs"],
        "paper_build_s": round(build_s, 1),
        "paper_samples_per_s_per_core": round(per_core, 2),
        "paper_in_process_1_thread_samples_per_s": round(one["samples_per_s"], 2),
        f"paper_mp_prefetch_{workers}_workers_samples_per_s": round(mp["samples_per_s"], 2),
        "paper_mp_prefetch_startup_s": round(mp["startup_s"], 2),
        "pod": all_demand,  # the H100 rows for reference: the headline is the named pod's
        "pod_demand_experiment": worst["experiment"],
        "pod_demand_samples_per_s_per_host": round(need, 2),
        "pod_demand_assumes": (
            f"{POD_DEVICES} x {POD_ACCELERATOR} ({acc['peak_bf16_flops'] / 1e12:g} TFLOP/s bf16 dense, "
            f"{acc['chips_per_host']} chips per host), MFU {POD_MFU}, global batch {vam_cfg.train.global_batch}, "
            f"projected step {worst['projected_step_s']:.3g} s"
        ),
        "pod_loader_workers": data.num_workers,
        "host_vcpus": acc["host_vcpus"],
        "loader_over_demand_1_core": round(per_core / need, 3),
        "loader_over_demand_pod_workers": round(data.num_workers * per_core / need, 3),
        # loader cores per host (at the measured per-core rate) for the goal, per experiment and accelerator
        "loader_cores_for_goal": {
            k: math.ceil(GOAL_LOADER_OVER_DEMAND * r["samples_per_s_per_host"] / per_core)
            for k, r in all_demand.items()
        },
        "loader_over_demand_definition": (
            "loader samples/s per host / pod demand samples/s per host; loader per host = samples per "
            "CPU-second of one in-process loader core x cores (1, or the pod loader's "
            f"num_workers={data.num_workers} worker processes at one core each, linear scaling assumed, "
            f"of a {POD_ACCELERATOR} host's {acc['host_vcpus']} vCPUs); demand: the {worst['experiment']} "
            "step's (the larger of the two pod experiments')"
        ),
    }


def main(sizes: tuple[str, ...] = ("tiny", "paper"), global_batch_size: int = 8, batches: int = 40) -> dict:
    out = {}
    if "tiny" in sizes:
        out.update(tiny(global_batch_size, batches))
    if "paper" in sizes:
        out.update(paper())
    return out


if __name__ == "__main__":
    print(json.dumps(main(tuple(sys.argv[1:2]) or ("tiny", "paper")), indent=1))
