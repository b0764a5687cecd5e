"""layout_report: how the package's source is laid out, from its syntax trees alone
(nothing is imported).

    .venv/bin/python scripts/layout_report.py            # tie_ros/
    .venv/bin/python scripts/layout_report.py --max-lines 400 --max-function 60

Prints six lists: cycles in the package's import graph (every import statement
counts, the ones inside functions too, marked "lazy"), imports that climb the layers
(LAYERS: a module may import its own layer and those below it), files over
--max-lines lines, functions over --max-function lines (def line to last line, nested
functions included in their parent; functions decorated with numba's njit / jit are
kernels and skipped), the lazy imports (import statements inside a function body)
counted per module, and the lazy imports that do not say why they are lazy.

Why a lazy import is lazy has to be written next to it (imports belong at the top of
a module unless deferring them is the point: a heavy or optional dependency that the
module's other callers must not pay for). The check is textual and simple: a lazy
import is explained when a `#` comment (a real comment token, found with tokenize, not
a `#` inside a string) sits anywhere from 3 lines above the first import of its run
down to the import's own last line, and below the `def` line of the function that
holds it. A run is the import statements that follow one another in one block of
statements (blank and comment lines between them do not break it), so one comment
above a function's block of imports explains all of them; a statement between two
imports starts a new run. test/test_layout.py fails on any unexplained one.

A report only: the exit status is 0 whatever it finds.
"""
from __future__ import annotations

import argparse
import ast
import io
import sys
import tokenize
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
KERNEL_DECORATORS = {"njit", "jit"}
COMMENT_REACH = 3   # lines above a run of lazy imports that its comment may sit on
# the data flow, bottom up: bag -> dataset -> model -> step/checkpoint -> twin -> node -> tools
LAYERS = ("core", "data", "models", "sim", "runtime", "ros", "tools")


@dataclass(frozen=True)
class Edge:
    source: str
    target: str
    line: int
    lazy: bool     # inside a function body


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def package_modules(root: Path) -> dict[str, Path]:
    return {module_name(p, root): p for p in sorted(root.rglob("*.py")) if "__pycache__" not in p.parts}


def _base(module: str, is_package: bool, level: int, name: str | None) -> str:
    """The absolute module a `from ... import` names (relative levels resolved)."""
    if level == 0:
        return name or ""
    parts = module.split(".") if is_package else module.split(".")[:-1]
    parts = parts[:len(parts) - (level - 1)]
    return ".".join(parts + ([name] if name else []))


def _resolve(candidate: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of a dotted name that is one of the package's modules."""
    parts = candidate.split(".")
    while parts:
        name = ".".join(parts)
        if name in modules:
            return name
        parts.pop()
    return None


def _inside_function(node: ast.AST, parents: dict[ast.AST, ast.AST]) -> bool:
    while node in parents:
        node = parents[node]
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            return True
    return False


def import_edges(module: str, path: Path, modules: dict[str, Path]) -> list[Edge]:
    tree = ast.parse(path.read_text(), str(path))
    parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
    is_package = path.name == "__init__.py"
    edges = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [_resolve(alias.name, modules) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _base(module, is_package, node.level, node.module)
            targets = [_resolve(f"{base}.{alias.name}", modules) for alias in node.names]
        else:
            continue
        lazy = _inside_function(node, parents)
        edges += [Edge(module, t, node.lineno, lazy) for t in dict.fromkeys(targets) if t and t != module]
    return edges


@dataclass(frozen=True)
class LazyImport:
    module: str
    line: int
    function: str      # the innermost function that holds it (qualified: Class.method)
    statement: str     # the import's source text, on one line
    explained: bool    # a comment on its lines or within COMMENT_REACH lines above its run


def _comment_lines(source: str) -> set[int]:
    lines = set()
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            lines.add(token.start[0])
    return lines


def _run_start(node: ast.stmt, parent: ast.AST) -> int:
    """The first line of the run of import statements that `node` ends (its block's
    statements just before it that are imports too)."""
    for _field, value in ast.iter_fields(parent):
        if isinstance(value, list) and node in value:
            k = value.index(node)
            while k > 0 and isinstance(value[k - 1], (ast.Import, ast.ImportFrom)):
                k -= 1
            return value[k].lineno
    return node.lineno


def lazy_imports(module: str, path: Path) -> list[LazyImport]:
    """The import statements inside function bodies, each with whether a comment says why."""
    source = path.read_text()
    tree = ast.parse(source, str(path))
    comments = _comment_lines(source)
    parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, (ast.Import, ast.ImportFrom)):
            continue
        chain, up = [], node
        while up in parents:
            up = parents[up]
            chain.append(up)
        functions = [n for n in chain if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]
        if not functions:
            continue
        names = [n.name for n in reversed(chain) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))]
        first = max(_run_start(node, parents[node]) - COMMENT_REACH, functions[0].lineno + 1)
        explained = any(line in comments for line in range(first, node.end_lineno + 1))
        statement = " ".join(ast.get_source_segment(source, node).split())
        found.append(LazyImport(module, node.lineno, ".".join(names), statement, explained))
    return sorted(found, key=lambda i: i.line)


