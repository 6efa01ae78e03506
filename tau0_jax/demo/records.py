"""What the demo stages share: the sizes and the completion records.

Each stage that finishes writes `<out>/.demo/<stage>.json` (its record: seconds taken, what
it produced); `read_records` reads them back for the report and for `--list`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from tau0_jax.demo import stage_runner

RECORD_DIR = ".demo"  # the completion records: <out>/.demo/<stage>.json

# The stages in order (tau0_jax.demo.stages.STAGES defines them).
STAGE_NAMES = ("corpus", "ingest", "shards", "train", "score-input", "score", "ttc", "export", "export-check", "report")


@dataclasses.dataclass(frozen=True)
class Sizes:
    name: str
    train_corpus: tuple[int, int, int, int]  # robot, failure, umi, ego episodes
    heldout_corpus: tuple[int, int, int, int]
    vam_steps: int
    acvs_steps: int
    checkpoint_every: int
    score_contexts: int  # held-out windows in scores.parquet
    sampled: int  # VAM-sampled candidates per scored context (plus 1 logged + `perturbed`)
    perturbed: int
    ttc_candidates: int  # N proposals per select_action decision (one decision per scored context)


FULL = Sizes(
    "full",
    (8, 4, 2, 2),
    (3, 2, 0, 0),
    vam_steps=300,
    acvs_steps=300,
    checkpoint_every=50,
    score_contexts=16,
    sampled=3,
    perturbed=2,
    ttc_candidates=4,
)
QUICK = Sizes(
    "quick",
    (4, 2, 1, 1),
    (2, 1, 0, 0),
    vam_steps=80,
    acvs_steps=80,
    checkpoint_every=20,
    score_contexts=8,
    sampled=2,
    perturbed=2,
    ttc_candidates=4,
)
SIZES = {s.name: s for s in (FULL, QUICK)}


def record_path(out: Path, name: str) -> Path:
    return stage_runner.record_path(out, name, RECORD_DIR)


def read_records(out: Path) -> dict[str, dict]:
    """Completion records of the stages done so far (name -> record), in stage order."""
    return stage_runner.read_records(out, STAGE_NAMES, RECORD_DIR)
