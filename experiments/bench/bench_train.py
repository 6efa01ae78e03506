"""Training throughput on this machine: tokens/s and MFU of the VAM bench config against a
matmul peak measured in the same run, and the tiny VAM step's samples/s (what the loader
must keep up with: compare with experiments/bench/bench_loader.py).

    .venv/bin/python experiments/bench/bench_train.py [--steps 3]

`main()` returns the numbers as a dict and prints them as JSON. MFU uses the analytic model
FLOPs (tau0_jax.tasks.registry: 3 x vam.forward_flops) over the measured fp32 matmul FLOP/s.
"""

from __future__ import annotations

import argparse
import json
import os
import time

if __name__ == "__main__":
    os.environ.setdefault("JAX_PLATFORMS", "cpu")  # before JAX is imported, below

import jax
import numpy as np
from matplotlib.figure import Figure

from experiments.bench.timing import jax_matmul_peak
from tau0_jax.configs import BatchConfig, ExperimentConfig, MeshConfig, OptimizerConfig, TrainConfig, VAMConfig
from tau0_jax.models import sharding
from tau0_jax.tasks import registry
from tau0_jax.train import state as S
from tau0_jax.train.experiment import load_experiment
from tau0_jax.train.loop import train
from tau0_jax.train.step import make_train_step

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def bench_config():
    """VAMConfig.bench() (Wan dim 512, 4 layers; action width 256) on 3 views of 16x16
    latents (7 latent frames: 1,344 video + 31 action/state tokens), batch 2, fp32."""
    model = VAMConfig.bench()
    return ExperimentConfig(
        name="vam_bench",
        model=model,
        batch=BatchConfig(views=3, latent_height=16, latent_width=16, text_len=64),
        train=TrainConfig(steps=100, global_batch=2),
        optimizer=OptimizerConfig(warmup_steps=0, schedule="constant"),
        mesh=MeshConfig(data=1, fsdp=1, tensor=1),
    )


def step_rate(cfg, steps: int) -> dict:
    """Seconds per train step (after compilation) on one device, with synthetic batches."""
    mesh = sharding.make_mesh(cfg.mesh, jax.devices()[:1])
    step = make_train_step(cfg, mesh)
    state = S.init_state(cfg, mesh, step.tx)
    task = registry.trainable(cfg.kind)
    # every trainable kind in tau0_jax.tasks.registry.KINDS defines all three
    assert task.synthetic_batch and task.tokens_per_sample and task.train_flops_per_sample
    batch = sharding.global_batch(
        task.synthetic_batch(cfg.model, cfg.batch, np.random.default_rng(0), cfg.train.global_batch), mesh
    )
    t0 = time.perf_counter()
    state, m = step(state, batch)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        state, m = step(state, batch)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t)
    step_s = float(np.median(times))
    return {
        "compile_and_first_step_s": compile_s,
        "step_s": step_s,
        "samples_per_s": cfg.train.global_batch / step_s,
        "tokens_per_s": cfg.train.global_batch * task.tokens_per_sample(cfg.model, cfg.batch) / step_s,
        "model_flops_per_s": cfg.train.global_batch * task.train_flops_per_sample(cfg.model, cfg.batch) / step_s,
    }


def loss_curve(metrics_jsonl: str, png: str, title: str = "vam_tiny") -> str:
    """Plot loss (and the video/action terms when present) per step from a run's metrics.jsonl."""
    rows = {}
    with open(metrics_jsonl) as f:
        for line in f:
            rec = json.loads(line)
            rows[rec["step"]] = rec  # a resumed run re-logs steps: keep the last
    steps = sorted(rows)
    fig = Figure(figsize=(6, 3.5))  # no pyplot: no GUI backend, nothing global to close
    ax = fig.subplots()
    for key in ("loss", "video", "action", "reward"):
        if key in rows[steps[0]]:
            ax.plot(steps, [rows[s][key] for s in steps], label=key)
    ax.set_xlabel("step")
    ax.set_ylabel("flow-matching loss")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    return png


def demo_loss_curve(shard_dirs: str, run_dir: str, steps: int, png: str) -> str:
    """Train vam_tiny on the demo shard sets (experiments/vam_tiny_demo.py) and plot its loss curve."""
    cfg = load_experiment(
        os.path.join(REPO, "experiments", "vam_tiny_demo.py"),
        [
            f"data.shard_dirs={shard_dirs}",
            f"train.run_dir={run_dir}",
            f"train.steps={steps}",
            "train.log_every=1",
            "train.checkpoint_every=100000",
        ],
    )
    train(cfg)
    return loss_curve(os.path.join(run_dir, "metrics.jsonl"), png)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("--steps", type=int, default=3, help="timed steps per config (after compilation)")
    p.add_argument(
        "--loss-curve-shards",
        default="",
        help="comma-separated shard sets (e.g. the demo's): also train vam_tiny on them and "
        "write its loss curve to --png",
    )
    p.add_argument("--loss-curve-steps", type=int, default=200)
    p.add_argument("--png", default="runs/bench_train/vam_tiny_loss.png")
    args = p.parse_args(argv)
    peak = jax_matmul_peak(repeats=5)
    bench = step_rate(bench_config(), args.steps)
    tiny_cfg = load_experiment(os.path.join(REPO, "experiments", "vam_tiny.py"))
    tiny = step_rate(tiny_cfg, max(args.steps, 5))
    out = {
        "device": f"{jax.devices()[0].platform} ({os.cpu_count()} cores)",
        "matmul_peak_flops": peak,
        "bench_vam_tokens_per_s": bench["tokens_per_s"],
        "bench_vam_mfu": bench["model_flops_per_s"] / peak,
        "bench_vam_step_s": bench["step_s"],
        "bench_vam_compile_s": bench["compile_and_first_step_s"],
        "vam_tiny_samples_per_s": tiny["samples_per_s"],
        "vam_tiny_step_s": tiny["step_s"],
    }
    if args.loss_curve_shards:
        os.makedirs(os.path.dirname(os.path.abspath(args.png)), exist_ok=True)
        out["loss_curve_png"] = demo_loss_curve(
            args.loss_curve_shards,
            os.path.join(os.path.dirname(os.path.abspath(args.png)), "vam_tiny_run"),
            args.loss_curve_steps,
            args.png,
        )
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
