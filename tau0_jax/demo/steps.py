"""The demo's steps that have no CLI of their own (run by `python -m tau0_jax.demo --step NAME`,
each in a fresh interpreter like the CLI stages; see tau0_jax.demo).

    score-input   held-out windows -> score_input.array_record (inference.score_shards)
                  + their true future latents (score_input_futures.npz, for the report)
    ttc           select_action on held-out contexts, γ calibrated on their best RCS -> ttc.json,
                  ttc_rollouts.npz (the ACVS rollouts of the decisions that took that branch)
    export-check  the PyTorch exports against JAX on the same held-out inputs -> export_check.json
    report        REPORT.md + plots (tau0_jax.demo.report)
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np

from data_pipeline.loader import Loader
from tau0_jax.base.context import Context
from tau0_jax.configs import MeshConfig, TTCConfig
from tau0_jax.demo import report as report_lib
from tau0_jax.demo.heldout import heldout_loader_config
from tau0_jax.demo.records import Sizes
from tau0_jax.inference import score_shards
from tau0_jax.inference import ttc as ttc_lib
from tau0_jax.inference import vam as vam_inference
from tau0_jax.inference.checkpoints import load_model
from tau0_jax.inference.score_input import ScoreInput, batch_context
from tau0_jax.models import acvs, sharding
from tau0_jax.models.acvs import ACVS
from tau0_jax.models.vam import VAM

REL_TOL = 1e-4  # export check: max |torch - jax| <= REL_TOL * max |jax|


def _mesh():
    return sharding.make_mesh(MeshConfig(data=-1, fsdp=1, tensor=1))


def score_input(out: Path, sizes: Sizes) -> None:
    loader_cfg = heldout_loader_config(out)
    _, vam_cfg, vam_params = load_model(out / "vam", _mesh())
    path = score_shards.build_input_from_shards(
        out / "score_input.array_record",
        loader_cfg,
        vam_cfg=vam_cfg,
        vam_params=vam_params,
        num_contexts=sizes.score_contexts,
        num_sampled=sizes.sampled,
        num_perturbed=sizes.perturbed,
        seed=0,
    )
    loader = Loader(loader_cfg, process_index=0, process_count=1)
    samples = loader.samples()  # the same stream build_input_from_shards read: context i is sample i
    picked = [s for s in (samples[i] for i in range(sizes.score_contexts)) if s is not None]
    assert len(picked) == sizes.score_contexts  # grain's None marks a filtered-out element; none is filtered
    np.savez(
        out / "score_input_futures.npz",
        future_latents=np.stack([s["latents"][vam_cfg.n_context :] for s in picked]),  # [C, H_v, H, V·W, C_z]
        windows=np.stack([s["window"] for s in picked]),  # [C, 4] (source id, set, episode, current latent)
        views=np.array(loader.layout.views),
    )
    print(
        f"wrote {path}: {sizes.score_contexts} held-out contexts x {1 + sizes.sampled + sizes.perturbed} "
        f"candidates (1 logged, {sizes.sampled} VAM-sampled, {sizes.perturbed} perturbed); jax {jax.__version__}"
    )


def ttc(out: Path, sizes: Sizes) -> None:
    mesh = _mesh()
    _, vam_cfg, vam_params = load_model(out / "vam", mesh)
    _, acvs_cfg, acvs_params = load_model(out / "acvs", mesh)
    inp = ScoreInput(out / "score_input.array_record")
    futures = np.load(out / "score_input_futures.npz")
    decisions, rollouts = [], {}

    def decide(c: int, g: float, label: str) -> float:
        batch = inp.read(c, c + 1)
        cfg = TTCConfig.paper(num_candidates=sizes.ttc_candidates, gamma=g)  # the demo shows Alg. 1 and 2
        action, rec = ttc_lib.select_action(
            VAM(vam_cfg, vam_params),
            batch_context(batch),
            jax.random.fold_in(jax.random.key(0), c),
            ttc=cfg,
            acvs=ACVS(acvs_cfg, acvs_params),
        )
        mask, logged = batch["action_mask"][0], batch["candidates"][0, 0]  # candidate 0 is the logged chunk
        mse = lambda a: float(((np.asarray(a) - logged) ** 2 * mask).sum() / max(mask.sum(), 1))
        d = {
            "context_id": int(batch["context_id"][0]),
            "label": label,
            "gamma": g,
            "branch": rec.branch,
            "rcs": rec.scores.tolist(),
            "best": rec.best,
            "J": None if rec.J is None else rec.J.tolist(),
            "chosen_rollout": rec.chosen_rollout,
            "timings_s": rec.timings,
            "mse_to_logged": {
                "chosen": mse(action),
                "proposals_mean": float(np.mean([mse(a) for a in rec.candidates])),
            },
        }
        decisions.append(d)
        print(
            f"context {d['context_id']} ({label}): branch={rec.branch} best RCS={rec.scores[rec.best]:.4g} "
            f"J={None if rec.J is None else np.round(rec.J, 3).tolist()} "
            f"total {rec.timings['total'] * 1e3:.0f} ms",
            flush=True,
        )
        if rec.rollouts is not None and not rollouts:
            rollouts.update(
                context_id=d["context_id"],
                rollouts=rec.rollouts,
                chosen=rec.chosen_rollout,
                J=rec.J,
                rewards=rec.rewards,
                context_latents=batch["context_latents"][0],
                view_mask=batch["view_mask"][0],
                true_future=futures["future_latents"][c],
                window=futures["windows"][c],
                views=futures["views"],
            )
        return float(rec.scores[rec.best])

    # γ calibration (paper §6.2): the median of the best RCS that these decisions see. A first
    # pass with γ = -inf only proposes and scores (each context's rng is fixed, so the second
    # pass sees the same proposals and scores); then about half the decisions take ACVS + LAR.
    best = [decide(c, float("-inf"), "calibration") for c in range(len(inp))]
    gamma = ttc_lib.calibrate_gamma(np.array(best), 0.5)
    decisions.clear()
    print(f"γ = {gamma:.4g} (median best RCS over {len(inp)} held-out contexts)", flush=True)
    for c in range(len(inp)):  # every held-out context: each decision is milliseconds once compiled
        decide(c, gamma, "calibrated γ")
    if not rollouts:  # no decision needed ACVS: show the branch once on context 0 with γ = +inf
        decide(0, float("inf"), "γ = +inf (forced ACVS + LAR)")
    inp.close()
    np.savez(out / "ttc_rollouts.npz", allow_pickle=False, **{k: np.asarray(v) for k, v in rollouts.items()})
    (out / "ttc.json").write_text(
        json.dumps(
            {"gamma": gamma, "gamma_quantile": 0.5, "calibration_best_rcs": best, "decisions": decisions}, indent=1
        )
    )
    print(f"wrote {out / 'ttc.json'} ({len(decisions)} decisions) and {out / 'ttc_rollouts.npz'}")


def _rel_err(got, want) -> dict:
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    err, scale = float(np.abs(got - want).max()), float(np.abs(want).max())
    return {
        "max_abs_err": err,
        "max_abs_ref": scale,
        "rel_err": err / max(scale, 1e-30),
        "reproduced": bool(err <= REL_TOL * max(scale, 1e-30)),
    }


def export_check(out: Path, sizes: Sizes) -> None:
    """Same held-out inputs through JAX (the training checkpoint) and PyTorch (the export):
    VAM action-only sampling (cached video pass + Euler steps) and the ACVS velocities."""
    # PyTorch (the `torch` extra) loads only for this step
    import torch

    from tau0_jax.torch_models import from_pretrained

    torch.set_num_threads(2)
    mesh = _mesh()
    inp = ScoreInput(out / "score_input.array_record")
    n = min(4, len(inp))
    b = inp.read(0, n)
    fut = np.load(out / "score_input_futures.npz")["future_latents"][:n]
    rng = np.random.default_rng(0)
    t = lambda x: torch.from_numpy(np.ascontiguousarray(np.asarray(x, np.float32)))
    to_torch = lambda x: t(x).permute(0, 4, 1, 2, 3)  # [B, T, H, W, C] -> diffusers [B, C, T, H, W]
    result = {"contexts": n, "tolerance_rel": REL_TOL}

    _, vam_cfg, vam_params = load_model(out / "vam", mesh)
    vam_params = jax.device_get(vam_params)
    cands = b["candidates"][:, :2]  # [B, 2, H_a, A]
    noise = rng.standard_normal(cands.shape).astype(np.float32)
    future_noise = rng.standard_normal(fut.shape).astype(np.float32)
    kw = {"num_steps": 5, "shift": 1.0}
    ctx = batch_context(b)
    ref = jax.jit(vam_inference.sample_actions, static_argnames=("num_steps", "shift"))(
        VAM(vam_cfg, vam_params), ctx, noise, future_noise, **kw
    )
    model = from_pretrained(out / "torch" / "vam")
    torch_ctx = Context(
        to_torch(b["context_latents"]),
        t(b["text"]),
        t(b["state"]),
        t(b["state_mask"]),
        t(b["view_mask"]),
        t(b["action_mask"]),
    )
    got = model.sample_actions(torch_ctx, t(noise), to_torch(future_noise), **kw)
    result["vam_sample_actions"] = _rel_err(got.numpy(), ref)

    _, acvs_cfg, acvs_params = load_model(out / "acvs", mesh)
    acvs_params = jax.device_get(acvs_params)
    ctx = b["context_latents"][:, vam_cfg.n_context - acvs_cfg.n_context :]
    latents = np.concatenate([ctx, fut], 1).astype(np.float32)  # clean context + true future
    u_z = np.concatenate([np.zeros((n, acvs_cfg.n_context)), rng.uniform(0.1, 0.9, (n, fut.shape[1]))], 1)
    x_u = latents.copy()
    x_u[:, acvs_cfg.n_context :] = (1 - u_z[:, acvs_cfg.n_context :, None, None, None]) * fut + u_z[
        :, acvs_cfg.n_context :, None, None, None
    ] * rng.standard_normal(fut.shape)
    actions, amask = b["candidates"][:, 0], b["action_mask"]
    rewards = rng.standard_normal((n, acvs_cfg.action_horizon)).astype(np.float32)
    u_r = rng.uniform(0.1, 0.9, (n,)).astype(np.float32)
    v_z, v_r = jax.jit(acvs.forward, static_argnums=0)(
        acvs_cfg,
        acvs_params,
        x_u.astype(np.float32),
        u_z.astype(np.float32),
        b["text"],
        actions,
        amask,
        rewards,
        u_r,
        view_mask=b["view_mask"],
    )
    model = from_pretrained(out / "torch" / "acvs")
    with torch.no_grad():
        tz, tr = model(
            to_torch(x_u), t(u_z), t(b["text"]), t(actions), t(amask), t(rewards), t(u_r), view_mask=t(b["view_mask"])
        )
    result["acvs_video_velocity"] = _rel_err(tz.permute(0, 2, 3, 4, 1).numpy(), v_z)
    result["acvs_reward_velocity"] = _rel_err(tr.numpy(), v_r)
    inp.close()
    result["reproduced"] = all(v["reproduced"] for v in result.values() if isinstance(v, dict))
    (out / "export_check.json").write_text(json.dumps(result, indent=1))
    for k, v in result.items():
        if isinstance(v, dict):
            print(
                f"{k:<22} max |torch - jax| = {v['max_abs_err']:.3g} (output scale {v['max_abs_ref']:.3g}, "
                f"relative {v['rel_err']:.2e}) {'OK' if v['reproduced'] else 'MISMATCH'}"
            )
    if not result["reproduced"]:
        raise SystemExit(
            f"export check failed: PyTorch does not reproduce JAX within {REL_TOL} (see export_check.json)"
        )


def report(out: Path, sizes: Sizes) -> None:
    path = report_lib.write_report(out)
    print(f"wrote {path}")


STEPS = {"score-input": score_input, "ttc": ttc, "export-check": export_check, "report": report}
