"""The demo report: `<out>/REPORT.md` with PNG plots, from the files the demo stages wrote.

    write_report(out) -> Path        (the demo runs it as its last stage)

Plots (matplotlib, Agg backend), under `<out>/plots/`:
- `loss_<run>.png`: every loss term of a training run (metrics.jsonl) over steps, the
  total and one line per data source (a source absent from a logged batch logs exactly 0
  for that batch and is not drawn there);
- `rcs_scores.png` / `acvs_values.png`: per held-out context, the RCS score (and ACVS
  value) of each candidate (tau0_jax.inference.plots.plot_scores);
- `rollout_imagined.png` / `rollout_true.png`: contact sheets (tau0_jax.base.video_io) of the
  context + the ACVS rollout that LAR re-queried with, and context + the true future,
  decoded per view with the tiny VAE that encoded the shards; `rollout_scene.png`: the
  camera frames of the same window.

Every number in the report is read from an artefact (metrics.jsonl, scores.parquet,
ttc.json, export_check.json, the stage records), none is typed in.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from data_pipeline import labels, pipeline
from data_pipeline.episode_files import load_episode
from data_pipeline.pipeline import make_encoder
from data_pipeline.shards import ShardSet
from tau0_jax.base.fields import SOURCES
from tau0_jax.base.video_io import split_views, write_contact_sheet
from tau0_jax.demo.heldout import heldout_loader_config
from tau0_jax.demo.records import read_records
from tau0_jax.inference.plots import plot_scores, save_png
from tau0_jax.inference.score_output import read_table
from tau0_jax.models import vae

__all__ = [
    "SHARD_ENCODER",
    "decode_canvas",
    "loss_decrease",
    "loss_terms",
    "plot_losses",
    "read_metrics",
    "write_report",
    "write_rollout_sheets",
    "write_scene_sheet",
]

SHARD_ENCODER = "vae-tiny:0"  # the encoder spec the demo's `data_pipeline build` used
_NOT_LOSSES = (
    "lr",
    "grad_norm",
    "skipped",
    "step_finite",
    "step_time_s",
    "samples_per_s",
    "tokens_per_s",
    "model_flops_per_s_per_device",
    "mfu",
)


# ----------------------------------------------------------------------------------------
# Training metrics
# ----------------------------------------------------------------------------------------


def read_metrics(run_dir: str | Path) -> list[dict]:
    """The rows of `<run_dir>/metrics.jsonl` (one per logged step), in file order."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no training metrics (did `tau0 train` run with this run_dir?)")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def loss_terms(rows: list[dict]) -> dict[str, list[str]]:
    """{term: [sources]}: `loss` plus each loss term ('video', 'action', 'reward', ...) with
    the sources it is logged for as '<term>/<source>' (counts like '<term>/weight' excluded)."""
    keys = set().union(*(r.keys() for r in rows)) - {"step"}
    terms = sorted(k for k in keys if "/" not in k and k not in _NOT_LOSSES and k != "loss")
    return {"loss": [], **{t: [s for s in SOURCES if f"{t}/{s}" in keys] for t in terms}}


