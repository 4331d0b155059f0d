"""The layers of docs/architecture.md ("Layers"), checked on the source: no import circle
between modules and no import a layer's rule does not allow.

Every import counts: at module level, inside a function (a lazy import is still a
dependency) and under ``if TYPE_CHECKING:`` (an annotation is one too). ``from pkg import
name`` is an import of the module ``pkg.name`` when that is a module, else of ``pkg``; a
module's own package (imported first by Python) is not an edge. Read with ``ast``: nothing is
imported.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: the layers from the ground up; a module is in the first layer one of whose prefixes it has
GROUND = ("stewartd.errors", "stewartd.files", "stewartd.schema")
LAYERS = {
    "ground": GROUND,
    "rig": ("stewartd.rig",),
    "hal": ("hal",),
    "control": ("stewartd.control",),
    "studies": ("stewartd.studies",),
    "interfaces": ("stewartd.interfaces",),
    "runtime": ("stewartd.runtime",),
    "cli": ("stewartd.cli",),
}
#: what each layer may import besides itself (each folder's ``__init__`` says so)
MAY_IMPORT = {
    "ground": {"ground"},
    "rig": {"ground"},
    "hal": {"ground", "rig"},
    "control": {"ground", "rig"},
    "studies": {"ground", "rig", "control", "hal"},
    "interfaces": {"ground"},
    "runtime": {"ground", "rig", "hal", "control", "studies", "interfaces"},
    "cli": {"ground", "rig", "hal", "control", "studies", "interfaces", "runtime"},
}


def layer_of(module: str) -> str | None:
    if module == "stewartd":  # the package's own __init__: a docstring and __version__
        return "ground"
    for layer, prefixes in LAYERS.items():
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return layer
    return None


def modules(root: Path) -> dict[str, Path]:
    found = {}
    for top in ("stewartd", "hal"):
        for path in sorted((root / top).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


def imports(name: str, path: Path, known: set[str]) -> list[tuple[str, int]]:
    """The first-party modules ``name`` imports, with the line of each import."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            for a in node.names:
                sub = f"{target}.{a.name}"
                out.append((sub if sub in known else target, node.lineno))
    return [(t, line) for t, line in out if layer_of(t) is not None and t != name]


def graph(root: Path) -> dict[str, list[tuple[str, int]]]:
    mods = modules(root)
    known = set(mods)
    return {name: imports(name, path, known) for name, path in mods.items()}


def upward(g) -> list[str]:
    bad = []
    for name, targets in g.items():
        src = layer_of(name)
        for target, line in targets:
            dst = layer_of(target)
            if dst != src and dst not in MAY_IMPORT[src]:
                bad.append(f"{name}:{line} ({src}) imports {target} ({dst})")
    return bad


def circles(g) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    edges = {a: sorted({t for t, _ in ts if t in g}) for a, ts in g.items()}
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for start in edges:
        if start in index:
            continue
        work = [(start, 0)]
        while work:
            v, i = work.pop()
            if i == 0:
                index[v] = low[v] = counter[0]
                counter[0] += 1
                stack.append(v)
                on.add(v)
            for j in range(i, len(edges[v])):
                w = edges[v][j]
                if w not in index:
                    work += [(v, j + 1), (w, 0)]
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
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
                if work:
                    parent = work[-1][0]
                    low[parent] = min(low[parent], low[v])
    return out


def test_every_module_has_a_layer():
    assert [m for m in modules(ROOT) if layer_of(m) is None] == []


def test_no_import_circle():
    assert circles(graph(ROOT)) == []


def test_no_import_a_layer_does_not_allow():
    assert upward(graph(ROOT)) == []


def test_the_schema_imports_no_mathematics():
    """``stewartd.rig.config`` is the schema: it builds on the ground, the channel names and
    the geometry's formulas on arrays, never on the kinematics or dynamics (the loader does)."""
    allowed = {"stewartd.errors", "stewartd.schema", "stewartd.rig.layout", "stewartd.rig.geometry"}
    g = graph(ROOT)
    assert {t for t, _ in g["stewartd.rig.config"]} <= allowed


@pytest.mark.parametrize("arrow, found", [
    # an upward arrow: the rig's mathematics asking for the runtime
    ("stewartd/rig/geometry.py", "upward"),
    # a circle, under TYPE_CHECKING: the ground's schema naming the rig's solver
    ("stewartd/schema.py", "circle"),
])
def test_the_check_can_fail(tmp_path, arrow, found):
    """A scratch copy of the source with one bad arrow added is refused."""
    for top in ("stewartd", "hal"):
        for path in (ROOT / top).rglob("*.py"):
            dest = tmp_path / path.relative_to(ROOT)
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_text(path.read_text())
    target = tmp_path / arrow
    if found == "upward":
        target.write_text(target.read_text() + "\n\ndef _f():\n    from stewartd.runtime import loop\n")
        assert upward(graph(tmp_path)) == [
            f"stewartd.rig.geometry:{len(target.read_text().splitlines())} (rig) imports "
            f"stewartd.runtime.loop (runtime)"]
    else:
        target.write_text(target.read_text() + "\nfrom typing import TYPE_CHECKING\n\nif TYPE_CHECKING:"
                          "\n    from stewartd.rig.loader import load_rig\n")
        assert upward(graph(tmp_path)) != []
        assert any("stewartd.schema" in c and "stewartd.rig.config" in c
                   for c in circles(graph(tmp_path)))
