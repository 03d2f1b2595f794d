"""The house's rules, checked on the source: one layer order that every import follows
(the ones inside functions included), no import circle, no private name taken from
another module, each shared name from ``rip_core/names.py`` alone, and nothing that
probes the record with ``hasattr``/``getattr``."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: the layers, lowest first. A module may import its own unit (a package, or a module
#: that is a unit by itself) and the units of the layers below; never a unit of its own
#: layer (units of one layer are peers) or of a layer above. ``rip_core`` itself (the
#: package's face: its docstring and ``__version__``) sits under them all.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("rip_core.names", "rip_core.errors"),
    ("rip_core.world",),
    ("rip_core.loop",),
    ("rip_core.learn",),
    ("rip_core.plan",),
    ("rip_core.adarip",),
    ("rip_core.agents",),
    ("rip_core.recording", "rip_core.bench"),
    ("rip_core.cli", "app"),
    ("benchmarks",),
)
PACKAGE_FACE = "rip_core"
#: where the house's modules are (tests are no part of it: they may import anything)
SOURCES = ("rip_core", "app", "benchmarks")


def _module(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _files(*dirs: str, root: Path = ROOT) -> list[Path]:
    return sorted(p for d in dirs for p in (root / d).rglob("*.py"))


def _import_nodes(tree: ast.AST, mod: str, is_package: bool) -> list[tuple[int, str, str | None]]:
    """Every import in ``tree`` (top level, inside functions, under ``TYPE_CHECKING``) as
    ``(line, module, name)``: ``import a.b`` -> ``("a.b", None)``, ``from .x import y`` ->
    (the absolute ``x``, ``"y"``)."""
    pkg = mod.split(".") if is_package else mod.split(".")[:-1]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, None) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = pkg[: len(pkg) - node.level + 1] if node.level else []
            name = ".".join(base + ([node.module] if node.module else []))
            out += [(node.lineno, name, a.name) for a in node.names]
    return out


class House:
    """The modules under ``SOURCES`` of a tree and the import edges between them."""

    def __init__(self, root: Path = ROOT) -> None:
        self.root = root
        self.paths = {_module(p, root): p for p in _files(*SOURCES, root=root)}
        self.trees = {m: ast.parse(p.read_text()) for m, p in self.paths.items()}
        #: (importer, imported module, line, name taken or None)
        self.edges: list[tuple[str, str, int, str | None]] = []
        for m, tree in self.trees.items():
            for line, target, name in _import_nodes(tree, m, self.paths[m].name == "__init__.py"):
                sub = f"{target}.{name}" if name else None
                if sub in self.paths:  # `from . import x` imports module x
                    self.edges.append((m, sub, line, None))
                    continue
                while target and target not in self.paths:  # `import a.b.c` of a non-module
                    target = target.rpartition(".")[0]
                if target and target != m:
                    self.edges.append((m, target, line, name))

    def where(self, m: str, line: int) -> str:
        return f"{self.paths[m].relative_to(self.root)}:{line}"


def unit_of(module: str) -> tuple[int, str] | None:
    """(layer index, unit) of a module of the house; None: it is in no layer."""
    if module == PACKAGE_FACE:
        return -1, PACKAGE_FACE
    for i, layer in enumerate(LAYERS):
        for unit in layer:
            if module == unit or module.startswith(unit + "."):
                return i, unit
    return None


def wrong_way(house: House) -> list[str]:
    """Every import that does not run down the layers (or runs sideways between peers)."""
    bad = []
    for m, target, line, name in house.edges:
        a, b = unit_of(m), unit_of(target)
        if a is None or b is None or a[1] == b[1]:
            continue
        if b[0] >= a[0]:
            what = "a peer of its layer" if b[0] == a[0] else "a layer above"
            bad.append(f"{house.where(m, line)}: {a[1]} imports {target}{'.' + name if name else ''} ({what})")
    return bad


def circles(house: House) -> list[list[str]]:
    """The module circles (strongly connected components of more than one module, or a
    module importing itself), by Tarjan's algorithm."""
    graph: dict[str, set[str]] = {m: set() for m in house.paths}
    for m, target, _line, _name in house.edges:
        graph[m].add(target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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
            if len(comp) > 1 or v in graph[v]:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def _tiny_house(tmp_path: Path, files: dict[str, str]) -> House:
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return House(tmp_path)


def test_every_module_sits_in_a_layer():
    house = House()
    lost = [m for m in house.paths if unit_of(m) is None]
    assert not lost, f"modules in no layer of LAYERS: {lost}"
    units = [u for layer in LAYERS for u in layer]
    assert len(units) == len(set(units))


def test_every_import_runs_down_the_layers():
    house = House()
    bad = wrong_way(house)
    assert not bad, "\n".join(bad)
    # the checker sees imports at all, those inside functions too (it would pass vacuously otherwise)
    edges = {(m, t) for m, t, _l, _n in house.edges}
    assert ("rip_core.world.control", "rip_core.world.geometry") in edges
    assert ("rip_core.agents", "rip_core.plan.agent") in edges  # imported inside load_agent


def test_the_layer_check_catches_what_it_forbids(tmp_path):
    house = _tiny_house(tmp_path, {
        "rip_core/__init__.py": "",
        "rip_core/names.py": "X = 1\n",
        "rip_core/world/__init__.py": "",
        "rip_core/world/a.py": "def f():\n    from ..plan import b  # up, inside a function\n",
        "rip_core/plan/__init__.py": "",
        "rip_core/plan/b.py": "from ..names import X\nfrom ..world import a\n",
        "rip_core/bench/__init__.py": "from ..recording import R  # a peer\n",
        "rip_core/recording.py": "R = 1\n",
        "app/__init__.py": "import rip_core.bench\n",
    })  # fmt: skip
    bad = wrong_way(house)
    assert len(bad) == 2 and "rip_core/world/a.py:2: rip_core.world imports rip_core.plan.b (a layer above)" in bad
    assert "rip_core/bench/__init__.py:1: rip_core.bench imports rip_core.recording.R (a peer of its layer)" in bad
    assert circles(house) == [["rip_core.plan.b", "rip_core.world.a"]]


def test_no_import_circle():
    found = circles(House())
    assert not found, "import circles:\n" + "\n".join(" <-> ".join(c) for c in found)


def test_no_private_name_is_taken_from_another_module():
    """A module's ``_names`` are its own: another module that needs one needs a public face."""
    house = House()
    bad = [f"{house.where(m, line)}: {m} takes {t}.{n}" for m, t, line, n in house.edges if n and n.startswith("_") and not n.startswith("__") and t != m]
    for m, tree in house.trees.items():  # `mod._name` on a module imported whole
        whole = {(a.asname or a.name) for node in ast.walk(tree) if isinstance(node, ast.Import) for a in node.names if a.name in house.paths}
        whole |= {(a.asname or a.name) for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) for a in node.names
                  if f"{_abs(m, node, house)}.{a.name}" in house.paths}  # fmt: skip
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in whole:
                if node.attr.startswith("_") and not node.attr.startswith("__"):
                    bad.append(f"{house.where(m, node.lineno)}: {m} takes {node.value.id}.{node.attr}")
    assert not bad, "\n".join(bad)


