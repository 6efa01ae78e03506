"""The module graph flows downhill: the layers below, no cycles, no private cross-module names.

`LAYERS` is the one declaration of which part of the code may import which (lowest first);
docs/architecture.md draws it. A layer is a set of folders (packages), so the folders are the
layers. A module may import modules of its own layer or of a lower one, and no two packages
import each other (in either direction, through any of their modules). Every import counts,
those inside functions too (`ast.walk` sees them all), and every module of `tau0_jax/`,
`data_pipeline/` and `experiments/` must belong to a layer, so a new module is placed
deliberately. A pattern `a.b.*` names the folder `a/b/` and everything below it; the longest
matching pattern wins.
"""

from __future__ import annotations

import ast
import dataclasses
import textwrap
from collections.abc import Iterable
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("tau0_jax", "data_pipeline", "experiments")

LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    # the contracts every layer shares, importing nothing else of the project: batch fields,
    # episode schema, supervision masks, the latent canvas, CLI errors, statistics, MP4 IO
    ("base", ("tau0_jax", "tau0_jax.base.*")),
    # config machinery and every registered config
    ("configs", ("tau0_jax.configs.*",)),
    # pure-function models with their sharding rules and params factory; the torch-only
    # deployment models (no JAX)
    ("models", ("tau0_jax.models.*", "tau0_jax.torch_models.*")),
    # models turned into trainable objectives: flow maths, losses, batch layouts, FLOPs, registry
    ("tasks", ("tau0_jax.tasks.*",)),
    # Wan2.2 DiT / VAE weights in (the data pipeline's VAE encoder loads them)
    ("weights", ("tau0_jax.convert.*",)),
    # raw logs -> episodes -> shards -> the grain loader
    ("data", ("data_pipeline.*",)),
    ("train", ("tau0_jax.train.*",)),
    # sampling, RCS, ACVS, test-time computation, scoring; PyTorch out
    ("inference/export", ("tau0_jax.inference.*", "tau0_jax.export.*")),
    # the policy API (a model behind observe / act)
    ("policy", ("tau0_jax.policy.*",)),
    # the simulator evaluation; the policy server (openpi's websocket protocol)
    ("sim/serve", ("tau0_jax.sim.*", "tau0_jax.serve.*")),
    # what a user runs: the CLI and its commands, the demo
    ("commands", ("tau0_jax.commands.*", "tau0_jax.demo.*")),
    # experiments and benchmarks import the package; nothing imports them
    ("experiments", ("experiments.*",)),
)


@dataclasses.dataclass(frozen=True)
class Import:
    source: str  # importing module
    target: str  # imported project module
    name: str  # the imported name ("" for `import a.b`)
    line: int
    in_function: bool


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def find_modules(root: Path, packages: Iterable[str]) -> dict[str, Path]:
    return {module_name(p, root): p for pkg in packages for p in sorted((root / pkg).rglob("*.py"))}


def imports_of(name: str, path: Path, modules: dict[str, Path]) -> list[Import]:
    """Every import of a project module in `path` (module level and inside functions)."""
    tree = ast.parse(path.read_text(), str(path))
    in_function = {
        id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef)) for n in ast.walk(f)
    }
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    roots = {m.split(".")[0] for m in modules}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.extend(
                Import(name, alias.name, "", node.lineno, id(node) in in_function)
                for alias in node.names
                if alias.name.split(".")[0] in roots
            )
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] not in roots:
                continue
            for alias in node.names:
                full = f"{target}.{alias.name}"
                out.append(
                    Import(name, full if full in modules else target, alias.name, node.lineno, id(node) in in_function)
                )
    return out


def layer_of(module: str, layers=LAYERS) -> int | None:
    best, best_len = None, -1
    for i, (_, patterns) in enumerate(layers):
        for pattern in patterns:
            subtree = pattern.endswith(".*")
            stem = pattern[:-2] if subtree else pattern
            if (module == stem or (subtree and module.startswith(stem + "."))) and len(stem) > best_len:
                best, best_len = i, len(stem)
    return best


def find_cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), or self-imports."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1 or v in edges.get(v, ()):
                cycles.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return cycles


def graph(root: Path, packages: Iterable[str]) -> tuple[dict[str, Path], list[Import]]:
    modules = find_modules(root, packages)
    imports = [imp for name, path in modules.items() for imp in imports_of(name, path, modules)]
    return modules, [imp for imp in imports if imp.target in modules]


