"""Structure rules of the package and the trainer, read from the source: one-way imports, no cycles, readable sizes.

``rsp_zoo`` stands alone (``training`` imports it, never the reverse) and its modules import each
other without cycles. The trainer reaches ``rsp_zoo`` only through the surface it declares
(``training/zoo.py``: public names only), and imports as a package, with no ``sys.path`` edits.
Imports are read from every module's AST, those inside functions included (a lazy import still
couples the modules); imports under ``if TYPE_CHECKING:`` are left out, as they never run.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "rsp_zoo"
TRAINING = ROOT / "training"
# The one module of the trainer that imports rsp_zoo; recipes are scripts that use the zoo as users do.
ZOO_SURFACE = "training.zoo"
MAX_MODULE_LINES = 450
# The package's layers, lowest first (docs/architecture.md): a module imports only its own layer and those below.
# The root package holds the version and the lazy-export helper every subpackage uses.
LAYERS = {
    "": 0,
    "errors": 0,
    "data": 1,
    "hub": 2,
    "runtime": 3,
    "embed": 4,
    "envs": 4,
    "eval": 5,
    "cli": 6,
    "__main__": 7,
}
# The only modules beside the subpackages: the package, ``python -m rsp_zoo`` and the documented errors.
TOP_LEVEL_MODULES = {"__init__.py", "__main__.py", "errors.py"}
# Modules still over the limit while they are split; an entry must go once its module is under it.
KNOWN_LONG: set[str] = set()


def module_names(package_dir: Path) -> dict[str, Path]:
    """Dotted name -> file of every module under ``package_dir`` (a package's ``__init__`` is the package)."""
    names = {}
    for path in sorted(package_dir.rglob("*.py")):
        parts = path.relative_to(package_dir.parent).with_suffix("").parts
        names[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return names


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _import_nodes(tree: ast.AST):
    """Every Import / ImportFrom node that can run, at any depth."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node):
            stack.extend(node.orelse)
            continue
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def imports_of(name: str, path: Path) -> list[tuple[str, list[str], int]]:
    """(absolute dotted module, names imported from it, line) of every import in a module; relative
    imports resolved. ``import a.b`` gives ``("a.b", [], line)``."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in _import_nodes(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(alias.name, [], node.lineno) for alias in node.names]
        elif node.level:
            base = package.split(".")[: len(package.split(".")) - node.level + 1]
            source = ".".join(base + ([node.module] if node.module else []))
            found.append((source, [alias.name for alias in node.names], node.lineno))
        else:
            found.append((node.module or "", [alias.name for alias in node.names], node.lineno))
    return found


def import_graph(package_dir: Path) -> dict[str, set[str]]:
    """Module -> the package's modules it imports.

    ``from pkg import sub`` is an edge to the submodule ``pkg.sub`` when it exists, else to ``pkg``;
    ``import a.b.c`` to its longest prefix that is a module of the package. A package's ``__init__``
    running before its submodules is not an edge (every module would otherwise cycle with it).
    """
    modules = module_names(package_dir)
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for name, path in modules.items():
        for source, names, _ in imports_of(name, path):
            targets = [f"{source}.{n}" if f"{source}.{n}" in modules else source for n in names] or [source]
            for target in targets:
                parts = target.split(".")
                known = [".".join(parts[:end]) for end in range(len(parts), 0, -1) if ".".join(parts[:end]) in modules]
                if known and known[0] != name:
                    graph[name].add(known[0])
    return graph


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle (``[a, b, ..., a]``) per strongly connected group of modules that import each other."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    groups: list[list[str]] = []

    def connect(node: str) -> None:  # Tarjan's algorithm; the graph is small enough for recursion
        index[node] = low[node] = len(index)
        stack.append(node)
        for nxt in sorted(graph[node]):
            if nxt not in index:
                connect(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            group = []
            while True:
                member = stack.pop()
                group.append(member)
                if member == node:
                    break
            if len(group) > 1:
                groups.append(sorted(group))

    for node in sorted(graph):
        if node not in index:
            connect(node)
    return [_cycle_through(group, graph) for group in groups]


def _cycle_through(group: list[str], graph: dict[str, set[str]]) -> list[str]:
    """The shortest path from the group's first module back to itself, inside the group."""
    start, members = group[0], set(group)
    paths = {start: [start]}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for nxt in sorted(graph[node] & members):
                if nxt == start:
                    return [*paths[node], start]
                if nxt not in paths:
                    paths[nxt] = [*paths[node], nxt]
                    following.append(nxt)
        frontier = following
    raise AssertionError(f"no cycle through {group}")


def training_imports(package_dir: Path) -> list[str]:
    """``file:line target`` of every import of ``training`` in the package."""
    hits = []
    for name, path in module_names(package_dir).items():
        for source, _, line in imports_of(name, path):
            if source == "training" or source.startswith("training."):
                hits.append(f"{path.relative_to(package_dir.parent)}:{line} imports {source}")
    return sorted(set(hits))


def zoo_imports(package_dir: Path, surface: str = ZOO_SURFACE) -> list[str]:
    """``file:line target`` of every import of ``rsp_zoo`` that breaks the trainer's rule: outside
    ``surface`` in the trainer's modules, or of a private name (``_x``) anywhere."""
    hits = []
    for name, path in module_names(package_dir).items():
        script = ".recipes." in f"{name}." or name == surface
        for source, names, line in imports_of(name, path):
            if source != "rsp_zoo" and not source.startswith("rsp_zoo."):
                continue
            private = [n for n in [*source.split("."), *names] if n.startswith("_")]
            if private or not script:
                hits.append(f"{path.relative_to(package_dir.parent)}:{line} imports {source} {names}")
    return sorted(set(hits))


def layer_of(module: str) -> int:
    """The layer of ``rsp_zoo.SUB[.x]`` (``LAYERS``); a subpackage missing from the table is an error of the table."""
    return LAYERS[module.split(".")[1] if "." in module else ""]


def arrows_up(graph: dict[str, set[str]]) -> list[str]:
    """``a -> b`` for every import of a higher layer than the importer's own."""
    return sorted(f"{a} -> {b}" for a, targets in graph.items() for b in targets if layer_of(b) > layer_of(a))


def path_edits(files: list[Path], base: Path = ROOT) -> list[str]:
    """``file:line`` (relative to ``base``) of every use of ``sys.path``."""
    hits = []
    for path in files:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Attribute) and node.attr == "path" and getattr(node.value, "id", "") == "sys":
                hits.append(f"{path.relative_to(base)}:{node.lineno}")
    return hits


# ---------------------------------------------------------------------------------------------- the rules


def test_rsp_zoo_never_imports_training():
    assert training_imports(PACKAGE) == []


def test_rsp_zoo_has_no_import_cycles():
    cycles = find_cycles(import_graph(PACKAGE))
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_rsp_zoo_imports_only_downwards():
    graph = import_graph(PACKAGE)
    assert {m.split(".")[1] if "." in m else "" for m in graph} <= set(LAYERS), "a subpackage missing from LAYERS"
    assert arrows_up(graph) == []


def test_the_package_top_level_holds_only_subpackages_and_documented_modules():
    assert {p.name for p in PACKAGE.glob("*.py")} == TOP_LEVEL_MODULES


def test_every_public_name_resolves():
    # The lazily exported names of the package and of each subpackage, in a fresh interpreter (no test's imports).
    script = textwrap.dedent(
        """
        import importlib, sys
        for package in sys.argv[1:]:
            module = importlib.import_module(package)
            for name in module.__all__:
                getattr(module, name)
        """
    )
    packages = ["rsp_zoo", *sorted(f"rsp_zoo.{p.parent.name}" for p in PACKAGE.glob("*/__init__.py"))]
    packages = [p for p in packages if p not in ("rsp_zoo.eval", "rsp_zoo.envs")]  # their names need extras
    result = subprocess.run([sys.executable, "-c", script, *packages], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-2000:]


def test_importing_every_rsp_zoo_module_leaves_training_unimported():
    # A fresh interpreter in the repository root, where `training` *is* importable, so a stray import would succeed.
    script = textwrap.dedent(
        """
        import importlib, sys
        import rsp_zoo
        assert "training" not in sys.modules, "import rsp_zoo imported training"
        for name in sys.argv[1:]:
            try:
                importlib.import_module(name)
            except ModuleNotFoundError as err:  # an optional extra (metaworld, onnx, ...) that is not installed
                if err.name.split(".")[0] in ("rsp_zoo", "training"):
                    raise
        leaked = sorted(m for m in sys.modules if m == "training" or m.startswith("training."))
        assert not leaked, f"importing rsp_zoo's modules imported {leaked}"
        """
    )
    names = sorted(n for n in module_names(PACKAGE) if not n.endswith("__main__"))  # __main__ runs the CLI
    result = subprocess.run([sys.executable, "-c", script, *names], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-2000:]


def test_training_reaches_rsp_zoo_only_through_its_declared_surface():
    assert zoo_imports(TRAINING) == []
    # What the surface imports is what it declares.
    import training.zoo

    declared = {n for source, names, _ in imports_of(ZOO_SURFACE, TRAINING / "zoo.py") for n in names
                if source.startswith("rsp_zoo.")}  # fmt: skip
    assert declared <= set(training.zoo.__all__), sorted(declared - set(training.zoo.__all__))


def test_training_imports_as_a_package_without_sys_path_edits():
    files = sorted(TRAINING.rglob("*.py")) + sorted((ROOT / "tests" / "training").glob("*.py"))
    # pretrain.py's own entry point alone: `python training/pretrain.py` is the authors' command line.
    assert [hit.split(":")[0] for hit in path_edits(files)] == ["training/pretrain.py"]


def test_noqa_codes_name_rules_ruff_selects():
    lint = (ROOT / "pyproject.toml").read_text().split("[tool.ruff.lint]")[1]
    selected = re.findall(r'"([A-Z]+)"', re.search(r"^select = \[(.*)\]", lint, re.M).group(1))
    assert selected
    tracked = subprocess.run(["git", "ls-files", "*.py"], cwd=ROOT, capture_output=True, text=True, check=True)
    files = [ROOT / name for name in tracked.stdout.split()]
    assert any(path.parent == TRAINING for path in files)
    stray = [
        f"{path.relative_to(ROOT)}:{n} {code}"
        for path in files
        for n, line in enumerate(path.read_text().splitlines(), 1)
        for code in re.findall(r"#\s*noqa:\s*([A-Z]+[0-9]+)", line)
        if not any(code.startswith(rule) and code[len(rule) :].isdigit() for rule in selected)
    ]
    assert stray == []


def test_no_module_is_over_the_size_limit():
    modules = [*module_names(PACKAGE).values(), *module_names(TRAINING).values()]  # the zoo's and the trainer's
    sizes = {str(p.relative_to(ROOT)): len(p.read_text().splitlines()) for p in modules}
    long = {path: n for path, n in sizes.items() if n > MAX_MODULE_LINES}
    assert set(long) <= KNOWN_LONG, f"modules over {MAX_MODULE_LINES} lines (split them by concern): {long}"
    fixed = sorted(KNOWN_LONG - set(long))
    assert not fixed, f"{fixed} no longer exceed {MAX_MODULE_LINES} lines: remove them from KNOWN_LONG"


# Public names one package module defines at its top level that another also defines (one concept
# twice, or two concepts under one name): none, and a new one is an error.
KNOWN_TWICE: dict[str, str] = {}


def top_level_names(package_dir: Path) -> dict[str, list[str]]:
    """Public name -> the package modules (not ``__init__``) defining it at their top level."""
    found: dict[str, list[str]] = {}
    for module, path in module_names(package_dir).items():
        if path.name == "__init__.py":
            continue
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                names = [node.name]
            elif isinstance(node, ast.Assign):
                names = [t.id for t in node.targets if isinstance(t, ast.Name)]
            elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                names = [node.target.id]
            else:
                names = []
            for name in names:
                if not name.startswith("_"):
                    found.setdefault(name, []).append(module)
    return found


def test_each_public_name_is_defined_once():
    twice = {name: sorted(mods) for name, mods in top_level_names(PACKAGE).items() if len(mods) > 1}
    assert set(twice) <= set(KNOWN_TWICE), f"one name, two definitions (name them apart or share one): {twice}"
    gone = sorted(set(KNOWN_TWICE) - set(twice))
    assert not gone, f"{gone} are defined once now: remove them from KNOWN_TWICE"


@pytest.mark.parametrize(
    "old",
    ["Encoder", "CalibratedEncoder", "ExportableEncoder", "EncoderRunner", "load_encoder", "weights_sha256"],
)
def test_the_renamed_concepts_keep_one_name(old):
    """The names issue 31 retired (CHANGELOG, "Renamed") are not defined again for another meaning."""
    owners = top_level_names(PACKAGE).get(old, [])
    assert owners in ([], ["rsp_zoo.embed._lerobot"] if old == "weights_sha256" else []), (old, owners)


# ---------------------------------------------------------------------------------------------- the checker


def write_package(pkg: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        (pkg / name).parent.mkdir(parents=True, exist_ok=True)
        (pkg / name).write_text(text)
    return pkg


@pytest.fixture
def toy_package(tmp_path):
    """A package whose modules break both rules: a cycle through a lazy relative import, and a training import."""
    files = {
        "__init__.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .b import thing\n",
        "a.py": "from .sub import c\n",
        "b.py": "def later():\n    from . import a\n    import training.model\n",
        "sub/__init__.py": "",
        "sub/c.py": "from ..b import later\n",
        "d.py": "import toy.sub.c\n",
    }
    return write_package(tmp_path / "toy", files)


def test_checker_resolves_imports_and_finds_the_cycle(toy_package):
    graph = import_graph(toy_package)
    assert graph == {
        "toy": set(),  # the TYPE_CHECKING import never runs
        "toy.a": {"toy.sub.c"},
        "toy.b": {"toy.a"},
        "toy.sub": set(),
        "toy.sub.c": {"toy.b"},
        "toy.d": {"toy.sub.c"},
    }
    assert find_cycles(graph) == [["toy.a", "toy.sub.c", "toy.b", "toy.a"]]
    assert training_imports(toy_package) == ["toy/b.py:3 imports training.model"]


def test_checker_finds_rsp_zoo_imports_past_the_surface(tmp_path):
    files = {
        "__init__.py": "",
        "zoo.py": "from rsp_zoo.data import probe\n",
        "loop.py": "from .zoo import probe\nimport rsp_zoo.hub._sources\n",
        "recipes/__init__.py": "",
        "recipes/a.py": "from rsp_zoo.eval.run import evaluate\nfrom rsp_zoo.hub._sources import _cached_copy\n",
    }
    pkg = write_package(tmp_path / "trainer", files)
    assert zoo_imports(pkg, "trainer.zoo") == [
        "trainer/loop.py:2 imports rsp_zoo.hub._sources []",
        "trainer/recipes/a.py:2 imports rsp_zoo.hub._sources ['_cached_copy']",
    ]
    (pkg / "b.py").write_text("import sys\nif True:\n    sys.path.insert(0, '.')\n")
    assert path_edits([pkg / "b.py", pkg / "loop.py"], tmp_path) == ["trainer/b.py:3"]
