"""The import graph of the packages (lattice_core ... scenes): no cycles, no wrong-way imports.

The graph is built from the source with :mod:`ast`, so it sees every ``import`` statement,
whether at module level, inside a function or under ``if TYPE_CHECKING`` (a dependency is a
dependency, even when it is only paid on first use). ``from a.b import c`` is an edge to the
module ``a.b.c`` when that is a module, else to ``a.b``. The floors, lowest first:

    lattice_core  <  session  <  clients  <  replay  <  scenes  <  lattice_cli, lattice_testkit

A module may import its own floor and the floors below it (replay adapts a player to the
client's mirror; the demo scenes build sessions on a server; lattice_cli, the composition root,
dispatches to every package; the test kit builds fixtures from every package, and nothing of
the product imports it). The drawing
(DOT, and a PNG) goes to ``out/import-graph/``.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = (
    "lattice_core",
    "session",
    "clients",
    "replay",
    "scenes",
    "lattice_cli",
    "lattice_testkit",
)
#: What each package may import, besides itself.
ALLOWED: dict[str, frozenset[str]] = {
    "lattice_core": frozenset(),
    "session": frozenset({"lattice_core"}),
    "clients": frozenset({"lattice_core", "session"}),
    "replay": frozenset({"lattice_core", "session", "clients"}),
    "scenes": frozenset({"lattice_core", "session", "clients", "replay"}),
    "lattice_cli": frozenset({"lattice_core", "session", "clients", "replay", "scenes"}),
    "lattice_testkit": frozenset({"lattice_core", "session", "clients", "replay", "scenes"}),
}
OUT = ROOT / "out" / "import-graph"


def module_files() -> dict[str, Path]:
    """Dotted module name -> source file, for every module of :data:`PACKAGES`."""
    modules: dict[str, Path] = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            if "node_modules" in path.parts:
                continue
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def _imported_names(tree: ast.AST, module: str, is_package: bool) -> Iterator[tuple[str, int]]:
    """Absolute dotted names a module's import statements name, with their line numbers."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base[: len(base) - node.level + (1 if is_package else 0)]
                prefix = ".".join([*base, node.module] if node.module else base)
            else:
                prefix = node.module or ""
            for alias in node.names:
                yield f"{prefix}.{alias.name}", node.lineno


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The most specific module of ours that ``name`` lies in, or None for other packages."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in modules:
            return candidate
        parts.pop()
    return None


def import_graph() -> dict[str, dict[str, int]]:
    """module -> {imported module: first line that imports it}, over our packages only."""
    modules = module_files()
    graph: dict[str, dict[str, int]] = {}
    for module, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        edges: dict[str, int] = {}
        for name, line in _imported_names(tree, module, path.name == "__init__.py"):
            target = _resolve(name, modules)
            if target is not None and target != module:
                edges.setdefault(target, line)
        graph[module] = edges
    return graph


def find_cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(start: str) -> None:
        # Iterative, so a deep graph cannot hit the recursion limit.
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    cycles.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(cycles)


def wrong_way_imports(graph: dict[str, dict[str, int]]) -> list[str]:
    """Edges from a package to one it may not import, as ``a.b:12 -> c.d``."""
    found = []
    for module, edges in sorted(graph.items()):
        floor = module.split(".")[0]
        for target, line in sorted(edges.items()):
            other = target.split(".")[0]
            if other != floor and other not in ALLOWED[floor]:
                found.append(f"{module}:{line} -> {target}")
    return found


# -- drawing ------------------------------------------------------------------------------------

COLOURS = {
    "lattice_core": "#9ecae1",
    "session": "#a1d99b",
    "replay": "#fdae6b",
    "clients": "#bcbddc",
    "scenes": "#fcbba1",
    "lattice_cli": "#d9d9d9",
    "lattice_testkit": "#fdd0a2",
}


def write_dot(graph: dict[str, dict[str, int]], path: Path, bad: set[tuple[str, str]]) -> None:
    """The graph in Graphviz DOT, one cluster per package; ``bad`` edges drawn red."""
    lines = ["digraph imports {", "  rankdir=BT;", "  node [shape=box, style=filled, fontsize=10];"]
    for package in PACKAGES:
        lines.append(f'  subgraph "cluster_{package}" {{ label="{package}";')
        for module in sorted(m for m in graph if m.split(".")[0] == package):
            lines.append(f'    "{module}" [fillcolor="{COLOURS[package]}"];')
        lines.append("  }")
    for module, edges in sorted(graph.items()):
        for target in sorted(edges):
            colour = " [color=red, penwidth=2]" if (module, target) in bad else ""
            lines.append(f'  "{module}" -> "{target}"{colour};')
    lines.append("}")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def _layers(graph: dict[str, dict[str, int]]) -> dict[str, int]:
    """Longest path down to a module that imports nothing of ours (cycles cut at a revisit)."""
    depth: dict[str, int] = {}
    visiting: set[str] = set()

    def level(node: str) -> int:
        if node in depth:
            return depth[node]
        if node in visiting:
            return 0
        visiting.add(node)
        depth[node] = 1 + max((level(t) for t in graph[node]), default=-1)
        visiting.discard(node)
        return depth[node]

    for node in graph:
        level(node)
    return depth


