"""`tau0 score-input --checkpoint VAM --shards DIR [DIR ...] --output PATH [--set key=value ...]`:
build a `tau0 score` input from held-out shard sets. Per window: the logged chunk, VAM
action-only proposals sampled from the checkpoint, and perturbed copies of the logged chunk
(tau0_jax.inference.score_shards.build_input_from_shards; schema: tau0_jax.inference.score_input).

Windows are read as the checkpoint's training read its own shards: its statistics, canvas
views, text length and window geometry (tau0_jax.policy.spec.heldout_loader_config, what γ
calibration reads too), so the run's training shard sets must be readable (their index.json
is enough). The knobs are the fields of `ScoreInputConfig` (tau0_jax.configs), each a
`--set key=value`; `--help` lists them with their defaults."""

from __future__ import annotations

import argparse
import dataclasses
import time

from tau0_jax.commands.options import add_set_option


def add_arguments(p: argparse.ArgumentParser) -> None:
    # the config module is light (dataclasses only): --help lists its fields without loading JAX
    from tau0_jax.configs import ScoreInputConfig

    p.add_argument(
        "--checkpoint",
        required=True,
        help="VAM training run or checkpoint (samples the proposals; its statistics, views and geometry "
        "read the windows)",
    )
    p.add_argument("--shards", nargs="+", required=True, help="held-out shard sets (data_pipeline build directories)")
    p.add_argument("--output", required=True, help="the score input to write (PATH.array_record or PATH.npz)")
    add_set_option(
        p, "a ScoreInputConfig field, repeatable (e.g. --set num_contexts=64 --set num_sampled=4); see below"
    )
    default = ScoreInputConfig()
    rows = [
        f"  {f.name} = {getattr(default, f.name)!r}\n      {f.metadata.get('help', '')}"
        for f in dataclasses.fields(default)
    ]
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = "ScoreInputConfig fields (--set key=value), with their defaults:\n" + "\n".join(rows)


def run(args: argparse.Namespace) -> int:
    # Imported here, not at the top: `tau0 score-input --help` should not wait for JAX and the models
    import jax

    from tau0_jax.configs import ScoreInputConfig
    from tau0_jax.configs.cli import resolved
    from tau0_jax.inference import checkpoints, score_shards
    from tau0_jax.models import sharding
    from tau0_jax.policy.spec import heldout_loader_config, spec_from_checkpoint

    cfg = resolved(ScoreInputConfig(), args.overrides, "tau0 score-input")
    spec = spec_from_checkpoint(args.checkpoint)
    mesh = sharding.make_mesh(cfg.mesh, devices=jax.local_devices())
    kind, vam_cfg, vam_params = checkpoints.load_model(args.checkpoint, mesh)
    if kind != "vam":
        raise SystemExit(f"--checkpoint {args.checkpoint} holds a {kind!r} model; the proposals need a VAM checkpoint")
    t0 = time.perf_counter()
    with heldout_loader_config(spec, args.shards, memory_frames=cfg.memory_frames, seed=cfg.seed) as loader_cfg:
        weights = cfg.weights or score_shards.action_source_weights(loader_cfg)
        loader_cfg = dataclasses.replace(loader_cfg, weights=weights)
        print(
            f"score-input: {cfg.num_contexts} windows of {', '.join(args.shards)} (source weights {list(weights)}, "
            f"memory {loader_cfg.geometry.memory_frames}); sampling {cfg.num_sampled} proposal(s) per window "
            f"(the first compiles the sampler) …",
            flush=True,
        )
        with sharding.use_mesh(mesh):
            path = score_shards.build_input_from_shards(
                args.output,
                loader_cfg,
                vam_cfg=vam_cfg,
                vam_params=vam_params,
                num_contexts=cfg.num_contexts,
                num_sampled=cfg.num_sampled,
                num_perturbed=cfg.num_perturbed,
                perturb_scale=cfg.perturb_scale,
                num_steps=cfg.num_steps,
                seed=cfg.seed,
                first_context=cfg.first_context,
            )
    n = 1 + cfg.num_sampled + cfg.num_perturbed
    print(
        f"score-input: wrote {path}: {cfg.num_contexts} contexts x {n} candidates (1 logged, {cfg.num_sampled} "
        f"VAM-sampled, {cfg.num_perturbed} perturbed) in {time.perf_counter() - t0:.1f} s; score it with "
        f"`tau0 score --checkpoint {args.checkpoint} --input {path} --output SCORES.parquet`",
        flush=True,
    )
    return 0