def loss_decrease(rows: list[dict], n: int = 3) -> tuple[float, float]:
    """(mean loss of the first n logged steps, mean of the last n)."""
    losses = [r["loss"] for r in rows if "loss" in r]
    if len(losses) < 2 * n:
        n = max(1, len(losses) // 2)
    return float(np.mean(losses[:n])), float(np.mean(losses[-n:]))


def plot_losses(rows: list[dict], path: str | Path, title: str) -> Path:
    # matplotlib loads only when a plot is drawn, and its Agg backend must be chosen before pyplot loads
    import matplotlib

    matplotlib.use("Agg")
    # pyplot only now, after the backend is chosen
    import matplotlib.pyplot as plt

    terms = loss_terms(rows)
    fig, axes = plt.subplots(1, len(terms), figsize=(3.6 * len(terms), 3.0), squeeze=False)
    steps = np.array([r["step"] for r in rows])
    for ax, (term, sources) in zip(axes[0], terms.items(), strict=True):
        ax.plot(steps, [r.get(term, np.nan) for r in rows], color="black", lw=1.8, label="all")
        for s in sources:
            vals = np.array([r.get(f"{term}/{s}", np.nan) for r in rows], np.float64)
            vals[vals == 0.0] = np.nan  # the source was not in that batch
            if np.isfinite(vals).any():
                ax.plot(steps, vals, lw=1.0, marker=".", ms=3, label=s)
        ax.set_title(term, fontsize=10)
        ax.set_xlabel("step", fontsize=8)
        ax.set_yscale("log")
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    return save_png(fig, path)


# ----------------------------------------------------------------------------------------
# Decoded rollouts
# ----------------------------------------------------------------------------------------


def decode_canvas(encoder, canvas: np.ndarray, num_views: int) -> np.ndarray:
    """Latent canvas [T, h, V·w, z] -> decoded video canvas [1 + 4(T-1), 16h, V·16w, 3] in
    [-1, 1]: each view decoded separately (as it was encoded), then put side by side again."""
    views = split_views(canvas, num_views)  # [V, T, h, w, z]
    video = np.asarray(vae.decode(encoder.cfg, encoder.params, jnp.asarray(views, jnp.float32)))  # [V, F, H, W, 3]
    v, f, h, w, c = video.shape
    return video.transpose(1, 2, 0, 3, 4).reshape(f, h, v * w, c)


def write_rollout_sheets(npz_path: str | Path, plots: str | Path, encoder_spec: str = SHARD_ENCODER) -> dict[str, Path]:
    """Contact sheets of the context + imagined future (ACVS rollout j*) and the context +
    true future of the same held-out window, decoded with the shards' VAE."""
    z = np.load(npz_path)
    context, view_mask = z["context_latents"], z["view_mask"]
    num_views = int(view_mask.shape[0])
    encoder = make_encoder(encoder_spec)
    present = [bool(x) for x in view_mask]
    out = {}
    for name, future in (("imagined", z["rollouts"][int(z["chosen"])]), ("true", z["true_future"])):
        video = decode_canvas(encoder, np.concatenate([context, future], 0), num_views)
        out[name] = write_contact_sheet(Path(plots) / f"rollout_{name}.png", video, num_views, view_present=present)
    return out


def write_scene_sheet(out: str | Path, npz_path: str | Path, plots: str | Path) -> Path | None:
    """Contact sheet of the camera frames (the ingested episode's pixels, not latents) that the
    rollout's held-out window covers: its context and true future, one row per canvas view."""
    out, z = Path(out), np.load(npz_path)
    if "window" not in z.files:
        return None
    _, _, episode, current = (int(x) for x in z["window"])
    ref = ShardSet.open(out / "shards" / "heldout").episodes[episode]
    frames = load_episode(out / "episodes" / "heldout" / ref.source / f"{ref.episode_id}.npz").frames
    if not frames:  # an episode file without camera frames: nothing to show
        return None
    g = heldout_loader_config(out).geometry
    first = g.video_frames_of_latent(current - g.memory_frames)[0]
    last = g.video_frames_of_latent(current + g.future_frames)[1]
    views = [str(v) for v in z["views"]]
    size = next(iter(frames.values())).shape[1:3]
    canvas = np.concatenate(
        [
            frames[v][first : last + 1] if v in frames else np.zeros((last + 1 - first, *size, 3), np.uint8)
            for v in views
        ],
        axis=2,
    )
    return write_contact_sheet(
        Path(plots) / "rollout_scene.png", canvas, len(views), view_present=[v in frames for v in views]
    )


# ----------------------------------------------------------------------------------------
# REPORT.md
# ----------------------------------------------------------------------------------------


def _md_table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
    return "\n".join(lines)


def _fmt(x, digits: int = 4) -> str:
    return "–" if x is None else f"{x:.{digits}g}" if isinstance(x, float) else str(x)


def _data_section(out: Path) -> list[str]:
    raw = sorted(p for p in (out / "raw").rglob("*") if p.is_file() and p.suffix in (".mcap", ".mp4"))
    by_dir: dict[str, int] = {}
    for p in raw:
        key = str(p.parent.relative_to(out / "raw"))
        by_dir[key] = by_dir.get(key, 0) + 1
    lines = [
        "## 1. Data (SYNTHETIC)",
        "",
        (
            "Procedurally rendered table scenes with a scripted gripper policy (`data_pipeline.synthetic`), "
            "written as real files: MCAP logs in ROS 2 and Foxglove encodings and egocentric MP4s with JSON "
            "sidecars. **This is synthetic demo data, not robot data.**"
        ),
        "",
        _md_table(["raw directory", "files"], [[f"`raw/{k}/`", v] for k, v in by_dir.items()]),
        "",
    ]
    for split in ("train", "heldout"):
        d = out / "shards" / split
        if (d / "index.json").exists():
            lines += [f"Shards `shards/{split}/`:", "", "```", pipeline.format_inspect(pipeline.inspect(d)), "```", ""]
    return lines


def _training_section(out: Path, records: dict, plots: Path) -> list[str]:
    lines = [
        "## 2. Training (`tau0 train`; VAM interrupted once by SIGTERM and resumed)",
        "",
        (
            "Both runs side by side on the 2-device mesh (fsdp = 2), loader over `shards/train/`, checkpoints "
            "under `<run>/checkpoints/`. The VAM run got SIGTERM half-way (a preemption: it saved a checkpoint "
            "and exited); the same command then resumed from that checkpoint, and its step counter and "
            "metrics.jsonl continue where it stopped."
        ),
        "",
    ]
    rows = []
    for run in ("vam", "acvs"):
        metrics = read_metrics(out / run)
        first, last = loss_decrease(metrics)
        plot_losses(metrics, plots / f"loss_{run}.png", f"{run.upper()} training losses (metrics.jsonl)")
        res = records.get("train", {}).get(run, {})
        rows.append(
            [
                run.upper(),
                res.get("final_step"),
                _fmt(res.get("sigterm_after_step")),
                _fmt(res.get("checkpoint_step") if "resumed_from_step" in res else None),
                _fmt(res.get("resumed_from_step")),
                _fmt(first),
                _fmt(last),
                "yes" if last < first else "**no**",
                _fmt(res.get("seconds"), 3),
            ]
        )
    lines += [
        _md_table(
            [
                "model",
                "steps",
                "SIGTERM after step",
                "checkpoint at interruption",
                "resumed from",
                "loss (first 3 logs)",
                "loss (last 3 logs)",
                "decreased",
                "seconds",
            ],
            rows,
        ),
        "",
    ]
    lines += ["![VAM losses](plots/loss_vam.png)", "", "![ACVS losses](plots/loss_acvs.png)", ""]
    return lines


REWARD_SHAPES = {  # the label shapes the report compares (LoaderConfig.rewards)
    "default (0.545 / s)": {},
    "short horizon (0.05 / s, failure 2, baseline 0.1)": {
        "discount_per_second": 0.05,
        "failure_value": 2.0,
        "baseline": 0.1,
    },
}


def labelled_episode(shard_dir: Path):
    """The episode (of the first 50) with the most subtask segments, successful ones first
    (None if none has segments)."""
    shards = ShardSet.open(shard_dir)
    best, key = None, (0, 0)
    for ref in shards.episodes[:50]:
        ep = shards.read_episode(ref, latent_range=(0, 1))
        k = (sum(s.success for s in ep.segments), len(ep.segments))
        if ep.segments and k > key:
            best, key = ep, k
    return best


def plot_reward_curves(ep, path: str | Path) -> Path:
    """One episode's dense reward labels under each of REWARD_SHAPES, over control time."""
    # matplotlib loads only when a plot is drawn, and its Agg backend must be chosen before pyplot loads
    import matplotlib

    matplotlib.use("Agg")
    # pyplot only now, after the backend is chosen
    import matplotlib.pyplot as plt

    t = np.arange(ep.num_steps) / ep.control_hz
    fig, ax = plt.subplots(figsize=(7.0, 3.0))
    for name, shape in REWARD_SHAPES.items():
        r, m = labels.labels_for(ep, **shape)
        ax.plot(t, np.where(m > 0, r, np.nan), lw=1.5, label=name)
    for seg in ep.segments:
        ax.axvline(seg.end / ep.control_hz, color="grey", lw=0.6, ls=":")
    ax.set_xlabel("time [s]", fontsize=8)
    ax.set_ylabel("reward label", fontsize=8)
    ax.set_title(f"{ep.episode_id} ({ep.source}, {ep.outcome}): {len(ep.segments)} segments", fontsize=9)
    ax.legend(fontsize=7)
    ax.tick_params(labelsize=7)
    return save_png(fig, path)


def _reward_section(out: Path, plots: Path) -> list[str]:
    ep = labelled_episode(out / "shards" / "train") if (out / "shards" / "train").exists() else None
    if ep is None:
        return []
    plot_reward_curves(ep, plots / "reward_curves.png")
    return [
        "### Reward labels (computed by the loader from the stored segments)",
        "",
        (
            "A successful segment k labels step t with b_k + γ^(e_k − 1 − t)·(p_k − b_k) (γ = discount per "
            "second^(1 / control Hz), b_k the progress reached before it, b_1 = the baseline); a failed one "
            "with −(failure value). The shape is `LoaderConfig.rewards` (data_pipeline.labels): the two curves "
            "below come from the same shards, no rebuild."
        ),
        "",
        "![reward labels](plots/reward_curves.png)",
        "",
    ]


def _scores_section(out: Path, plots: Path) -> list[str]:
    table = read_table(out / "scores.parquet")
    cols = table.to_pydict()
    plot_scores(table, plots / "rcs_scores.png", column="rcs_score")
    has_value = "acvs_value" in cols
    if has_value:
        plot_scores(table, plots / "acvs_values.png", column="acvs_value")
    kinds = list(dict.fromkeys(cols["candidate_kind"]))
    rows = []
    for k in kinds:
        sel = [i for i, x in enumerate(cols["candidate_kind"]) if x == k]
        row = [k, len(sel), _fmt(float(np.mean([cols["rcs_score"][i] for i in sel])))]
        if has_value:
            row.append(_fmt(float(np.mean([cols["acvs_value"][i] for i in sel]))))
        rows.append(row)
    ctx = np.array(cols["context_id"])
    spread = (
        float(np.mean([np.ptp(np.array(cols["acvs_value"])[ctx == c]) for c in np.unique(ctx)])) if has_value else None
    )
    best_logged = []
    for c in np.unique(ctx):
        sel = np.flatnonzero(ctx == c)
        best_logged.append(cols["candidate_kind"][sel[int(np.argmax(np.array(cols["rcs_score"])[sel]))]] == "logged")
    lines = [
        "## 3. Offline scores (`tau0 score` -> `scores.parquet`)",
        "",
        f"{len(np.unique(ctx))} held-out windows (robot and failure episodes never trained on), "
        f"{table.num_rows} candidates: the logged chunk, VAM action-only samples, and the logged chunk "
        "plus Gaussian noise. RCS = −(re-denoising error), K = 4 shared flow times and noises"
        + ("; ACVS value = max predicted dense reward of the candidate's rollout." if has_value else "."),
        "",
        _md_table(["candidate kind", "rows", "mean RCS"] + (["mean ACVS value"] if has_value else []), rows),
        "",
        f"The logged chunk has the best RCS in {sum(best_logged)} of {len(best_logged)} contexts."
        + (
            f" ACVS value spread over the candidates of a context (max − min, mean over contexts): "
            f"{_fmt(spread)}, against a spread over contexts of {_fmt(float(np.ptp(cols['acvs_value'])))}: "
            "values near equal across candidates mean the tiny ACVS has not (yet) learned to tell the "
            "chunks apart."
            if has_value
            else ""
        ),
        "",
        "![RCS scores](plots/rcs_scores.png)",
        "",
    ]
    if has_value:
        lines += ["![ACVS values](plots/acvs_values.png)", ""]
    return lines


def _ttc_section(out: Path, plots: Path) -> list[str]:
    ttc = json.loads((out / "ttc.json").read_text())
    rows = []
    for d in ttc["decisions"]:
        t = d["timings_s"]
        rows.append(
            [
                d["context_id"],
                d["label"],
                d["branch"],
                _fmt(max(d["rcs"])),
                "–" if d["J"] is None else ", ".join(f"{x:.3g}" for x in d["J"]),
                _fmt(d["chosen_rollout"]),
                _fmt(d["mse_to_logged"]["chosen"]),
                _fmt(d["mse_to_logged"]["proposals_mean"]),
                " / ".join(f"{k} {1e3 * v:.0f}" for k, v in t.items()),
            ]
        )
    lines = [
        "## 4. Test-time computation (`select_action`)",
        "",
        (
            f"One decision per held-out context. γ = {ttc['gamma']:.4g}: the median over those contexts of the "
            "best RCS of their proposals (`calibrate_gamma` on a first pass with γ = −∞; each context's rng is "
            "fixed, so the decisions see the same proposals), so about half take the ACVS + LAR branch; here "
            f"{sum(d['branch'] == 'lar' for d in ttc['decisions'])} of {len(ttc['decisions'])} did. "
            f"N = {len(ttc['decisions'][0]['rcs'])} proposals per decision."
        ),
        "",
        _md_table(
            [
                "context",
                "γ",
                "branch",
                "best RCS",
                "J (ACVS value per candidate)",
                "j*",
                "MSE to logged: chosen",
                "MSE to logged: proposals",
                "time (ms)",
            ],
            rows,
        ),
        "",
        (
            "MSE to logged: mean squared difference (normalised units, observed dims) between the chosen chunk, or "
            "the average proposal, and the held-out logged chunk; over all decisions "
            f"{_fmt(float(np.mean([d['mse_to_logged']['chosen'] for d in ttc['decisions']])))} for the chosen chunk vs "
            f"{_fmt(float(np.mean([d['mse_to_logged']['proposals_mean'] for d in ttc['decisions']])))} for a proposal "
            "on average. Times are per stage; the first decision's (and the first ACVS + LAR's) include "
            "compilation."
        ),
        "",
    ]
    if (out / "ttc_rollouts.npz").exists() and "rollouts" in np.load(out / "ttc_rollouts.npz").files:
        z = np.load(out / "ttc_rollouts.npz")
        scene = write_scene_sheet(out, out / "ttc_rollouts.npz", plots)
        sheets = write_rollout_sheets(out / "ttc_rollouts.npz", plots)
        lines += [
            (
                f"The ACVS branch on context {int(z['context_id'])}. Contact sheets: one row per canvas view "
                f"({', '.join(str(v) for v in z['views'])}; grey = view absent), one column per video frame, "
                "context first, then the future."
            ),
            "",
        ]
        if scene is not None:
            lines += [
                "Camera frames of the window (the ingested pixels):",
                "",
                f"![scene]({scene.relative_to(out)})",
                "",
            ]
        lines += [
            (
                "Latents decoded with the tiny VAE that encoded the shards. Its weights are random (there is no "
                "pretrained tiny Wan VAE), so the decoded frames are not pictures of the scene; compare the "
                "imagined future with the true one."
            ),
            "",
            f"Imagined (ACVS rollout j* = {int(z['chosen'])}, the LAR condition):",
            "",
            f"![imagined]({sheets['imagined'].relative_to(out)})",
            "",
            "True future of the same window:",
            "",
            f"![true]({sheets['true'].relative_to(out)})",
            "",
        ]
    return lines


def _export_section(out: Path) -> list[str]:
    check = json.loads((out / "export_check.json").read_text())
    rows = [
        [
            k,
            _fmt(v["max_abs_err"], 3),
            _fmt(v["max_abs_ref"], 3),
            f"{v['rel_err']:.2e}",
            "yes" if v["reproduced"] else "**no**",
        ]
        for k, v in check.items()
        if isinstance(v, dict)
    ]
    return [
        "## 5. PyTorch export (`tau0 export-torch` -> `torch/`)",
        "",
        (
            f"The same {check['contexts']} held-out inputs through JAX (the training checkpoint) and PyTorch "
            f"(`tau0_jax.torch_models.from_pretrained`), fp32; reproduced = max error ≤ {check['tolerance_rel']:g} × "
            "output magnitude."
        ),
        "",
        _md_table(["output", "max abs error", "max abs output", "relative", "reproduced"], rows),
        "",
    ]


def _timing_section(records: dict) -> list[str]:
    rows = [[r["stage"], r["what"], f"{r['seconds']:.1f}", r["finished"]] for r in records.values()]
    total = sum(r["seconds"] for r in records.values())
    return [
        "## 6. Timing per stage",
        "",
        _md_table(["stage", "what", "seconds", "finished (UTC)"], rows + [["**total**", "", f"{total:.1f}", ""]]),
        "",
        "Wall-clock seconds on this machine (2 CPU devices), without this report stage.",
        "",
    ]


def write_report(out: str | Path) -> Path:
    """Write `<out>/REPORT.md` and `<out>/plots/*.png` from the demo's artefacts."""
    out = Path(out)
    plots = out / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    records = read_records(out)
    sizes = json.loads((out / ".demo" / "sizes.json").read_text()) if (out / ".demo" / "sizes.json").exists() else {}
    lines = [
        "# tau0-jax demo report",
        "",
        (
            f"`python -m tau0_jax.demo` ({sizes.get('name', '?')} sizes) on 2 CPU devices. **All data here is "
            "SYNTHETIC** and the models are CPU-sized (`tau0_jax.demo.configs`: `vam_tiny_demo`, "
            "`acvs_tiny_demo`): the numbers show that every stage runs and connects, not model quality."
        ),
        "",
    ]
    lines += _data_section(out)
    lines += _reward_section(out, plots)
    lines += _training_section(out, records, plots)
    lines += _scores_section(out, plots)
    lines += _ttc_section(out, plots)
    lines += _export_section(out)
    lines += _timing_section(records)
    path = out / "REPORT.md"
    path.write_text("\n".join(lines))
    return path
