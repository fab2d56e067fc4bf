"""Imports flow one way: no module imports from a floor above its own, and no two modules import
each other through any chain (function-level imports count: a lazy import is still a circle).

Floors, bottom up (a package's sub-floors order its insides the same way)::

    0  messages frames config clock protocols runtime (and the package itself)
    1  perception tracking control
    2  io
    3  app  pipeline
    4  operator
    5  sim: world < vehicle < px4 < render, report, plots, campaign < drivers
    6  eval
    7  commands cli __main__
"""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "companion"

FLOORS = {
    "companion": 0, "companion.messages": 0, "companion.frames": 0, "companion.config": 0, "companion.clock": 0,
    "companion.protocols": 0, "companion.runtime": 0,
    "companion.perception": 1, "companion.tracking": 1, "companion.control": 1,
    "companion.io": 2,
    "companion.app": 3, "companion.pipeline": 3,
    "companion.operator": 4,
    "companion.sim": 5,
    "companion.eval": 6,
    "companion.commands": 7, "companion.cli": 7, "companion.__main__": 7,
}
SUB_FLOORS = {
    "companion.sim": {"world": 0, "vehicle": 1, "px4": 2, "render": 3, "report": 3, "plots": 3, "campaign": 3, "drivers": 4},
    "companion.app": {"state": 0, "signals": 0, "core": 1, "watchdog": 2, "perception_worker": 1, "flight": 2,
                      "ticker": 0, "service": 0, "supervisor": 3},
}


def _modules() -> dict[str, Path]:
    out = {}
    for p in PKG.rglob("*.py"):
        parts = list(p.relative_to(PKG.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _imports(mods: dict[str, Path]) -> dict[str, set[str]]:
    edges: dict[str, set[str]] = {}
    for m, p in mods.items():
        pkg = m if p.name == "__init__.py" else m.rsplit(".", 1)[0]
        found: set[str] = set()
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names if a.name.startswith("companion")}
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                    name = ".".join(base + ([node.module] if node.module else []))
                else:
                    name = node.module or ""
                if name.startswith("companion"):
                    for a in node.names:
                        found.add(f"{name}.{a.name}" if f"{name}.{a.name}" in mods else name)
        edges[m] = {t for t in found if t != m}
    return edges


def _floor(m: str) -> tuple[int, int]:
    top = ".".join(m.split(".")[:2])
    sub = SUB_FLOORS.get(top, {})
    third = m.split(".")[2] if m.count(".") >= 2 else None
    return FLOORS[top], sub.get(third, -1) if third else -1


def test_every_module_has_a_floor():
    missing = sorted({".".join(m.split(".")[:2]) for m in _modules()} - set(FLOORS))
    assert not missing, f"give these a floor in this test: {missing}"
    for top, subs in SUB_FLOORS.items():
        have = {m.split(".")[2] for m in _modules() if m.startswith(top + ".") and m.count(".") >= 2}
        assert have <= set(subs), f"{top}: sub-floors missing for {sorted(have - set(subs))}"


def test_no_import_runs_up_a_floor():
    bad = []
    for a, targets in _imports(_modules()).items():
        fa = _floor(a)
        for b in targets:
            fb = _floor(b)
            same_top = ".".join(a.split(".")[:2]) == ".".join(b.split(".")[:2])
            if fb[0] > fa[0] or (same_top and fa[1] >= 0 and fb[1] > fa[1]):
                bad.append(f"{a} (floor {fa}) imports {b} (floor {fb})")
    assert not bad, "\n".join(sorted(bad))


def test_no_circles():
    edges = _imports(_modules())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in edges:
                continue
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
                cycles.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    # a package's __init__ re-exporting its own submodules is not a circle of ours
    cycles = [c for c in cycles if not all(m.startswith(c[0]) for m in c)]
    assert not cycles, cycles


def test_no_clock_reads_below_the_drivers():
    """app, tracking, control and perception read time from the injected clock (or take it as an
    argument), never from ``time.monotonic()`` / ``time.time()`` (``perf_counter`` measures
    durations, which is not reading the time of day)."""
    bad = []
    for m, p in _modules().items():
        if not m.startswith(("companion.app", "companion.tracking", "companion.control", "companion.perception")):
            continue
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "time"
                    and node.attr in ("monotonic", "time", "monotonic_ns", "time_ns")):
                bad.append(f"{m}:{node.lineno} time.{node.attr}")
    assert not bad, bad
