"""The package layers: imports only point down, node packages never import each other, no circles.

Every ``import`` statement of the four code roots is read with ``ast``,
including the lazy ones inside functions, and held against the layer map
below (docs/architecture.md draws the same picture).
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOTS = ("calibration", "devices", "rtc", "tools")

# (module prefix, layer); the longest matching prefix wins. Higher layers may import lower ones.
LAYERS = (
    ("calibration", 0),
    ("devices", 1),
    ("rtc", 2),  # the control law: rtc's top-level modules
    ("rtc.transport", 3),
    ("devices.nodes", 4), ("rtc.node", 4), ("rtc.recording", 4),
    ("tools", 5),  # the package itself: empty
    ("tools.assembly", 5),
    ("tools.replay", 6),
    ("tools.ops", 7),
    ("tools.experiments", 8),
    ("tools.benchmarks", 9),
    ("tools.cli", 10),
)
NODE_PACKAGES = ("devices.nodes", "rtc.node", "rtc.recording")
# what the pure layers (physics, calibration, the law) never import: they do no I/O and keep no time
PURE_LAYER_MAX = 2
NOT_IN_PURE = ("zenoh", "mcap", "foxglove", "threading", "time", "socket", "subprocess")


def module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for root in ROOTS for p in (REPO / root).rglob("*.py")}


def imports(path: Path, name: str) -> set[str]:
    """Every module this file imports (absolute names; ``from pkg import mod`` counts as ``pkg.mod``)."""
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            found.add(mod)
            found.update(f"{mod}.{alias.name}" for alias in node.names)
    return found


def layer(module: str) -> tuple[str, int] | None:
    best = None
    for prefix, rank in LAYERS:
        if module == prefix or module.startswith(prefix + "."):
            if best is None or len(prefix) > len(best[0]):
                best = (prefix, rank)
    return best


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    mods = modules()
    return {name: {m for m in imports(path, name) if m in mods} for name, path in mods.items()}


def test_every_module_has_a_layer() -> None:
    assert [m for m in modules() if layer(m) is None] == []


def test_imports_only_point_down(graph: dict[str, set[str]]) -> None:
    upward = []
    for mod, targets in graph.items():
        (_, rank) = layer(mod)
        upward += [f"{mod} -> {t}" for t in targets if layer(t)[1] > rank]
    assert upward == []


def test_node_packages_meet_only_on_the_bus(graph: dict[str, set[str]]) -> None:
    crossing = []
    for mod, targets in graph.items():
        here = layer(mod)[0]
        if here in NODE_PACKAGES:
            crossing += [f"{mod} -> {t}" for t in targets if layer(t)[0] in NODE_PACKAGES and layer(t)[0] != here]
    assert crossing == []


def test_physics_calibration_and_the_law_do_no_io() -> None:
    found = []
    for name, path in modules().items():
        if layer(name)[1] <= PURE_LAYER_MAX:
            found += [f"{name} imports {m}" for m in imports(path, name) if m.split(".")[0] in NOT_IN_PURE]
    assert found == []


def test_no_import_circles(graph: dict[str, set[str]]) -> None:
    """Tarjan's strongly connected components of the module graph: each must be one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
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
                circles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert circles == []


def test_the_checks_see_a_violation(tmp_path: Path) -> None:
    """The reader finds lazy and relative imports, so the checks above can fail."""
    src = tmp_path / "x.py"
    src.write_text("def f():\n    from tools.assembly import build\n    from .sibling import y\n")
    found = imports(src, "rtc.x")
    assert {"tools.assembly", "tools.assembly.build", "rtc.sibling", "rtc.sibling.y"} <= found
    assert layer("tools.assembly.build")[1] > layer("rtc.x")[1]
