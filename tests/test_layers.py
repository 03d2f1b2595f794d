"""The import rules of docs/ARCHITECTURE.md, checked on the source: the lower layers
(``world``, ``plan``) never import the loop runner, training or the CLI; ``rip_core``
never imports the web package; ``app`` has no import circle; nothing probes the
record with ``hasattr``/``getattr``; and each shared name has one definition."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PKG = ROOT / "rip_core"


def _module(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports (top level or inside functions), absolute names."""
    mod = _module(path)
    pkg = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = pkg[: len(pkg) - node.level + 1] if node.level else []
            name = ".".join(base + ([node.module] if node.module else []))
            out.add(name)
            out.update(f"{name}.{a.name}" for a in node.names)  # `from . import x` imports module x
    return out


def _files(*dirs: str) -> list[Path]:
    return sorted(p for d in dirs for p in (ROOT / d).rglob("*.py"))


def test_world_and_plan_never_import_the_loop_runner_training_or_the_cli():
    banned = ("rip_core.loop.episode", "rip_core.learn.train", "rip_core.cli", "rip_core.bench", "rip_core.adarip", "rip_core.agents")
    bad = []
    for f in _files("rip_core/world", "rip_core/plan"):
        for name in _imports(f):
            if any(name == b or name.startswith(b + ".") for b in banned):
                bad.append(f"{f.relative_to(ROOT)} imports {name}")
    assert not bad, "\n".join(bad)
    # the checker sees imports at all (it would pass vacuously otherwise)
    assert "rip_core.world.geometry.wrap" in _imports(PKG / "world" / "control.py")


def test_rip_core_never_imports_the_web_package():
    bad = [f"{f.relative_to(ROOT)} imports {n}" for f in _files("rip_core") for n in _imports(f) if n == "app" or n.startswith("app.")]
    assert not bad, "\n".join(bad)


def test_no_import_circle_inside_app():
    graph = {}
    for f in _files("app"):
        graph[_module(f)] = {n for n in _imports(f) if n.startswith("app.") and n in {_module(g) for g in _files("app")}}
    seen: dict[str, int] = {}

    def visit(m, stack):
        seen[m] = 1
        for n in graph.get(m, ()):
            assert seen.get(n) != 1, f"import circle: {' -> '.join(stack + [n])}"
            if n not in seen:
                visit(n, stack + [n])
        seen[m] = 2

    for m in graph:
        if m not in seen:
            visit(m, [m])
    assert "app.api" in graph["app.main"]  # the graph is real: create_app installs the routes


#: attributes of the record (StepRecord, PlanResult) and of the agent protocols
PROBED = {"candidates", "loglik", "score", "chosen", "plan", "u", "timings", "loglik_chosen", "decision", "infractions",
          "driver", "kind", "follow_plan", "observe_step", "queried", "tau", "model_version", "labels", "events"}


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


def test_each_shared_name_is_defined_once():
    names = ("AGENT_NAMES", "QUERY_MODES", "INFRACTION_KINDS", "PLANNER_NAMES", "COMMANDS")
    where: dict[str, list[str]] = {n: [] for n in names}
    for f in _files("rip_core", "app"):
        for node in ast.parse(f.read_text()).body:
            targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) else []
            for t in targets:
                if isinstance(t, ast.Name) and t.id in where:
                    where[t.id].append(str(f.relative_to(ROOT)))
    assert all(v == ["rip_core/names.py"] for v in where.values()), where
    # the dashboard's request schema is built from them
    from typing import get_args

    from app.schemas import AgentName, PlannerName, QueryMode
    from rip_core import names

    assert get_args(AgentName) == names.AGENT_NAMES and get_args(PlannerName) == names.PLANNER_NAMES and get_args(QueryMode) == names.QUERY_MODES