def edges_of(imports: list[Import]) -> dict[str, set[str]]:
    edges: dict[str, set[str]] = {}
    for imp in imports:
        # importing a package's own submodule from its __init__ is how packages re-export
        if imp.source != imp.target:
            edges.setdefault(imp.source, set()).add(imp.target)
    return edges


MODULES, IMPORTS = graph(REPO, PACKAGES)


def test_every_module_has_a_layer():
    unplaced = [m for m in MODULES if layer_of(m) is None]
    assert not unplaced, f"modules in no layer of tests/test_architecture.py LAYERS: {unplaced}"


def test_imports_go_to_the_same_or_a_lower_layer():
    upward = [
        f"{MODULES[i.source].relative_to(REPO)}:{i.line} {i.source} ({LAYERS[_layer(i.source)][0]}) "
        f"imports {i.target} ({LAYERS[_layer(i.target)][0]})"
        for i in IMPORTS
        if _layer(i.target) > _layer(i.source)
    ]
    assert not upward, "imports that go up a layer:\n" + "\n".join(upward)


def _layer(module: str) -> int:
    layer = layer_of(module)
    return -1 if layer is None else layer  # unplaced modules fail test_every_module_has_a_layer


def package_of(module: str, root: str = "tau0_jax") -> str:
    """The folder a module lives in: `<root>.<folder>` or a top-level package."""
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == root and len(parts) > 1 else parts[0]


def package_edges(imports: list[Import], root: str = "tau0_jax") -> dict[tuple[str, str], list[Import]]:
    """(importing package, imported package) -> the imports between them."""
    out: dict[tuple[str, str], list[Import]] = {}
    for imp in imports:
        a, b = package_of(imp.source, root), package_of(imp.target, root)
        if a != b:
            out.setdefault((a, b), []).append(imp)
    return out


def test_every_layer_is_made_of_whole_folders():
    """A layer names folders (`pkg.*`) or the root package, never single modules of a folder."""
    partial = [p for _, patterns in LAYERS for p in patterns if not p.endswith(".*") and p != "tau0_jax"]
    assert not partial, f"layers that name single modules instead of folders: {partial}"
    for module in MODULES:
        assert _layer(module) == _layer(package_of(module) + ".x") or module == "tau0_jax", module


def test_no_two_packages_import_each_other():
    edges = package_edges(IMPORTS)
    both = [
        f"{a} <-> {b}: {edges[(a, b)][0].source}:{edges[(a, b)][0].line} -> {edges[(a, b)][0].target}; "
        f"{edges[(b, a)][0].source}:{edges[(b, a)][0].line} -> {edges[(b, a)][0].target}"
        for a, b in edges
        if a < b and (b, a) in edges
    ]
    assert not both, "packages that import each other:\n" + "\n".join(both)


def test_base_imports_nothing_of_the_project_but_itself():
    outside = [
        f"{i.source}:{i.line} imports {i.target}"
        for i in IMPORTS
        if package_of(i.source) == "tau0_jax.base" and package_of(i.target) != "tau0_jax.base"
    ]
    assert not outside, "\n".join(outside)


def test_the_module_graph_has_no_cycles():
    cycles = find_cycles(edges_of(IMPORTS))
    assert not cycles, f"import cycles (counting imports inside functions): {cycles}"


def test_no_module_imports_a_private_name_of_another():
    private = [
        f"{MODULES[i.source].relative_to(REPO)}:{i.line} imports {i.name} from {i.target}"
        for i in IMPORTS
        if i.name.startswith("_") and not i.name.startswith("__") and i.source != i.target
    ]
    assert not private, "\n".join(private)


def test_function_local_imports_say_why():
    """An import inside a function is deliberate only where a comment says why: JAX must see
    environment set first (XLA flags, the distributed runtime), a subcommand loads only when
    it runs, a spawned worker imports for itself, or a dependency is optional."""
    silent = []
    for path in MODULES.values():
        lines = path.read_text().splitlines()
        for imp in (i for i in _all_function_imports(path)):
            above = lines[imp - 2].strip() if imp >= 2 else ""
            if "#" not in lines[imp - 1] and not above.startswith("#"):
                silent.append(f"{path.relative_to(REPO)}:{imp}: {lines[imp - 1].strip()}")
    assert not silent, "function-local imports without a comment saying why:\n" + "\n".join(silent)


