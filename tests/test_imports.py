"""The package layering, read from the source: every import of every module (function-level ones
included) points down ``benchmarks -> controller -> envs -> worldmodel -> core``, no module
imports itself back through others, and imports inside functions are the exception (heavy or
optional dependencies, each with its reason on the line)."""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Higher layers may import lower ones, never the reverse.
LAYERS = ("core", "worldmodel", "envs", "controller", "benchmarks")
RANK = {name: i for i, name in enumerate(LAYERS)}
MAX_FUNCTION_LEVEL_SHARE = 0.10


@dataclass(frozen=True)
class Import:
    module: str  # the importing module, dotted
    target: str  # the imported internal module, dotted
    line: int
    in_function: bool
    reason: str  # the comment on the import's first line, "" if none


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {
        module_name(p): p
        for pkg in LAYERS
        for p in sorted((ROOT / pkg).rglob("*.py"))
        if ".venv" not in p.parts
    }


def resolve(mod: str, is_package: bool, node: ast.ImportFrom | ast.Import) -> list[str]:
    """The dotted internal modules an import statement names (``from a import b`` names
    ``a.b`` where that is a module, else ``a``)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if node.level:
        base = mod.split(".") if is_package else mod.split(".")[:-1]
        base = base[: len(base) - (node.level - 1)]
        prefix = ".".join([*base, node.module] if node.module else base)
    else:
        prefix = node.module or ""
    return [prefix, *(f"{prefix}.{a.name}" for a in node.names)]


def parse_imports(mods: dict[str, Path]) -> list[Import]:
    out: list[Import] = []
    for mod, path in mods.items():
        text = path.read_text()
        lines = text.splitlines()
        tree = ast.parse(text, filename=str(path))
        stack: list[tuple[ast.AST, bool]] = [(tree, False)]
        while stack:
            node, in_fn = stack.pop()
            for child in ast.iter_child_nodes(node):
                if isinstance(child, ast.If) and ast.unparse(child.test) == "TYPE_CHECKING":
                    continue  # annotations only: not imported at run time
                fn = in_fn or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
                if isinstance(child, ast.Import | ast.ImportFrom):
                    names = resolve(mod, path.name == "__init__.py", child)
                    targets = [n for n in names if n in mods]
                    for t in sorted(set(targets)):
                        line = lines[child.lineno - 1]
                        reason = line.split("#", 1)[1].strip() if "#" in line else ""
                        out.append(Import(mod, t, child.lineno, in_fn, reason))
                stack.append((child, fn))
    return out


@pytest.fixture(scope="module")
def graph() -> tuple[dict[str, Path], list[Import]]:
    mods = modules()
    return mods, parse_imports(mods)


def layer(mod: str) -> str:
    return mod.split(".")[0]


def test_every_package_is_parsed(graph):
    mods, imports = graph
    assert {layer(m) for m in mods} == set(LAYERS)
    assert len(imports) > 150  # the parser sees the project's imports, not nothing


def test_imports_point_down_the_layers(graph):
    _, imports = graph
    upward = [
        f"{i.module}:{i.line} imports {i.target} ({layer(i.module)} -> {layer(i.target)})"
        for i in imports
        if RANK[layer(i.target)] > RANK[layer(i.module)]
    ]
    assert not upward, (
        "imports against the layering " + " > ".join(reversed(LAYERS)) + ":\n" + ("\n".join(upward))
    )


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """A cycle of the directed graph as [a, b, ..., a], or None (iterative DFS)."""
    colour: dict[str, int] = {}
    for start in sorted(edges):
        if colour.get(start):
            continue
        path, it = [start], [iter(sorted(edges.get(start, ())))]
        colour[start] = 1
        while it:
            nxt = next(it[-1], None)
            if nxt is None:
                colour[path.pop()] = 2
                it.pop()
            elif colour.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            elif not colour.get(nxt):
                colour[nxt] = 1
                path.append(nxt)
                it.append(iter(sorted(edges.get(nxt, ()))))
    return None


def test_find_cycle_finds_a_planted_cycle_and_none_in_a_tree():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_no_module_imports_itself_back(graph):
    mods, imports = graph
    edges: dict[str, set[str]] = {m: set() for m in mods}
    for i in imports:
        # A package's __init__ importing its own submodules is how packages re-export; a
        # submodule importing its package's __init__ back would close a loop, which counts.
        if i.target != i.module and not i.module.startswith(i.target + "."):
            edges[i.module].add(i.target)
    cycle = find_cycle(edges)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_function_level_imports_are_few_and_say_why(graph):
    _, imports = graph
    inside = [i for i in imports if i.in_function]
    share = len(inside) / len(imports)
    assert share <= MAX_FUNCTION_LEVEL_SHARE, (
        f"{len(inside)} of {len(imports)} internal imports ({share:.0%}) sit inside functions; "
        f"at most {MAX_FUNCTION_LEVEL_SHARE:.0%} (only for heavy or optional dependencies):\n"
        + "\n".join(f"{i.module}:{i.line} {i.target}" for i in inside)
    )
    silent = [f"{i.module}:{i.line} {i.target}" for i in inside if not i.reason]
    assert not silent, "function-level imports without a one-line reason comment:\n" + "\n".join(
        silent
    )
