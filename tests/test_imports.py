"""The import graph, read from the source with ``ast``: no circle, and dependencies point down.

The layers, lowest first: ``formation_marl`` (the core), ``baselines`` (policies and the
checkpoint format), ``train`` and ``eval`` (side by side, never importing each other), and
``formation_marl_cli`` (the command line above both). Every import counts, also one inside
a function; only imports under ``if TYPE_CHECKING:`` are left out, since they never run.
"""

from __future__ import annotations

import ast
import pathlib
from typing import Dict, List, Mapping, Optional, Sequence, Set

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("formation_marl", "baselines", "train", "eval", "formation_marl_cli")
# Which other project packages each package may import.
ALLOWED_IMPORTS: Dict[str, Set[str]] = {
    "formation_marl": set(),
    "baselines": {"formation_marl"},
    "train": {"formation_marl", "baselines"},
    "eval": {"formation_marl", "baselines"},
    "formation_marl_cli": {"formation_marl", "baselines", "train", "eval"},
}


def module_files(root: pathlib.Path = ROOT, packages: Sequence[str] = PACKAGES) -> Dict[str, pathlib.Path]:
    """Dotted module name -> source file, for every module of ``packages`` under ``root``."""
    modules = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def _is_type_checking_guard(node: ast.AST) -> bool:
    if not isinstance(node, ast.If):
        return False
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _runtime_imports(node: ast.AST) -> List[ast.AST]:
    """The ``import`` and ``from ... import`` statements below ``node``, at any depth."""
    found = []
    for child in ast.iter_child_nodes(node):
        if isinstance(child, (ast.Import, ast.ImportFrom)):
            found.append(child)
        elif _is_type_checking_guard(child):
            found.extend(statement for branch in child.orelse for statement in _runtime_imports(branch))
        else:
            found.extend(_runtime_imports(child))
    return found


def _known_module(name: str, known: Mapping[str, pathlib.Path]) -> Optional[str]:
    """``name`` or its nearest enclosing module that is a project module, else ``None``."""
    while name:
        if name in known:
            return name
        name = name.rpartition(".")[0]
    return None


def imported_modules(module: str, known: Mapping[str, pathlib.Path]) -> Set[str]:
    """The project modules that ``module`` imports.

    ``from package import name`` counts as importing the submodule ``package.name`` when
    there is one, else ``package`` itself; relative imports are resolved against ``module``.
    """
    path = known[module]
    is_package = path.name == "__init__.py"
    imported: Set[str] = set()
    for statement in _runtime_imports(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(statement, ast.Import):
            targets = [alias.name for alias in statement.names]
        else:
            if statement.level:
                anchor = module.split(".") if is_package else module.split(".")[:-1]
                anchor = anchor[: len(anchor) - (statement.level - 1)]
                base = ".".join(anchor + ([statement.module] if statement.module else []))
            else:
                base = statement.module or ""
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base for alias in statement.names]
        for target in targets:
            resolved = _known_module(target, known)
            if resolved is not None and resolved != module:
                imported.add(resolved)
    return imported


def import_graph(root: pathlib.Path = ROOT, packages: Sequence[str] = PACKAGES) -> Dict[str, Set[str]]:
    """Module -> the modules of ``packages`` it imports, over every module of ``packages``."""
    known = module_files(root, packages)
    return {module: imported_modules(module, known) for module in known}


