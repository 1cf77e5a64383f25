"""The code's shape: no module reaches into another object's private members, and there is no import
cycle among warpdem's modules.  Reference: the source itself (read with ast)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = sorted([*ROOT.glob("warpdem/*.py"), *ROOT.glob("kernels/*.py"), *ROOT.glob("scenes/*.py")])

#: the accesses of a private name through something other than ``self``/``cls`` that are not another
#: object's: a class's own members reached through an alias of itself, and Warp's type internals that
#: the persistent step kernel reads (its rewrite on explicit stages, without them, is still to come)
OWN_OR_WARP = {
    ("persistent.py", "rec._add"),  # rec = self, inside the recorder's own __enter__
    ("persistent.py", "rec._nested"),
    ("persistent.py", "wp._src"),  # Warp's Struct and Function types
    ("persistent.py", "t._length_"),  # a Warp vector type's length
    ("persistent.py", "t._shape_"),
    ("persistent.py", "t._wp_scalar_type_"),
    ("persistent.py", "gen.structs[k]._cls"),  # a Warp struct instance's type
    ("pore_pressure.py", "PorePressure._check_type"),  # the class's own static helper
}


def _private_accesses(path: Path) -> set[tuple[str, str]]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            owner = node.value
            if isinstance(owner, ast.Name) and owner.id in ("self", "cls"):
                continue
            out.add((path.name, f"{ast.unparse(owner)}.{node.attr}"))
    return out


def test_no_module_touches_another_objects_private_members():
    found = set().union(*(_private_accesses(p) for p in SOURCES))
    assert found - OWN_OR_WARP == set(), sorted(found - OWN_OR_WARP)
    assert OWN_OR_WARP - found == set(), f"no longer there, drop from the list: {sorted(OWN_OR_WARP - found)}"


def test_no_import_cycle_among_warpdem_modules():
    """Module-level and function-level imports of warpdem's own modules, as a graph: no cycle."""
    names = {p.stem: p for p in ROOT.glob("warpdem/*.py")}
    graph: dict[str, set[str]] = {n: set() for n in names}
    for name, path in names.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
                target = node.module.split(".")[0]
                if target in names and target != name:
                    graph[name].add(target)
            elif isinstance(node, ast.ImportFrom) and node.level == 1 and node.module is None:
                graph[name] |= {a.name for a in node.names if a.name in names}
    graph.pop("__init__", None)
    for deps in graph.values():
        deps.discard("__init__")
    state: dict[str, int] = {}

    def visit(n: str, path: list[str]) -> None:
        state[n] = 1
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                raise AssertionError(f"import cycle: {' -> '.join([*path, n, m])}")
            if m not in state:
                visit(m, [*path, n])
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n, [])
