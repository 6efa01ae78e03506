"""Makes inference_helpers.py importable (pytest runs with --import-mode=importlib); the tiny
VAM and ACVS fixtures are the root conftest's (tests/tiny_models.py)."""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
