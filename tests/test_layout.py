"""The package's import structure: folders in the order data flows, no import circle, evaluation
independent of the main job. Read from the source (every import, also those inside functions)."""

from __future__ import annotations

import ast
from pathlib import Path

import world4v2x

PKG = Path(world4v2x.__file__).resolve().parent


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _graph() -> dict[str, set[str]]:
    mods = {_module_name(p): p for p in PKG.rglob("*.py")}
    graph = {}
    for name, path in mods.items():
        is_pkg = path.name == "__init__.py"
        base = name.split(".") if is_pkg else name.split(".")[:-1]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    up = base[: len(base) - node.level + 1]
                    root = ".".join(up + ([node.module] if node.module else []))
                else:
                    root = node.module or ""
                targets = [root] + [f"{root}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            for t in targets:
                if t in mods and t != name:
                    deps.add(t)
        graph[name] = deps
    return graph


def _reachable(graph, start) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        m = todo.pop()
        for d in graph.get(m, ()):
            if d not in seen:
                seen.add(d)
                todo.append(d)
    return seen


def _cycles(graph, within: str) -> list[list[str]]:
    nodes = [n for n in graph if n.startswith(within)]
    out = []
    for n in nodes:
        for d in graph[n]:
            if d.startswith(within) and n in _reachable({k: {x for x in v if x.startswith(within)} for k, v in graph.items()}, d):
                out.append([n, d])
    return out


def test_the_engine_has_no_import_circle():
    g = _graph()
    # a package's __init__ re-exporting its modules is not a circle of roles
    g = {k: {d for d in v if not (k == d.rsplit(".", 1)[0] or d == k.rsplit(".", 1)[0])} for k, v in g.items()}
    assert _cycles(g, "world4v2x.engine") == []


def test_evaluating_a_checkpoint_does_not_import_the_main_job():
    g = _graph()
    for entry in ("world4v2x.engine.evaluate", "world4v2x.engine.inference", "world4v2x.engine.sweep",
                  "world4v2x.engine.bandwidth", "world4v2x.engine.export", "world4v2x.api"):
        assert "world4v2x.engine.demo" not in _reachable(g, entry), entry


def test_the_api_depends_on_inference_alone_among_engine_modules():
    direct = {d for d in _graph()["world4v2x.api"] if d.startswith("world4v2x.engine")}
    assert direct == {"world4v2x.engine.inference"}


def test_models_import_neither_data_nor_eval_nor_engine():
    g = _graph()
    for m, deps in g.items():
        if m.startswith("world4v2x.models"):
            bad = {d for d in deps if d.startswith(("world4v2x.data", "world4v2x.eval", "world4v2x.engine"))}
            assert not bad, (m, bad)
