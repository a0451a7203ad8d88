"""The package layout: no import cycle, imports flow one way between the layers, nothing below the
API prints, and no library module below the API receives a Config (AST checks, nothing imported)."""

from __future__ import annotations

import ast
import pathlib
import re

PKG = pathlib.Path(__file__).resolve().parents[1] / "acslwl_jax"

#: What each layer may import inside the package (besides itself). Leaves: vocab, types, errors.
ALLOWED = {
    "model": {"model", "vocab", "types", "errors"},
    "engine": {"model", "engine", "vocab", "types", "errors"},
    "output": {"model", "engine", "output", "vocab", "types", "errors"},
    "reference": {"reference", "vocab"},
    "vocab": set(),
    "types": set(),
    "errors": set(),
}
#: Modules that may print (the Hydra edge).
EDGE = {"acslwl_jax.cli", "acslwl_jax.callbacks", "acslwl_jax.search",
        "acslwl_jax.progress"}  # progress: the console printer of run(progress=True) and the CLI


def _modules() -> dict[str, pathlib.Path]:
    out = {}
    for path in PKG.rglob("*.py"):
        parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: pathlib.Path) -> set[str]:
    """Package modules imported anywhere in the file (function-level imports included)."""
    tree = ast.parse(path.read_text())
    is_pkg = path.name == "__init__.py"
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("acslwl_jax")}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if not mod.startswith("acslwl_jax"):
                continue
            subs = [f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in MODULES]
            found |= set(subs) if subs else {mod}
    return {m for m in found if m != name}


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _layer(name: str) -> str | None:
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else None


def test_no_import_cycle():
    """Depth-first search over the module graph (the package __init__, which only re-exports the API,
    is left out: every submodule import runs it first by Python's rules, not by an import statement)."""
    graph = {k: {m for m in v if m != "acslwl_jax"} for k, v in GRAPH.items() if k != "acslwl_jax"}
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[str] = []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                cycles.append(" -> ".join(stack[stack.index(nxt):] + [nxt]))
            if nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)
    assert not cycles, "import cycles: " + "; ".join(cycles)


def test_layers_import_one_way():
    bad = []
    for name, deps in GRAPH.items():
        layer = _layer(name)
        if layer not in ALLOWED:
            continue
        for dep in deps:
            if _layer(dep) not in ALLOWED[layer] and not (_layer(dep) == layer):
                bad.append(f"{name} imports {dep}")
    assert not bad, "\n".join(bad)


def test_config_is_read_only_at_the_edge():
    """config is imported by the edge only (params, api, preflight, config_docs, study, cli, callbacks,
    search); params by api and the edge."""
    readers = {n for n, deps in GRAPH.items() if "acslwl_jax.config" in deps}
    assert readers <= {"acslwl_jax", "acslwl_jax.params", "acslwl_jax.api", "acslwl_jax.cli",
                       "acslwl_jax.callbacks", "acslwl_jax.preflight", "acslwl_jax.config_docs",
                       "acslwl_jax.study", "acslwl_jax.search"}, readers
    params_users = {n for n, deps in GRAPH.items() if "acslwl_jax.params" in deps}
    assert params_users <= {"acslwl_jax.api", "acslwl_jax.cli"}, params_users


def test_nothing_below_the_edge_prints():
    bad = []
    for name, path in MODULES.items():
        if name in EDGE:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print":
                bad.append(f"{name}:{node.lineno}")
            if isinstance(node, ast.Attribute) and node.attr in ("stdout", "stderr") and \
                    isinstance(node.value, ast.Name) and node.value.id == "sys":
                bad.append(f"{name}:{node.lineno} sys.{node.attr}")
    assert not bad, bad


def test_no_config_parameter_below_the_api():
    """No function in model/, engine/ or output/ takes a ``cfg`` or a ``Config``-annotated parameter
    (a plain mapping of resolved values, e.g. ``store.config_hash(config: Mapping)``, is data)."""
    bad = []
    for name, path in MODULES.items():
        if _layer(name) not in ("model", "engine", "output"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                for a in node.args.args + node.args.kwonlyargs:
                    note = ast.unparse(a.annotation) if a.annotation is not None else ""
                    if a.arg == "cfg" or re.search(r"\bConfig\b", note):
                        bad.append(f"{name}.{node.name}({a.arg})")
    assert not bad, bad
