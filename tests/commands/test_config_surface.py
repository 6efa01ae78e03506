"""One config surface: `tau0 score` and `tau0 eval` list their config's fields in `--help`,
take `--set`, print the resolved config, keep the old flags as aliases that warn, and refuse
an alias that disagrees with a `--set` of its key, and an unknown key, naming them."""

from __future__ import annotations

import argparse
import json

import pytest

from tau0_jax.commands import cli
from tau0_jax.commands import eval as eval_command
from tau0_jax.commands import score as score_command
from tau0_jax.configs import ConfigError, EvalConfig, ScoreConfig, TTCConfig
from tau0_jax.configs.cli import describe_fields, field_help

SCORE = ["score", "--checkpoint", "c", "--input", "i", "--output", "o"]


def _help(command: str, capsys) -> str:
    with pytest.raises(SystemExit) as e:
        cli.main([command, "--help"])
    assert e.value.code == 0
    return capsys.readouterr().out


def test_help_lists_the_config_fields_with_their_defaults(capsys):
    score_help = _help("score", capsys)
    for line in ("  rcs_times = 4", "  rcs_weighting = 'velocity'", "  mesh.fsdp = 1", "  part_size = 64"):
        assert line + "\n" in score_help
    assert "K, the flow times each candidate is re-noised at" in score_help  # the field's comment
    eval_help = _help("eval", capsys)
    for line in ("  ttc.rcs_times = 4", "  ttc.num_candidates = 4", "  ttc.guidance.kind = 'none'", "  episodes = 10"):
        assert line + "\n" in eval_help
    assert "  remote.url = 'ws://127.0.0.1:8000'\n" in eval_help
    assert "--num-candidates V    --set ttc.num_candidates=V" in eval_help  # an old flag, with its new spelling
    # every field of the configs is listed, under the name --set takes
    for cfg, text in ((ScoreConfig(), score_help), (EvalConfig(), eval_help)):
        keys = [line.split(" = ")[0].strip() for line in describe_fields(cfg) if " = " in line]
        assert keys and all(f"  {k} = " in text for k in keys)
    assert field_help(EvalConfig)["tasks"].startswith("Meta-World tasks")  # inherited from SimSceneConfig


def _resolve(surface, argv: list[str], prog: str):
    p = argparse.ArgumentParser()
    (score_command if surface is score_command.SURFACE else eval_command).add_arguments(p)
    return surface.resolve(p.parse_args(argv), prog)


def test_set_and_the_old_flags_resolve_to_one_config(capsys):
    argv = ["--out", "x", "--set", "tasks=reach-v3,push-v3", "--set", "ttc.rcs_times=8", "--episodes", "3"]
    cfg = _resolve(eval_command.SURFACE, argv, "tau0 eval")
    assert cfg.tasks == ("reach-v3", "push-v3") and cfg.ttc.rcs_times == 8 and cfg.episodes == 3
    out, err = capsys.readouterr()
    assert out == ""  # stdout is for results; the config and the warnings go to stderr
    assert err.startswith(
        "tau0 eval: --episodes is deprecated, use --set episodes=3 (--episodes goes in the next release)\n"
        "tau0 eval: config EvalConfig, the fields set"
    )
    assert '  tasks=["reach-v3", "push-v3"]\n' in err and "  ttc.rcs_times=8\n" in err and "  episodes=3" in err
    assert "seed=" not in err  # the defaults are not repeated
    # an old --guidance gives its kind the default scale, unless a scale is set
    cfg = _resolve(eval_command.SURFACE, ["--out", "x", "--guidance", "cfg"], "tau0 eval")
    assert (cfg.ttc.guidance.kind, cfg.ttc.guidance.scale) == ("cfg", 1.5)
    argv = ["--out", "x", "--guidance", "cfg", "--set", "ttc.guidance.scale=2.5"]
    assert _resolve(eval_command.SURFACE, argv, "tau0 eval").ttc.guidance.scale == 2.5
    # the unprefixed TTC keys `tau0 eval --set` took still reach ttc, and say so
    capsys.readouterr()
    assert _resolve(eval_command.SURFACE, ["--out", "x", "--set", "gamma=0.5"], "tau0 eval").ttc.gamma == 0.5
    assert "--set gamma=0.5 is deprecated, use --set ttc.gamma=0.5" in capsys.readouterr().err
    # switches and several-valued flags
    argv = ["--out", "x", "--no-sheets", "--oracle", "--heldout-shards", "a", "b"]
    cfg = _resolve(eval_command.SURFACE, argv, "tau0 eval")
    assert (cfg.sheets, cfg.oracle, cfg.heldout_shards) == (False, True, ("a", "b"))
    cfg = _resolve(score_command.SURFACE, [*SCORE[1:], "--fsdp", "2", "--no-progress"], "tau0 score")
    assert (cfg.mesh.fsdp, cfg.progress) == (2, False)
    capsys.readouterr()
    assert _resolve(score_command.SURFACE, SCORE[1:], "tau0 score") == ScoreConfig()
    assert capsys.readouterr().err == ""  # the defaults: nothing to say


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            [*SCORE, "--rcs-times", "3", "--set", "rcs_times=5"],
            "--rcs-times 3 and --set rcs_times=5 disagree (--rcs-times is the old name of rcs_times)",
        ),
        (
            ["eval", "--out", "x", "--num-candidates", "2", "--set", "ttc.num_candidates=6"],
            "--num-candidates 2 and --set ttc.num_candidates=6 disagree",
        ),
        ([*SCORE, "--set", "rcs_time=3"], "unknown config key 'rcs_time': ScoreConfig has no field 'rcs_time'"),
        (["eval", "--out", "x", "--set", "ttc.rcs_time=3"], "unknown config key 'ttc.rcs_time'"),
        ([*SCORE, "--set", "rcs_weighting=u2"], "rcs_weighting: 'u2' is not one of ['velocity', 'x0']"),
        (["eval", "--out", "x"], "tasks: name the Meta-World tasks, e.g. --set tasks=reach-v3,push-v3"),
    ],
)
def test_bad_settings_are_refused_naming_them(argv, message, capsys):
    """Refused before anything loads (no checkpoint, no simulator: the paths are fake)."""
    assert cli.main(argv) == 2
    assert message in capsys.readouterr().err