def write_png(graph: dict[str, dict[str, int]], path: Path, bad: set[tuple[str, str]]) -> None:
    """A layered drawing: modules that import nothing of ours at the bottom, importers above,
    packages in columns, lowest floor on the left; ``bad`` edges red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    layers = _layers(graph)
    columns = {p: i for i, p in enumerate(PACKAGES)}
    rows: dict[tuple[str, int], list[str]] = {}
    for module in sorted(graph):
        rows.setdefault((module.split(".")[0], layers[module]), []).append(module)
    position: dict[str, tuple[float, float]] = {}
    for (package, layer), members in rows.items():
        for i, module in enumerate(members):
            x = columns[package] * 4.0 + (i % 3) * 1.3
            position[module] = (x, layer * 1.0 + (i // 3) * 0.3)
    height = max(layers.values(), default=0) + 2
    fig, ax = plt.subplots(figsize=(22, max(8, height * 1.1)))
    for module, edges in graph.items():
        for target in edges:
            (x0, y0), (x1, y1) = position[module], position[target]
            red = (module, target) in bad
            ax.annotate(
                "",
                xy=(x1, y1),
                xytext=(x0, y0),
                arrowprops={
                    "arrowstyle": "->",
                    "color": "red" if red else "0.6",
                    "lw": 2 if red else 0.4,
                    "alpha": 1 if red else 0.5,
                },
            )
    for module, (x, y) in position.items():
        ax.text(
            x,
            y,
            module.split(".", 1)[-1] if "." in module else module,
            fontsize=6,
            ha="center",
            va="center",
            bbox={"boxstyle": "round", "fc": COLOURS[module.split(".")[0]], "lw": 0.3},
        )
    for package, column in columns.items():
        ax.text(column * 4.0 + 1.3, -1, package, fontsize=12, ha="center", weight="bold")
    ax.set_xlim(-1, len(PACKAGES) * 4.0)
    ax.set_ylim(-1.5, height)
    ax.axis("off")
    ax.set_title("imports between modules (arrow: importer -> imported; red: forbidden)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# -- tests --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def graph() -> dict[str, dict[str, int]]:
    return import_graph()


@pytest.fixture(scope="module")
def drawing(graph) -> Path:
    """Draw the graph before the rules are checked, so a failure leaves a picture to look at."""
    cycles = find_cycles(graph)
    in_cycle = {m for c in cycles for m in c}
    bad = {
        (m, t)
        for m, edges in graph.items()
        for t in edges
        if (m in in_cycle and t in in_cycle)
        or (t.split(".")[0] != m.split(".")[0] and t.split(".")[0] not in ALLOWED[m.split(".")[0]])
    }
    OUT.mkdir(parents=True, exist_ok=True)
    write_dot(graph, OUT / "imports.dot", bad)
    write_png(graph, OUT / "imports.png", bad)
    return OUT


def test_the_graph_sees_every_kind_of_import(graph):
    # Checked on modules whose imports are known, so a parser regression cannot empty the graph.
    assert "lattice_core.mesh" in graph["lattice_core.files"]  # module level
    assert "lattice_core.codec" in graph["lattice_core.files"]  # inside a function
    assert len(graph) > 80


def test_the_rule_finds_a_cycle_and_a_wrong_way_import():
    toy = {"lattice_core.a": {"lattice_core.b": 1}, "lattice_core.b": {"lattice_core.a": 3}}
    toy["session.s"] = {"clients.c": 7}
    toy["clients.c"] = {}
    assert find_cycles(toy) == [["lattice_core.a", "lattice_core.b"]]
    assert wrong_way_imports(toy) == ["session.s:7 -> clients.c"]


def test_no_import_cycles(graph, drawing):
    cycles = find_cycles(graph)
    described = [
        " <-> ".join(c)
        + ": "
        + ", ".join(f"{m}:{graph[m][t]}->{t}" for m in c for t in c if t in graph[m])
        for c in cycles
    ]
    assert not cycles, f"import cycles (drawing in {drawing}):\n" + "\n".join(described)


def test_no_wrong_way_imports(graph, drawing):
    wrong = wrong_way_imports(graph)
    assert not wrong, f"imports against the floors (drawing in {drawing}):\n" + "\n".join(wrong)


def test_the_drawing_is_written(drawing):
    assert (drawing / "imports.dot").read_text().startswith("digraph imports {")
    assert (drawing / "imports.png").stat().st_size > 10_000