def _all_function_imports(path: Path) -> list[int]:
    """Line numbers of the first import of each run of imports inside a function body."""
    tree = ast.parse(path.read_text())
    firsts = []
    for f in ast.walk(tree):
        if not isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for body in _bodies(f):
            previous_was_import = False
            for stmt in body:
                is_import = isinstance(stmt, (ast.Import, ast.ImportFrom))
                if is_import and not previous_was_import:
                    firsts.append(stmt.lineno)
                previous_was_import = is_import
    return sorted(set(firsts))


def _bodies(node: ast.AST) -> list[list[ast.stmt]]:
    """Statement lists directly inside a function (its body and nested blocks, not nested defs)."""
    out = []
    for field in ("body", "orelse", "finalbody", "handlers"):
        block = getattr(node, field, None)
        if isinstance(block, list) and block and isinstance(block[0], (ast.stmt, ast.excepthandler)):
            stmts = [s for s in block if isinstance(s, ast.stmt)]
            out.append(stmts)
            for s in block:
                if not isinstance(s, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                    out.extend(_bodies(s))
    return out


# ----------------------------------------------------------------------------------------
# The checks fail on planted faults
# ----------------------------------------------------------------------------------------


def _plant(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(textwrap.dedent(text))


def test_a_planted_cycle_inside_functions_is_found(tmp_path):
    _plant(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/a.py": "def f():\n    from pkg import b  # a cycle hidden in a function\n    return b\n",
            "pkg/b.py": "from pkg.a import f\n",
            "pkg/c.py": "import pkg.b\n",
        },
    )
    modules, imports = graph(tmp_path, ("pkg",))
    assert set(modules) == {"pkg", "pkg.a", "pkg.b", "pkg.c"}
    assert find_cycles(edges_of(imports)) == [["pkg.a", "pkg.b"]]
    _plant(tmp_path, {"pkg/a.py": "def f():\n    return 1\n"})
    assert find_cycles(edges_of(graph(tmp_path, ("pkg",))[1])) == []


def test_a_planted_upward_import_and_private_name_are_found(tmp_path):
    _plant(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/low.py": "from pkg.high import _helper\n",
            "pkg/high.py": "def _helper():\n    return 1\n",
        },
    )
    layers = (("low", ("pkg", "pkg.low")), ("high", ("pkg.high",)))
    _, imports = graph(tmp_path, ("pkg",))
    (imp,) = imports
    assert (imp.source, imp.target, imp.name) == ("pkg.low", "pkg.high", "_helper")
    low, high = layer_of(imp.source, layers), layer_of(imp.target, layers)
    assert low is not None and high is not None and high > low
    assert layer_of("pkg.other", layers) is None  # unplaced modules are reported


def test_a_planted_two_way_package_import_is_found(tmp_path):
    _plant(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/a/__init__.py": "",
            "pkg/a/x.py": "from pkg.b import y\n",
            "pkg/a/z.py": "def g():\n    return 1\n",
            "pkg/b/__init__.py": "",
            "pkg/b/y.py": "def f():\n    from pkg.a.z import g  # the way back, inside a function\n    return g\n",
        },
    )
    edges = package_edges(graph(tmp_path, ("pkg",))[1], root="pkg")
    assert set(edges) == {("pkg.a", "pkg.b"), ("pkg.b", "pkg.a")}  # no module cycle, but a package one
    assert find_cycles(edges_of(graph(tmp_path, ("pkg",))[1])) == []
    _plant(tmp_path, {"pkg/b/y.py": "def f():\n    return 1\n"})
    assert set(package_edges(graph(tmp_path, ("pkg",))[1], root="pkg")) == {("pkg.a", "pkg.b")}


def test_the_real_graph_is_not_empty():
    """Guards the checks above against passing on a graph they failed to read."""
    assert len(MODULES) > 80 and len(IMPORTS) > 300
    assert any(i.in_function for i in IMPORTS)


@pytest.mark.parametrize(
    "module,layer",
    [
        ("tau0_jax.base.fields", "base"),
        ("tau0_jax.configs.base", "configs"),
        ("tau0_jax.models.wan", "models"),
        ("tau0_jax.tasks.registry", "tasks"),
        ("data_pipeline.loader", "data"),
        ("tau0_jax.train.loop", "train"),
        ("tau0_jax.demo.configs", "commands"),
        ("experiments.vam_tiny", "experiments"),
    ],
)
def test_layer_examples(module, layer):
    index = layer_of(module)
    assert index is not None and LAYERS[index][0] == layer
