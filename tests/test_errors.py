"""Both command lines print a named error as one line (exit code 2); --debug raises it."""

import pytest

from data_pipeline.__main__ import main as data_main
from tau0_jax.commands.cli import main as tau0_main
from tau0_jax.configs import ConfigError


def test_tau0_prints_one_line_and_debug_raises(tmp_path, capsys):
    missing = str(tmp_path / "nope.py")
    assert tau0_main(["train", "--config", missing]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"tau0 train: error: ConfigError: experiment file {missing!r} does not exist  (--debug shows the traceback)"
    ]
    with pytest.raises(ConfigError, match="does not exist"):
        tau0_main(["train", "--debug", "--config", missing])


def test_data_pipeline_prints_one_line_and_debug_raises(tmp_path, capsys):
    assert data_main(["inspect", str(tmp_path / "none")]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("python -m data_pipeline inspect: error: ") and str(tmp_path / "none") in line
    with pytest.raises((OSError, ValueError, RuntimeError)):
        data_main(["inspect", "--debug", str(tmp_path / "none")])
