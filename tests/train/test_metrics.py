"""metrics.jsonl keeps one row per step when a resumed run replays steps."""

import json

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
