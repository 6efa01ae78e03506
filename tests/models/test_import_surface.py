"""tau0_jax.models stands on jax, flax, numpy and einops alone.

Of third-party packages the models import only those four (and the standard library); of the
project only `tau0_jax` itself, `tau0_jax.base`, `tau0_jax.configs` and `tau0_jax.models`.
That is what lets experiments/bench/gpu_check.py run the real models on a bare GPU machine.
Two checks: the import statements of the models and of what they build on (ast, every
import, those inside functions too), and a fresh interpreter that imports every module of
tau0_jax.models and lists what got loaded (which also catches what the allowed packages of
the project pull in).
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

from import_surface import NOT_LOADED, REPO, loaded_after, project_module_allowed

MODELS = REPO / "tau0_jax" / "models"
THIRD_PARTY = frozenset({"jax", "flax", "numpy", "einops"})


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_names(tree: ast.Module, module: str, is_package: bool) -> list[tuple[int, str]]:
    """(line, module name) of every import in `tree`, relative imports resolved against
    `module`; `from tau0_jax.a import x` reads as tau0_jax.a.x (x may be a module)."""
    package = module if is_package else module.rpartition(".")[0]
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            if base.split(".")[0] == "tau0_jax":  # a name of a project package may be a module of it
                out += [(node.lineno, f"{base}.{alias.name}") for alias in node.names]
            else:
                out.append((node.lineno, base))
    return sorted(out)


def outside_imports(path: Path, module: str) -> list[str]:
    """The imports of `path` that the models' surface does not allow, as 'file:line: name'."""
    tree = ast.parse(path.read_text(), str(path))
    bad = []
    for line, name in imported_names(tree, module, path.name == "__init__.py"):
        top = name.split(".")[0]
        if top == "tau0_jax":
            ok = project_module_allowed(name)
        else:
            ok = top in THIRD_PARTY or top in sys.stdlib_module_names or top == "__future__"
        if not ok:
            bad.append(f"{path.name}:{line}: {name}")
    return bad


def surface_files() -> list[Path]:
    """The models, the configs they take and the package's __init__ (what every import of
    tau0_jax.models runs)."""
    return [
        REPO / "tau0_jax" / "__init__.py",
        *sorted((REPO / "tau0_jax" / "configs").glob("*.py")),
        *sorted(MODELS.glob("*.py")),
    ]


def test_the_models_import_only_jax_flax_numpy_einops_and_the_contracts():
    bad = [b for path in surface_files() for b in outside_imports(path, module_name(path))]
    assert not bad, f"imports outside jax/flax/numpy/einops, the standard library, base, configs, models: {bad}"


def test_the_import_check_finds_a_planted_violation(tmp_path):
    planted = tmp_path / "tau0_jax" / "models" / "planted.py"
    planted.parent.mkdir(parents=True)
    planted.write_text(
        "import math\n"
        "import jax.numpy as jnp\n"
        "import optax\n"
        "from flax import linen as nn\n"
        "from tau0_jax.configs import WanConfig\n"
        "from tau0_jax.models import layers\n"
        "from . import wan\n"
        "from tau0_jax import train\n"
        "from tau0_jax.data_pipeline import fields\n"
        "def f():\n"
        "    import torch  # inside a function it counts too\n"
        "    return torch\n"
    )
    bad = outside_imports(planted, "tau0_jax.models.planted")
    assert bad == [
        "planted.py:3: optax",
        "planted.py:8: tau0_jax.train",
        "planted.py:9: tau0_jax.data_pipeline.fields",
        "planted.py:11: torch",
    ]


def test_relative_imports_resolve_against_the_package():
    tree = ast.parse("from . import wan\nfrom .layers import Dense\nfrom .. import train\n")
    names = [name for _, name in imported_names(tree, "tau0_jax.models.vam", is_package=False)]
    assert names == ["tau0_jax.models.wan", "tau0_jax.models.layers.Dense", "tau0_jax.train"]


FRESH = """
import importlib, pkgutil
import tau0_jax.models as models
names = sorted(f"tau0_jax.models.{m.name}" for m in pkgutil.iter_modules(models.__path__))
for name in names:
    importlib.import_module(name)
RESULT = {"imported": names, "file": models.__file__}
"""


def test_a_fresh_interpreter_importing_every_model_loads_nothing_else():
    report = loaded_after(FRESH)
    assert Path(report["file"]).resolve() == (MODELS / "__init__.py").resolve()
    on_disk = sorted(f"tau0_jax.models.{p.stem}" for p in MODELS.glob("*.py") if p.stem != "__init__")
    assert report["imported"] == on_disk
    project = [m for m in report["modules"] if m.split(".")[0] == "tau0_jax"]
    assert [m for m in project if not project_module_allowed(m)] == []
    assert {"tau0_jax.models.wan", "tau0_jax.models.vae", "tau0_jax.configs"} <= set(project)
    loaded = {m.split(".")[0] for m in report["modules"]}
    assert sorted(loaded & set(NOT_LOADED)) == []