def test_make_policy_reads_the_eval_config():
    pytest.importorskip("metaworld", reason="the `sim` extra (metaworld, mujoco) is not installed")
    from tau0_jax.sim import policies

    cfg = EvalConfig(horizon=6, seed=4, ttc=TTCConfig(num_candidates=3))
    assert policies.make_policy("random", cfg).horizon == 6
    assert policies.variant_ttc("vam-rcs", cfg).num_candidates == 3


def test_an_eval_run_takes_its_settings_from_set(tmp_path, capsys):
    """`--set` reaches the run: the random row's chunks and the episode cap are the ones set."""
    pytest.importorskip("metaworld", reason="the `sim` extra (metaworld, mujoco) is not installed")
    out = tmp_path / "eval"
    sets = ["tasks=reach-v3", "variants=random", "episodes=1", "max_steps=8", "horizon=4", "execute=2"]
    sets += ["sheets=false", "progress=false"]
    assert cli.main(["eval", "--out", str(out), *[x for s in sets for x in ("--set", s)]]) == 0
    printed = capsys.readouterr()
    assert "  horizon=4\n" in printed.err and "  max_steps=8\n" in printed.err and "deprecated" not in printed.err
    settings = json.loads((out / "results.json").read_text())["settings"]
    assert settings["horizon"]["random"] == 4 and settings["execute"] == 2 and settings["max_steps"] == 8


def test_eval_config_rejects_bad_values():
    with pytest.raises(ConfigError, match=r"EvalConfig.gamma_quantile must be in \[0, 1\], got 2"):
        EvalConfig(gamma_quantile=2.0)
    with pytest.raises(ConfigError, match=r"EvalConfig\.episodes must be >= 1, got 0"):
        EvalConfig(episodes=0)


def test_mesh_commands_size_the_mesh_with_set_and_keep_the_old_axis_flags(capsys):
    from tau0_jax.commands.options import add_mesh_aliases, add_set_option, split_mesh
    from tau0_jax.configs import MeshConfig

    p = argparse.ArgumentParser()
    add_set_option(p, "")
    add_mesh_aliases(p)
    default = MeshConfig(data=1, fsdp=1, tensor=1)
    mesh, rest = split_mesh(p.parse_args(["--set", "mesh.fsdp=2", "--set", "num_layers=3"]), default, "tau0 x")
    assert mesh == MeshConfig(data=1, fsdp=2, tensor=1) and rest == ["num_layers=3"]
    assert capsys.readouterr().err == ""
    mesh, rest = split_mesh(p.parse_args(["--tensor", "2", "--set", "mesh.tensor=2"]), default, "tau0 x")
    assert mesh.tensor == 2 and rest == []
    assert "--tensor is deprecated, use --set mesh.tensor=2" in capsys.readouterr().err
    with pytest.raises(ConfigError, match=r"--data 2 and --set mesh.data=4 disagree"):
        split_mesh(p.parse_args(["--data", "2", "--set", "mesh.data=4"]), default, "tau0 x")
    with pytest.raises(ConfigError, match="pipeline"):  # an unknown mesh axis is named
        split_mesh(p.parse_args(["--set", "mesh.pipeline=2"]), default, "tau0 x")
