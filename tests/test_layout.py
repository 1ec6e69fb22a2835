"""The package's layering: shared parts in common/, baselines independent of the method, no import circles."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "sb3_spaars"


def unit(module: str) -> str:
    """``sb3_spaars.spaars.policies`` -> ``spaars``: the subpackage (or top-level module) a module belongs to."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def imports_by_unit() -> dict[str, set[str]]:
    """Every import of every module, function-local ones included, outside ``if TYPE_CHECKING:`` blocks."""
    graph: dict[str, set[str]] = {}
    for path in PACKAGE.rglob("*.py"):
        module = ".".join(("sb3_spaars", *path.relative_to(PACKAGE).with_suffix("").parts)).removesuffix(".__init__")
        tree = ast.parse(path.read_text())
        typing_only = {id(node) for block in ast.walk(tree) if isinstance(block, ast.If)
                       and "TYPE_CHECKING" in ast.unparse(block.test) for node in ast.walk(block)}
        names = set()
        for node in ast.walk(tree):
            if id(node) in typing_only:
                continue
            if isinstance(node, ast.Import):
                names |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module)
        own = {unit(name) for name in names if name.startswith("sb3_spaars.")} - {unit(module), ""}
        if module != "sb3_spaars":  # the root wires everything together
            graph.setdefault(unit(module), set()).update(own)
    return graph


def test_no_import_circles_between_subpackages():
    graph = imports_by_unit()

    def reaches(start: str, goal: str, seen: set[str]) -> bool:
        return any(nxt == goal or (nxt not in seen and reaches(nxt, goal, seen | {nxt})) for nxt in graph.get(start, ()))

    circles = sorted(a for a in graph if reaches(a, a, {a}))
    assert not circles, {a: sorted(graph[a]) for a in circles}


@pytest.mark.parametrize("baseline", ["iql", "rlpd"])
def test_baselines_do_not_import_the_method_they_are_compared_with(baseline):
    assert not imports_by_unit()[baseline] & {"spaars", "skills", "callbacks", "wrappers"}
