"""The package's import graph has no circle: every arrow between team_vla modules points down,
between its packages too, and nothing below ``cli/`` imports it.

The graph is built from the source with ``ast``, counting every ``import`` and ``from ...
import`` anywhere in a module (inside functions too: deferring an import into a function is
how circles hid here). An arrow goes to the module named: ``from a.b import c`` to ``a.b.c``
when that is a module, else to ``a.b``; a package's ``__init__`` running before its
submodules is Python's loading order, not an arrow (as in import-linter). The method
registry's ``importlib.import_module`` of plugins is no ``import`` statement and stays out.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = "team_vla"


def module_files(src: Path, package: str) -> dict[str, Path]:
    """``{"team_vla.cli.common": path, "team_vla.cli": .../cli/__init__.py, ...}``."""
    out: dict[str, Path] = {}
    for path in sorted((src / package).rglob("*.py")):
        parts = list(path.relative_to(src).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _target(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of dotted ``name`` that is one of ``modules``."""
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        candidate = ".".join(parts[:end])
        if candidate in modules:
            return candidate
    return None


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The modules of ``modules`` that ``module`` imports, anywhere in its source."""
    is_package = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the module's own package
                anchor = module.split(".") if is_package else module.split(".")[:-1]
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            names = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names]
        else:
            continue
        for name in names:
            target = _target(name, modules)
            if target is not None and target != module:
                out.add(target)
    return out


def import_graph(src: Path = SRC, package: str = PACKAGE) -> dict[str, set[str]]:
    modules = module_files(src, package)
    return {name: imports_of(name, path, modules) for name, path in modules.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Each strongly connected component of more than one module (Tarjan), as one circle
    through it, sorted; empty when the graph is acyclic."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def visit(v: str) -> None:  # recursion depth <= number of modules (~150)
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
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
            if len(component) > 1:
                components.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(_circle_through(c, graph) for c in components)


def _circle_through(component: list[str], graph: dict[str, set[str]]) -> list[str]:
    """One circle inside a strongly connected ``component``: start, ..., start (breadth-first)."""
    start, members = component[0], set(component)
    parent: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & members):
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(parent[path[-1]])
                    return [start, *reversed(path[:-1]), start] if len(path) > 1 else [start, v, start]
                if w not in parent:
                    parent[w] = v
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"not strongly connected: {component}")


def test_the_package_imports_have_no_circle() -> None:
    graph = import_graph()
    assert len(graph) > 50 and "team_vla.cli.common" in graph  # the whole package was read
    found = cycles(graph)
    assert not found, "import circles (a -> b: a imports b):\n" + "\n".join(" -> ".join(c) for c in found)


def test_nothing_below_the_command_line_imports_it() -> None:
    graph = import_graph()
    assert {"team_vla.cli.serve_command", "team_vla.cli.eval_ray"} <= set(graph)  # the subcommands live in cli/
    upward = {m: sorted(t for t in targets if t == "team_vla.cli" or t.startswith("team_vla.cli."))
              for m, targets in graph.items() if not (m == "team_vla.cli" or m.startswith("team_vla.cli."))}
    assert not {m: t for m, t in upward.items() if t}, "modules below cli/ that import it"


def package_graph(graph: dict[str, set[str]], package: str = PACKAGE, depth: int = 2) -> dict[str, set[str]]:
    """The module graph with each module replaced by its package ``depth`` names deep
    (``depth=2``: ``team_vla.eval.runner`` -> ``team_vla.eval``; a module directly in the
    package, ``team_vla.config``, is its own node; the package's ``__init__`` is ``team_vla``);
    arrows inside one package drop out."""

    def unit(module: str) -> str:
        return ".".join(module.split(".")[:depth])

    out: dict[str, set[str]] = {}
    for module, targets in graph.items():
        out.setdefault(unit(module), set()).update(unit(t) for t in targets)
    return {u: targets - {u} for u, targets in out.items()}


#: the layers of the guide's "Shape of the code", bottom first: an arrow between two of these
#: packages points to the same layer or a lower one (a package not named here is held to
#: the no-circle rule alone)
LAYERS = (
    {"team_vla.ops", "team_vla.config"},
    {"team_vla.compress"},
    {"team_vla.methods", "team_vla.models", "team_vla.graphs"},
    {"team_vla.flops"},
    {"team_vla.eval", "team_vla.serve", "team_vla.bench", "team_vla.viz"},
    {"team_vla.cli"},
)


def test_the_packages_import_each_other_without_a_circle() -> None:
    graph = import_graph()
    for depth in (2, 3):  # the layers (team_vla.eval), and the families' folders (team_vla.models.pi0)
        packages = package_graph(graph, depth=depth)
        assert {"team_vla.cli", "team_vla.eval", "team_vla.flops"} <= set(packages)
        found = cycles(packages)
        assert not found, f"package circles at depth {depth} (a -> b: a module of a imports one of b):\n" + "\n".join(
            " -> ".join(c) for c in found)


def test_packages_import_only_their_own_layer_or_lower_ones() -> None:
    rank = {package: i for i, layer in enumerate(LAYERS) for package in layer}
    graph = import_graph()
    upward = sorted(
        f"{module} -> {target}" for module, targets in graph.items() for target in targets
        if (a := ".".join(module.split(".")[:2])) in rank and (b := ".".join(target.split(".")[:2])) in rank
        and rank[b] > rank[a]
    )
    assert not upward, "imports that point up a layer:\n" + "\n".join(upward)


def test_the_package_check_finds_a_circle_its_modules_do_not_have(tmp_path: Path) -> None:
    _write(tmp_path, {"pkg/__init__.py": "", "pkg/a/__init__.py": "", "pkg/b/__init__.py": "",
                      "pkg/a/x.py": "from pkg.b.y import f\n", "pkg/b/y.py": "f = 1\n",
                      "pkg/b/z.py": "from pkg.a.w import g\n", "pkg/a/w.py": "g = 1\n"})
    graph = import_graph(tmp_path, "pkg")
    assert cycles(graph) == []  # module by module every arrow points down
    assert cycles(package_graph(graph, "pkg")) == [["pkg.a", "pkg.b", "pkg.a"]]


def _write(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


@pytest.mark.parametrize(
    "files, circle",
    [
        (  # a circle hidden inside a function, through the package __init__
            {"pkg/__init__.py": "from pkg.model import M\n", "pkg/model.py": "import pkg.recipe\nM = 1\n",
             "pkg/recipe.py": "def f():\n    from pkg import M\n    return M\n"},
            ["pkg", "pkg.model", "pkg.recipe", "pkg"],
        ),
        (  # relative imports, and `from package import submodule`
            {"pkg/__init__.py": "", "pkg/a.py": "from . import b\n", "pkg/b.py": "from .a import x\n"},
            ["pkg.a", "pkg.b", "pkg.a"],
        ),
    ],
)
def test_the_check_finds_circles(tmp_path: Path, files: dict[str, str], circle: list[str]) -> None:
    _write(tmp_path, files)
    assert cycles(import_graph(tmp_path, "pkg")) == [circle]


def test_the_check_passes_arrows_that_point_down(tmp_path: Path) -> None:
    _write(tmp_path, {"pkg/__init__.py": "from pkg import top\n", "pkg/top.py": "from pkg.low import x\nimport os\n",
                      "pkg/low.py": "def f():\n    from pkg.lowest import y\n", "pkg/lowest.py": "y = 1\n"})
    graph = import_graph(tmp_path, "pkg")
    assert graph == {"pkg": {"pkg.top"}, "pkg.top": {"pkg.low"}, "pkg.low": {"pkg.lowest"}, "pkg.lowest": set()}
    assert cycles(graph) == []
