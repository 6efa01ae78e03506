"""`make demo` (tau0_jax.demo): the reduced demo end to end through the real CLIs, and its
artefacts mean something: the losses fell, training was interrupted and resumed, the scores
are finite and differ, the PyTorch export reproduced JAX, and a second run reuses it all."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tau0_jax.demo import cli, records, report, stages
from tau0_jax.inference.score_output import read_table

REPO = Path(__file__).resolve().parent.parent


def test_stage_table_lists_every_stage_not_done(tmp_path, capsys):
    assert cli.main(["--list", "--out", str(tmp_path / "d")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split()[0] for ln in lines] == list(records.STAGE_NAMES)
    assert all(ln.split()[1] == "-" for ln in lines)
    with pytest.raises(SystemExit, match="unknown stages"):
        cli.main(["--only", "nope", "--out", str(tmp_path / "d")])


def _run_demo(out: Path) -> tuple[str, float]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    t0 = time.perf_counter()
    res = subprocess.run(
        [sys.executable, "-m", "tau0_jax.demo", "--quick", "--out", str(out)],
        cwd=REPO,
        env=env,
        check=False,  # the return code is asserted below, with the output
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-4000:]
    return res.stdout, time.perf_counter() - t0


@pytest.mark.slow
def test_quick_demo_end_to_end(tmp_path):
    out = tmp_path / "demo"
    stdout, seconds = _run_demo(out)
    print(f"quick demo: {seconds:.0f} s")
    done = records.read_records(out)
    assert list(done) == list(records.STAGE_NAMES), stdout[-3000:]

    # the shards: one set of files per source, the source in the file name
    names = sorted(p.name for p in (out / "shards" / "train").glob("*.array_record"))
    assert {n.split("-")[0] for n in names} == {"robot", "failure", "umi", "ego"}, names

    # training: the losses fell; VAM got SIGTERM mid-run and the step counter continued from its checkpoint
    for run, steps in (("vam", records.QUICK.vam_steps), ("acvs", records.QUICK.acvs_steps)):
        first, last = report.loss_decrease(report.read_metrics(out / run))
        assert last < first, (run, first, last)
        assert done["train"][run]["final_step"] == steps
        assert (out / run / "checkpoints" / str(steps)).is_dir()
    res = done["train"]["vam"]
    assert 0 < res["checkpoint_step"] < records.QUICK.vam_steps and res["resumed_from_step"] == res["checkpoint_step"]
    logged = [json.loads(x)["step"] for x in (out / "vam" / "metrics.jsonl").read_text().splitlines()]
    assert logged == sorted(set(logged)) and res["checkpoint_step"] < logged[-1]

    # scores: every candidate scored, finite, and they differ
    table = read_table(out / "scores.parquet").to_pydict()
    n_cand = 1 + records.QUICK.sampled + records.QUICK.perturbed
    assert len(table["rcs_score"]) == records.QUICK.score_contexts * n_cand
    for col in ("rcs_score", "acvs_value"):
        x = np.asarray(table[col])
        assert np.isfinite(x).all() and np.ptp(x) > 0, (col, x)

    # test-time computation: the ACVS + LAR branch ran at least once, with finite values
    ttc = json.loads((out / "ttc.json").read_text())
    lar = [d for d in ttc["decisions"] if d["branch"] == "lar"]
    assert lar and all(np.isfinite(d["J"]).all() for d in lar)

    # the export reproduced JAX
    check = json.loads((out / "export_check.json").read_text())
    assert check["reproduced"] is True
    assert all(v["rel_err"] <= 1e-4 and v["max_abs_ref"] > 0 for v in check.values() if isinstance(v, dict))

    # the report and its plots
    text = (out / "REPORT.md").read_text()
    for png in (
        "loss_vam",
        "loss_acvs",
        "rcs_scores",
        "acvs_values",
        "rollout_imagined",
        "rollout_true",
        "rollout_scene",
    ):
        data = (out / "plots" / f"{png}.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000, png
        assert f"plots/{png}.png" in text
    assert "SYNTHETIC" in text and "| **total** |" in text

    # a second run reuses every stage
    stdout, seconds = _run_demo(out)
    assert stdout.count("done before, reused") == len(stages.STAGES), stdout
    assert seconds < 60
