"""The project's module graph, from its own source: modules, import arrows (function-level imports too), import
cycles, imports that run up the layers, and the longest functions and classes.

    python scripts/module_graph.py [--root DIR] [--top 8]

Layers, lowest first: the policy (lerobot_peract3d/ outside sim/), the worlds (lerobot_peract3d/sim/), the
writers and readers (conversion/) beside LeRobot's discovery module (it registers the policy and the worlds'
envs), the benchmarks (benchmarks/). A module may import its own layer and the ones below; an import of a
higher layer is reported. Run it on two checkouts to compare a change's structure.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

PACKAGES = ("lerobot_peract3d", "conversion", "benchmarks")
TOP_MODULES = ("lerobot_policy_peract3d",)


def layer(module: str) -> int:
    if module in TOP_MODULES:
        return 2
    if module.startswith("benchmarks"):
        return 3
    if module.startswith("conversion"):
        return 2
    if module.startswith("lerobot_peract3d.sim"):
        return 1
    return 0


def modules(root: Path) -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            found[name] = path
    for name in TOP_MODULES:
        if (root / f"{name}.py").is_file():
            found[name] = root / f"{name}.py"
    return found


def imports(tree: ast.AST, known: dict[str, Path], here: str) -> set[str]:
    """The project modules a module imports anywhere in its body (the longest known prefix of each name)."""
    out = set()
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        for name in names:
            parts = name.split(".")
            for n in range(len(parts), 0, -1):
                candidate = ".".join(parts[:n])
                if candidate in known and candidate != here:
                    out.add(candidate)
                    break
    return out


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10_000)
    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def longest(trees: dict[str, ast.AST], kind, top: int) -> list[tuple[int, str]]:
    sized = []
    for module, tree in trees.items():
        for node in ast.walk(tree):
            if isinstance(node, kind):
                parent = next((p.name for p in ast.walk(tree) if isinstance(p, ast.ClassDef) and node in p.body), None)
                name = f"{parent}.{node.name}" if parent and not isinstance(node, ast.ClassDef) else node.name
                sized.append((node.end_lineno - node.lineno + 1, f"{module}:{name}"))
    return sorted(sized, reverse=True)[:top]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1])
    ap.add_argument("--top", type=int, default=8, help="how many of the longest functions and classes to list")
    args = ap.parse_args(argv)
    known = modules(args.root)
    trees = {m: ast.parse(p.read_text(), str(p)) for m, p in known.items()}
    edges = {m: imports(t, known, m) for m, t in trees.items()}
    lines = sum(len(p.read_text().splitlines()) for p in known.values())
    arrows = sum(len(v) for v in edges.values())
    up = sorted((a, b) for a, bs in edges.items() for b in bs if layer(b) > layer(a))
    loops = cycles(edges)
    print(f"{len(known)} modules, {lines} lines, {arrows} import arrows, {len(up)} upward, {len(loops)} cycles")
    for a, b in up:
        print(f"  upward: {a} -> {b}")
    for loop in loops:
        print(f"  cycle: {' <-> '.join(loop)}")
    print("longest functions:")
    for n, name in longest(trees, (ast.FunctionDef, ast.AsyncFunctionDef), args.top):
        print(f"  {n:4d}  {name}")
    print("longest classes:")
    for n, name in longest(trees, ast.ClassDef, args.top):
        print(f"  {n:4d}  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
