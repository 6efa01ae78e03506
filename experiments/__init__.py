"""Launch configs (one `config() -> ExperimentConfig` per file) and benchmarks (bench/).

An experiment is run by path, `tau0 train --config experiments/<name>.py`; experiments that
build on each other import each other as `experiments.<name>`, and the ones at pod scale
share their setup through `experiments.pod`. `path(name)` is where a file of this folder
lies, for code (the demo, the benchmarks) that passes an experiment to `tau0 train`.
"""

from pathlib import Path

FOLDER = Path(__file__).resolve().parent


def path(name: str) -> Path:
    """The experiment file `name` (e.g. "vam_tiny_demo.py") of this folder."""
    found = FOLDER / name
    if not found.is_file():
        raise FileNotFoundError(f"no experiment {name!r} in {FOLDER}")
    return found