def lazy_count_lines(modules: dict[str, Path]) -> list[str]:
    """`module: count` for every module with lazy imports, most first."""
    counts = {m: len(lazy_imports(m, p)) for m, p in modules.items()}
    return [f"  {m}: {n}" for m, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])) if n]


def unexplained_lines(modules: dict[str, Path]) -> list[str]:
    """The lazy imports without a comment saying why, one line each."""
    lines = []
    for m, p in modules.items():
        for i in lazy_imports(m, p):
            if not i.explained:
                lines.append(f"  {m}:{i.line} in {i.function}: {i.statement}")
    return lines


def strongly_connected(nodes: list[str], edges: list[Edge]) -> list[list[str]]:
    """Tarjan's components with more than one module: the import cycles."""
    graph: dict[str, list[str]] = {n: [] for n in nodes}
    for e in edges:
        graph[e.source].append(e.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in graph[node]:
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10 * len(nodes) + 100))
    for n in nodes:
        if n not in index:
            visit(n)
    return sorted(found)


def _is_kernel(node: ast.AST) -> bool:
    for deco in getattr(node, "decorator_list", []):
        target = deco.func if isinstance(deco, ast.Call) else deco
        name = target.attr if isinstance(target, ast.Attribute) else getattr(target, "id", "")
        if name in KERNEL_DECORATORS:
            return True
    return False


def long_functions(path: Path, limit: int) -> list[tuple[str, int, int]]:
    """(qualified name, def line, length) of the functions longer than `limit` lines."""
    tree = ast.parse(path.read_text(), str(path))
    out = []

    def walk(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if _is_kernel(child):
                    continue
                name = f"{prefix}{child.name}"
                length = child.end_lineno - child.lineno + 1
                if length > limit:
                    out.append((name, child.lineno, length))
                walk(child, f"{name}.")
            elif isinstance(child, ast.ClassDef):
                walk(child, f"{prefix}{child.name}.")
            else:
                walk(child, prefix)

    walk(tree, "")
    return out


def cycle_lines(modules: dict[str, Path]) -> list[str]:
    edges = [e for m, p in modules.items() for e in import_edges(m, p, modules)]
    lines = []
    for component in strongly_connected(sorted(modules), edges):
        members = set(component)
        inside = [e for e in edges if e.source in members and e.target in members]
        lines.append("  " + " <-> ".join(component))
        lines += [f"      {e.source}:{e.line} imports {e.target}{' (lazy)' if e.lazy else ''}" for e in inside]
    return lines


def layer_of(module: str) -> int | None:
    parts = module.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 1 and parts[1] in LAYERS else None


def upward_lines(modules: dict[str, Path]) -> list[str]:
    """Imports from a module of a lower layer to one of a higher layer."""
    lines = []
    for m, p in modules.items():
        for e in import_edges(m, p, modules):
            low, high = layer_of(e.source), layer_of(e.target)
            if low is not None and high is not None and high > low:
                lines.append(f"  {e.source}:{e.line} ({LAYERS[low]}) imports {e.target} ({LAYERS[high]})"
                             f"{' (lazy)' if e.lazy else ''}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="layout_report", description=__doc__.split("\n\n")[0])
    parser.add_argument("root", nargs="?", type=Path, default=REPO / "tie_ros",
                        help="package folder (default tie_ros/)")
    parser.add_argument("--max-lines", type=int, default=500, help="file length limit (default 500)")
    parser.add_argument("--max-function", type=int, default=80, help="function length limit (default 80)")
    args = parser.parse_args(argv)
    root = args.root.resolve()
    modules = package_modules(root)
    shown = lambda p: p.relative_to(root.parent)  # noqa: E731
    cycles = cycle_lines(modules)
    print(f"import cycles among {len(modules)} modules: {'none' if not cycles else ''}")
    print("\n".join(cycles)) if cycles else None
    upward = upward_lines(modules)
    print(f"imports that climb the layers {' < '.join(LAYERS)}: {'none' if not upward else ''}")
    print("\n".join(upward)) if upward else None
    sizes = [(len(p.read_text().splitlines()), p) for p in modules.values()]
    big = sorted(((n, p) for n, p in sizes if n > args.max_lines), reverse=True)
    print(f"files over {args.max_lines} lines: {'none' if not big else ''}")
    for n, p in big:
        print(f"  {shown(p)}: {n}")
    long = sorted(((length, f"{shown(p)}:{line} {name}") for p in modules.values()
                   for name, line, length in long_functions(p, args.max_function)), reverse=True)
    print(f"functions over {args.max_function} lines (numba njit/jit kernels skipped): {'none' if not long else ''}")
    for length, where in long:
        print(f"  {where}: {length}")
    counts = lazy_count_lines(modules)
    total = sum(len(lazy_imports(m, p)) for m, p in modules.items())
    print(f"lazy imports (inside functions): {total} in {len(counts)} modules")
    print("\n".join(counts)) if counts else None
    unexplained = unexplained_lines(modules)
    print(f"lazy imports without a comment on their line or the {COMMENT_REACH} above their run: "
          f"{'none' if not unexplained else len(unexplained)}")
    print("\n".join(unexplained)) if unexplained else None
    return 0


if __name__ == "__main__":
    sys.exit(main())
