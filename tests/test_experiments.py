"""Every launch config in experiments/ builds, and its loader window matches its model
(VAM: the current latent only, paper Eq. 1; ACVS: its memory, Eq. 3)."""

import dataclasses
import importlib
import json
from pathlib import Path

import pytest

from tau0_jax.configs import ACVSConfig, VAMConfig

NAMES = sorted(
    p.stem for p in (Path(__file__).resolve().parent.parent / "experiments").glob("*.py") if p.stem != "__init__"
)


@pytest.mark.parametrize(
    "name",
    [
        n
        for n in NAMES
        if n
        not in (
            "pod",
            "eval_metaworld",
            "decision_bank",
            "bank_probe",
            "critic_select",
            "paired_rows",
            "critic_curve",
            "bank_lar",
            "bank_gate",
            "imagined_probe",
            "rcs_contrast",
            "rcs_habits",
            "rcs_joint_proposals",
            "rcs_phase",
            "rcs_typicality",
            "ttc_summary",
            "bank_cli",
        )
    ],
)
def test_experiment_config_builds_and_its_window_fits_the_model(name):
    module = importlib.import_module(f"experiments.{name}")
    cfg = module.config()
    assert cfg.name
    if cfg.data is not None and isinstance(cfg.model, VAMConfig | ACVSConfig):
        g = cfg.data.geometry
        assert g.n_context == cfg.model.n_context, name
        assert g.future_frames == cfg.model.future_frames, name


def test_paper_pairing_in_the_pod_experiments():
    vam = importlib.import_module("experiments.vam_pretrain_5p5b").config()
    acvs = importlib.import_module("experiments.acvs_pretrain_5b").config()
    post = importlib.import_module("experiments.acvs_posttrain").config()
    assert vam.model.n_context == 1 and acvs.model.n_context == 3
    assert post.train.init_video_from == "runs/vam_posttrain"


def test_decision_bank_relative_labels():
    from experiments.decision_bank import BankConfig, relative_labels
    from tau0_jax.configs import ConfigError

    segs = [{"name": "progress", "progress": p, "success": True} for p in (0.1, 0.2, 0.3, 0.5, 0.9)]
    got = [s["progress"] for s in relative_labels(segs, gain=2.0, decision=2)]
    assert got == pytest.approx([0.3, 0.5, 0.7, 1.0, 1.0])  # 0.5 + 2 (p - 0.2), clipped
    with pytest.raises(ValueError, match="progress segments"):
        relative_labels([{"name": "episode", "progress": 1.0}] * 5, gain=2.0, decision=2)
    with pytest.raises(ConfigError, match="cf_label_gain"):
        BankConfig(cf_label_gain=-1.0)


def test_decision_bank_refuses_a_broken_labels_file(tmp_path):
    from experiments.decision_bank import relabelled_logs

    logs = tmp_path / "counterfactual" / "reach-v3"
    logs.mkdir(parents=True)
    segs = [
        {"name": "progress", "start_s": i / 20, "end_s": (i + 1) / 20, "progress": 0.1, "success": True}
        for i in range(32)
    ]
    (logs / "a.labels.json").write_text(json.dumps({"segments": segs}))
    (logs / "b.labels.json").write_text(json.dumps({"segments": segs})[:200])  # truncated
    with pytest.raises(SystemExit, match=r"b\.labels\.json: not a branch labels file \(JSONDecodeError"):
        relabelled_logs(tmp_path, gain=2.5)
    (logs / "b.labels.json").write_text(json.dumps({"segment": segs}))  # a typo in the key
    with pytest.raises(SystemExit, match=r"b\.labels\.json: not a branch labels file \(KeyError"):
        relabelled_logs(tmp_path, gain=2.5)
    (logs / "b.labels.json").write_text(json.dumps({"segments": segs}))  # fixed: the rerun goes through
    out = relabelled_logs(tmp_path, gain=2.5) / "reach-v3"
    assert [s["progress"] for s in json.loads((out / "b.labels.json").read_text())["segments"]] == [0.5] * 32


def test_the_wide_metaworld_vam_is_the_table_vam_at_twice_the_widths():
    """experiments/vam_metaworld_wide.py is the override set the capacity axis trained with
    (experiments/README.md), nothing else changed; the benchmark refuses an unknown VAM file."""
    from experiments import eval_metaworld, vam_metaworld, vam_metaworld_wide
    from tau0_jax.configs import ConfigError, apply_overrides

    widths = ["num_attention_heads=8", "attention_head_dim=32", "ffn_dim=1024"]
    sets = [f"model.video.{w}" for w in widths]
    sets += [f"model.action.{w}" for w in ("num_attention_heads=8", "attention_head_dim=16", "ffn_dim=512")]
    narrow, wide = vam_metaworld.config(), vam_metaworld_wide.config()
    assert wide.model == apply_overrides(narrow, sets).model != narrow.model
    assert (wide.data, wide.batch, wide.train.steps) == (narrow.data, narrow.batch, narrow.train.steps)
    bench = eval_metaworld.HEADROOM
    assert dataclasses.replace(bench, vam_experiment="vam_metaworld_wide.py").vam_experiment == "vam_metaworld_wide.py"
    with pytest.raises(ConfigError, match=r"vam_experiment: no experiments/vam_huge\.py"):
        dataclasses.replace(bench, vam_experiment="vam_huge.py")