def circular_components(graph: Mapping[str, Set[str]]) -> List[Set[str]]:
    """The strongly connected components with more than one module (Tarjan's algorithm):
    each is a set of modules that all import each other, directly or not."""
    index: Dict[str, int] = {}
    lowlink: Dict[str, int] = {}
    stack: List[str] = []
    on_stack: Set[str] = set()
    components: List[Set[str]] = []

    def connect(node: str) -> None:
        index[node] = lowlink[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for neighbour in sorted(graph.get(node, ())):
            if neighbour not in index:
                connect(neighbour)
                lowlink[node] = min(lowlink[node], lowlink[neighbour])
            elif neighbour in on_stack:
                lowlink[node] = min(lowlink[node], index[neighbour])
        if lowlink[node] == index[node]:
            component = set()
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.add(member)
                if member == node:
                    break
            if len(component) > 1:
                components.append(component)

    for node in sorted(graph):
        if node not in index:
            connect(node)
    return components


def find_cycles(graph: Mapping[str, Set[str]]) -> List[List[str]]:
    """One shortest cycle ``[a, b, ..., a]`` through the first module of each of the
    :func:`circular_components`, in sorted order."""
    cycles = []
    for component in circular_components(graph):
        start = min(component)
        # Breadth-first inside the component: the shortest way from start back to start.
        parents: Dict[str, str] = {}
        frontier = [start]
        while start not in parents:
            following = []
            for node in frontier:
                for neighbour in sorted(graph[node] & component):
                    if neighbour not in parents:
                        parents[neighbour] = node
                        following.append(neighbour)
            frontier = following
        path = [start]
        while len(path) == 1 or path[-1] != start:
            path.append(parents[path[-1]])
        cycles.append(path[::-1])
    return sorted(cycles)


def test_the_cycle_finder_finds_a_known_cycle_and_accepts_a_tree():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e", "d"}}
    assert find_cycles(graph) == [["a", "b", "c", "a"]]
    assert find_cycles({"a": {"b", "c"}, "b": {"c"}, "c": set()}) == []


def test_the_graph_sees_relative_function_level_and_submodule_imports(tmp_path):
    package = tmp_path / "formation_marl"
    (package / "inner").mkdir(parents=True)
    (package / "__init__.py").write_text("from formation_marl import leaf\n")
    (package / "leaf.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from formation_marl import typed\n"
        "def late():\n    from .inner import deep\n"
    )
    (package / "typed.py").write_text("")
    (package / "inner" / "__init__.py").write_text("from ..leaf import late\n")
    (package / "inner" / "deep.py").write_text("import formation_marl.inner\n")
    graph = import_graph(tmp_path, ("formation_marl",))
    assert graph == {
        "formation_marl": {"formation_marl.leaf"},
        "formation_marl.leaf": {"formation_marl.inner.deep"},
        "formation_marl.typed": set(),
        "formation_marl.inner": {"formation_marl.leaf"},
        "formation_marl.inner.deep": {"formation_marl.inner"},
    }
    assert find_cycles(graph) == [
        ["formation_marl.inner", "formation_marl.leaf", "formation_marl.inner.deep", "formation_marl.inner"]
    ]


def describe_cycles(graph: Mapping[str, Set[str]]) -> str:
    """Every circle of ``graph`` as text: one cycle, then all the modules caught in it."""
    return "\n".join(
        f"{' -> '.join(cycle)} (modules in this circle: {', '.join(sorted(component))})"
        for cycle, component in zip(find_cycles(graph), sorted(circular_components(graph), key=min))
    )


def test_formation_marl_has_no_import_cycle():
    graph = import_graph(ROOT, ("formation_marl",))
    assert not circular_components(graph), "import cycles in formation_marl:\n" + describe_cycles(graph)


def test_the_project_has_no_import_cycle():
    graph = import_graph()
    assert not circular_components(graph), "import cycles:\n" + describe_cycles(graph)


@pytest.mark.parametrize("package", PACKAGES)
def test_dependencies_point_down(package):
    allowed = ALLOWED_IMPORTS[package] | {package}
    offending = sorted(
        f"{module} imports {target}"
        for module, targets in import_graph().items()
        if module.split(".")[0] == package
        for target in targets
        if target.split(".")[0] not in allowed
    )
    assert not offending, f"{package} may import only {sorted(allowed)}:\n" + "\n".join(offending)


def reachable_modules(graph: Mapping[str, Set[str]], start: str) -> Set[str]:
    """Every module that importing ``start`` imports, directly or not."""
    seen: Set[str] = set()
    pending = [start]
    while pending:
        for target in graph[pending.pop()]:
            if target not in seen:
                seen.add(target)
                pending.append(target)
    return seen


@pytest.mark.parametrize("module", ["laplacian", "polynomial", "linearisation", "equilibria", "tuning"])
def test_closed_form_theory_never_imports_the_simulator(module):
    reachable = reachable_modules(import_graph(ROOT, ("formation_marl",)), f"formation_marl.theory.{module}")
    assert "formation_marl.simulator" not in reachable, sorted(reachable)


# The layers inside ``train``: the shared floor, the data floor above it, and one wing per
# method above both. ``train.cli`` (the ``train`` and ``dataset`` commands) and ``train.registry``
# sit on top and may reach every wing.
TRAIN_FLOORS = ("train.common", "train.data")
TRAIN_WINGS = ("train.imitation", "train.offline", "train.gains", "train.es", "train.apg", "train.ppo", "train.rllib",
               "train.benchmarl")
TRAIN_TOP = ("train", "train.cli", "train.registry")


def train_part(module: str) -> str:
    """The floor or wing of a ``train`` module (``train.ppo.envs`` -> ``train.ppo``)."""
    if module in TRAIN_TOP:
        return module
    return ".".join(module.split(".")[:2])


def test_every_train_module_sits_in_a_floor_or_a_wing():
    strays = sorted(module for module in module_files(ROOT, ("train",))
                    if train_part(module) not in TRAIN_FLOORS + TRAIN_WINGS + TRAIN_TOP)
    assert not strays, f"train modules outside the floors {TRAIN_FLOORS} and wings {TRAIN_WINGS}: {strays}"


def test_no_wing_imports_another_and_floors_import_no_wing():
    allowed = {"train.common": {"train.common"}, "train.data": {"train.common", "train.data"}}
    allowed.update({wing: {"train.common", "train.data", wing} for wing in TRAIN_WINGS})
    offending = sorted(
        f"{module} imports {target}"
        for module, targets in import_graph().items()
        if module.startswith("train.") and train_part(module) in allowed
        for target in targets
        if target.split(".")[0] == "train" and train_part(target) not in allowed[train_part(module)]
    )
    assert not offending, "a wing imports another wing, or a floor imports above itself:\n" + "\n".join(offending)
