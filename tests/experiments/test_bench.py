"""The benchmarks' arithmetic and builders at tiny sizes (experiments/bench; no timings asserted):
the pod's per-host demand against a hand computation, the paper-size shard set and the pod
loader on it, the RCS presets' token counts, and run_all's goal rows."""

import pytest

from data_pipeline.loader import Loader
from experiments import acvs_pretrain_5b, mlp_tiny, vam_pretrain_5p5b
from experiments.bench import bench_loader, bench_rcs, run_all
from tau0_jax.configs import VAMConfig
from tau0_jax.tasks import registry


def test_pod_demand_matches_a_hand_computation():
    cfg = mlp_tiny.config()  # MLP 16 -> 32 -> 16: 3 x 2 x 2 x 16 x 32 = 6,144 train FLOPs per sample
    r = bench_loader.pod_demand(cfg, devices=8, accelerator="tpu_v5p", mfu=0.5)
    assert r["train_flops_per_sample"] == 6144
    assert r["model_flops_per_device_per_step"] == 6144 * 8 / 8
    step = 6144 / (0.5 * 459e12)
    assert r["projected_step_s"] == pytest.approx(step)
    assert r["hosts"] == 2  # 4 chips per v5p host
    assert r["samples_per_s_per_host"] == pytest.approx(8 / 2 / step)

    h100 = bench_loader.pod_demand(cfg, devices=16, accelerator="h100_sxm", mfu=0.5)
    assert h100["hosts"] == 2 and h100["samples_per_s_per_host"] == pytest.approx(8 * 0.5 * 989e12 / 6144)


def test_pod_demand_per_host_is_chips_per_host_times_achieved_flops_over_flops_per_sample():
    cfg = vam_pretrain_5p5b.config()
    task = registry.trainable(cfg.kind)
    assert task.train_flops_per_sample is not None
    f = task.train_flops_per_sample(cfg.model, cfg.batch)
    at_64, at_256 = (bench_loader.pod_demand(cfg, devices=n) for n in (64, 256))
    expected = 4 * 0.45 * 459e12 / f
    assert at_64["samples_per_s_per_host"] == pytest.approx(expected)
    assert at_256["samples_per_s_per_host"] == pytest.approx(expected)
    assert at_64["projected_step_s"] == pytest.approx(4 * at_256["projected_step_s"])


def test_paper_shards_feed_the_pod_loader_at_its_window(tmp_path):
    """The paper-size builder at 1 short episode per source, read by acvs_pretrain_5b's own
    loader config (its shard dirs moved): the batch has the pod's window and widths."""
    sources = tuple((source, emb, views, 1) for source, emb, views, _ in bench_loader.PAPER_SOURCES)
    built = bench_loader.build_paper(tmp_path, sources=sources, latents_per_episode=(10, 11))
    cfg = acvs_pretrain_5b.config()
    assert cfg.data is not None
    g = cfg.data.geometry
    # 10 latents: current latents 2..4 (M = 2 memory before, H_v = 5 after)
    assert built["episodes"] == 4 and built["windows_acvs"] == 4 * 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ego", "failure", "robot", "umi"]

    loader_cfg = bench_loader.pod_loader(cfg, tmp_path, global_batch_size=4, num_workers=0, read_threads=1)
    assert loader_cfg.geometry == g and loader_cfg.text_len == 64 and loader_cfg.weights == cfg.data.weights
    loader = Loader(loader_cfg, process_index=0, process_count=1)
    it = loader.iterator()
    batch = next(it)
    it.close()
    h, w, z = bench_loader.PAPER_LATENT
    assert batch["latents"].shape == (4, g.num_frames, h, 3 * w, z) == (4, 8, 16, 60, 48)
    assert batch["text"].shape == (4, 64, 4096)
    assert batch["actions"].shape == (4, 30, 37)

    r = bench_loader.rate(loader_cfg, warmup=0, batches=1)
    assert r["samples_per_s"] > 0 and r["samples_per_cpu_s"] > 0


def test_rcs_bench_preset_is_the_1536_token_video():
    assert bench_rcs.video_tokens(VAMConfig.bench(), "bench") == 1536
    views, h, w = bench_rcs.PRESETS["bench"]
    assert bench_rcs.analytic(VAMConfig.bench(), views=views, latent_hw=(h, w))["video_tokens"] == 1536
    assert run_all.CALLS["rcs_1536"] and run_all.MODULES["rcs_1536"] == "rcs"
    assert run_all.load_main("rcs_1536") is bench_rcs.main


def _rows(results):
    return {what: (ratio, numbers) for what, ratio, _, numbers in run_all.ratio_rows(results)}


def test_run_all_goal_rows_say_met_or_not():
    loader = {
        "in_process_samples_per_s": 100.0,
        "mp_prefetch_2_workers_samples_per_s": 150.0,
        "paper_samples_per_s_per_core": 10.0,
        "pod_demand_samples_per_s_per_host": 20.0,
        "loader_over_demand_1_core": 0.5,
        "loader_over_demand_pod_workers": 4.0,
        "pod_loader_workers": 8,
        "pod_demand_experiment": "vam_pretrain_5p5b",
        "pod_demand_assumes": "256 x tpu_v5p",
        "paper_window": "8 latent frames",
    }
    rcs = {"rcs_over_sampling_best": 0.2, "video_tokens": 1536, "N": 8, "K": 4, "num_steps": 10, "rcs_s": 1.0}
    rows = _rows({"loader": loader, "rcs_1536": rcs})
    ratio, numbers = rows["loader at the paper window vs pod per-host demand (goal ≥ 5)"]
    assert ratio == 4.0 and numbers.startswith("goal ≥ 5: NOT met with 8 cores")
    ratio, numbers = rows["RCS vs sampling at 1,536 tokens (goal ≤ 0.5)"]
    assert ratio == 0.2 and numbers.startswith("goal ≤ 0.5: met")

    rows = _rows(
        {
            "loader": {**loader, "loader_over_demand_pod_workers": 5.0},
            "rcs_1536": {**rcs, "rcs_over_sampling_best": 0.6},
        }
    )
    assert rows["loader at the paper window vs pod per-host demand (goal ≥ 5)"][1].startswith("goal ≥ 5: met")
    assert rows["RCS vs sampling at 1,536 tokens (goal ≤ 0.5)"][1].startswith("goal ≤ 0.5: NOT met")
    # a tiny-only loader result (no paper numbers) keeps the old rows and adds no goal row
    tiny = {k: loader[k] for k in ("in_process_samples_per_s", "mp_prefetch_2_workers_samples_per_s")}
    assert not any("paper window" in what for what in _rows({"loader": tiny}))
