"""metrics.jsonl keeps one row per step when a resumed run replays steps."""

import json
import os

import numpy as np
import pytest

from tau0_jax.train.metrics import MetricsWriter, drop_rows_after


def test_a_resumed_writer_replaces_the_replayed_rows(tmp_path, capsys):
    path = tmp_path / "metrics.jsonl"
    path.write_text("".join(json.dumps({"step": s, "loss": 1.0 / s}) + "\n" for s in range(1, 13)))
    writer = MetricsWriter(str(tmp_path), total_steps=20, tensorboard=False, progress_bar=False, start_step=10)
    assert writer.dropped == 2 and "removed 2 rows after step 10" in capsys.readouterr().out
    for s in (11, 12, 13):
        writer.write(s, {"loss": 0.5})
    writer.close()
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(1, 14))
    assert [r["loss"] for r in rows[10:]] == [0.5, 0.5, 0.5]
    assert drop_rows_after(str(path), 13) == 0 and drop_rows_after(str(tmp_path / "none.jsonl"), 0) == 0


def test_counters_are_summed_over_processes_exactly(monkeypatch):
    """sum_over_processes with 3 (faked) processes: exact totals beyond 2^31 (the counters
    travel as int32 digits), keys in any order; with one process the counters pass through."""
    from tau0_jax.train import metrics as M

    counters = {"loader/samples/robot": 3 * 2**31 + 5, "loader/samples/ego": 7, "loader/bad_records_skipped": 0}
    assert M.sum_over_processes(counters) == counters
    monkeypatch.setattr(M.jax, "process_count", lambda: 3)
    monkeypatch.setattr(M.multihost_utils, "process_allgather", lambda x: np.stack([x, x, x]))
    assert M.sum_over_processes(counters) == {k: 3 * v for k, v in counters.items()}


@pytest.mark.slow  # compiles the tiny VAM step
def test_vam_run_logs_the_action_loss_per_regime(tmp_path):
    """metrics.jsonl of a tiny VAM run holds action_loss/<regime> and its weight for the four
    regimes; weighted by those weights they recombine into the logged action term."""
    from train_helpers import REPO

    from tau0_jax.tasks.losses import REGIMES
    from tau0_jax.train.experiment import load_experiment
    from tau0_jax.train.loop import train

    cfg = load_experiment(
        os.path.join(REPO, "experiments", "vam_tiny.py"),
        [
            f"train.run_dir={tmp_path}",
            "train.steps=2",
            "train.global_batch=8",
            "train.log_every=1",
            "train.tensorboard=false",
            "train.checkpoint_every=100",
            "model.regime_probs=(0.25,0.25,0.25,0.25)",
        ],
    )
    train(cfg)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]
    for r in rows:
        w = np.array([r[f"action_loss/{g}/weight"] for g in REGIMES])
        loss = np.array([r[f"action_loss/{g}"] for g in REGIMES])
        assert w.sum() == pytest.approx(r["action/weight"])
        assert float(w @ loss / w.sum()) == pytest.approx(r["action"], rel=1e-5)
        assert sum(r[f"regime/{g}"] for g in REGIMES) == pytest.approx(1.0)
    assert any(r["regime/tied"] > 0 for r in rows)