def _abs(mod: str, node: ast.ImportFrom, house: House) -> str:
    pkg = mod.split(".") if house.paths[mod].name == "__init__.py" else mod.split(".")[:-1]
    base = pkg[: len(pkg) - node.level + 1] if node.level else []
    return ".".join(base + ([node.module] if node.module else []))


def _names_defined_in(tree: ast.AST) -> set[str]:
    out = set()
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) else []
        out |= {t.id for t in targets if isinstance(t, ast.Name)}
    return out


def test_each_shared_name_is_defined_once_and_imported_from_names():
    house = House()
    shared = _names_defined_in(house.trees["rip_core.names"])
    assert {"AGENT_NAMES", "QUERY_MODES", "INFRACTION_KINDS", "PLANNER_NAMES", "COMMANDS"} <= shared
    again = {m: sorted(shared & _names_defined_in(t)) for m, t in house.trees.items() if m != "rip_core.names"}
    assert not any(again.values()), {m: v for m, v in again.items() if v}
    # taken from names.py itself, never through a module that imported it (tests included)
    bad = [f"{house.where(m, line)}: {n} from {t}" for m, t, line, n in house.edges if n in shared and t != "rip_core.names"]
    for f in _files("tests"):
        for line, target, name in _import_nodes(ast.parse(f.read_text()), _module(f), f.name == "__init__.py"):
            if name in shared and target != "rip_core.names":
                bad.append(f"{f.relative_to(ROOT)}:{line}: {name} from {target}")
    assert not bad, "\n".join(bad)
    # the dashboard's request schema is built from them
    from typing import get_args

    from app.schemas import AgentName, PlannerName, QueryMode
    from rip_core import names

    assert get_args(AgentName) == names.AGENT_NAMES and get_args(PlannerName) == names.PLANNER_NAMES and get_args(QueryMode) == names.QUERY_MODES


#: attributes of the record (StepRecord, PlanResult) and of the agent protocols
PROBED = {"candidates", "loglik", "score", "chosen", "plan", "u", "timings", "loglik_chosen", "decision", "infractions",
          "driver", "kind", "follow_plan", "observe_step", "queried", "tau", "model_version", "labels", "events",
          "decision_pose"}  # fmt: skip


def test_nothing_probes_the_record():
    """A consumer that needs hasattr on a StepRecord/PlanResult (or getattr with a default on
    an agent's protocol attribute) means the record or the protocol lacks a field."""
    probes = []
    for f in _files("rip_core", "app"):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("hasattr", "getattr") and len(node.args) >= 2:
                name = node.args[1]
                if isinstance(name, ast.Constant) and name.value in PROBED:
                    probes.append(f"{f.relative_to(ROOT)}:{node.lineno}: {ast.unparse(node)}")
    assert not probes, "\n".join(probes)
    # the check is live: the issue's own example would be caught
    tree = ast.parse('hasattr(rec.plan, "candidates") and getattr(agent, "kind", "direct")')
    assert sum(isinstance(n, ast.Call) and n.args[1].value in PROBED for n in ast.walk(tree) if isinstance(n, ast.Call)) == 2
