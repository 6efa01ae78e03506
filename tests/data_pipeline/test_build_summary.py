"""`python -m data_pipeline build`: a progress bar that counts episodes, and episode files
edited to hold NaN/inf named in the summary with the counts stats.json records."""

import io
import json

import numpy as np
import pytest

from data_pipeline import episode_files, pipeline, synthetic
from data_pipeline.__main__ import main


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    """Three ingested synthetic robot episodes (episode files, as `ingest` writes them)."""
    root = tmp_path_factory.mktemp("episodes")
    for seed in range(3):
        episode_files.save_episode(root, synthetic.robot_episode(seed))
    return root


BARS: list["_Bar"] = []


class _Bar:
    """Stands in for tqdm: records the total and every update."""

    def __init__(self, total=None, desc=None, unit=None, disable=False):
        self.total, self.unit, self.n = total, unit, 0
        BARS.append(self)

    def update(self, n=1):
        self.n += n

    def close(self):
        pass


def test_build_progress_counts_episodes(episodes, tmp_path, monkeypatch):
    monkeypatch.setattr(pipeline, "tqdm", _Bar)
    BARS.clear()
    out = tmp_path / "shards"
    assert pipeline.run_build(episodes, out, encoder="pixel-pool", episodes_per_shard=2).shards_written == 2
    rerun = pipeline.run_build(episodes, out, encoder="pixel-pool", episodes_per_shard=2)
    assert rerun.shards_skipped == 2  # finished shards count their episodes too
    assert [(b.total, b.n, b.unit) for b in BARS] == [(3, 3, "episode")] * 2


def _edit(path, **changes):
    """Rewrite an episode file with some of its arrays changed (`__meta__` kept)."""
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    for name, (index, value) in changes.items():
        arrays[name][index] = value
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    path.write_bytes(buf.getvalue())


def test_nan_in_an_edited_episode_file_is_named_with_the_counts_of_stats_json(episodes, tmp_path, capsys):
    edited = tmp_path / "episodes"
    for f in episode_files.list_episode_files(episodes):
        (edited / f.parent.name).mkdir(parents=True, exist_ok=True)
        (edited / f.parent.name / f.name).write_bytes(f.read_bytes())
    bad = episode_files.list_episode_files(edited)[1]
    _edit(bad, state=(([5, 6], 0), np.nan), actions=((9, 7), np.inf))  # left_ee_pos[0] / left_gripper[0]
    out = tmp_path / "shards"
    assert main(["build", str(edited), "--out", str(out), "--encoder", "pixel-pool", "--no-progress"]) == 0
    text = capsys.readouterr().out
    episode_id = json.loads(np.load(bad)["__meta__"].tobytes())["episode_id"]
    assert "episodes with non-finite state/action steps: 1\n" in text
    assert (
        f"  {bad}: episode {episode_id}: state: 2 NaN/inf value(s) at 2 control step(s) in left_ee_pos[0]; "
        "action: 1 NaN/inf value(s) at 1 control step(s) in left_gripper[0]: left out of stats.json" in text
    )
    table = json.loads((out / "stats.json").read_text())["embodiments"]["synthetic"]
    assert sum(table["state"]["nonfinite"]) == 2 and sum(table["action"]["nonfinite"]) == 1
