"""CARNOVEL-HE: the task registry (the highway-env counterpart of CARNOVEL).

A task is data: a map builder with its arguments, a traffic recipe and a route
(fixed start and destination for the OOD tasks, random per seed for Town).
Each task is a gymnasium id, ``gym.make("ripdash/Roundabouts1-v0")``.

Families and counts follow the paper (Appendix A): Town-v0 is the training
distribution; AbnormalTurns0-6, BusyTown0-10, Hills0-3 and Roundabouts0-4 are
the 27 out-of-distribution tasks. Each OOD task has one fixed start/destination
pair; its trials differ by seed (traffic spawn and speeds).

A new task needs no edit of this module: a ``TaskSpec`` whose ``builder`` is a
callable (``(*builder_args) -> roads.GraphSpec``) or the name of a builder given to
``register_builder`` runs in ``World(spec)`` as it is, and ``register_task(spec)``
adds it to the registry and to gymnasium (``gym.make(spec.id)``). Maps are cached
by the spec's content (builder and arguments), never by id alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Callable, Union

from . import roads

FAMILIES = ("Town", "AbnormalTurns", "BusyTown", "Hills", "Roundabouts")
OOD_FAMILIES = FAMILIES[1:]


@dataclass(frozen=True)
class TrafficSpec:
    """How many traffic cars, how fast (fraction of the speed limit), how many of
    them stop now and then (``stopping``: fraction, dwell seconds range), and how
    many are placed on the ego's own route ahead of it."""

    count: int = 8
    speed_factor: tuple[float, float] = (0.75, 1.0)
    stopping: float = 0.0
    dwell: tuple[float, float] = (3.0, 6.0)
    on_route: int = 0


@dataclass(frozen=True)
class TaskSpec:
    id: str  # gymnasium id, e.g. "ripdash/Roundabouts1-v0"
    family: str
    index: int  # -1 for Town
    builder: "Union[str, Callable[..., roads.GraphSpec]]"  # a registered builder's name, or the builder itself
    builder_args: tuple = ()
    traffic: TrafficSpec = field(default_factory=TrafficSpec)
    start: tuple[str, str] | None = None  # road (from node, to node); None: random route
    destination: tuple[str, str] | None = None
    time_factor: float = 1.0  # time limit = time_factor * (route length / 3 m/s) + 20 s
    description: str = ""

    @property
    def short_id(self) -> str:
        return self.id.split("/", 1)[-1]

    @property
    def ood(self) -> bool:
        return self.family != "Town"


def _abnormal(i, start, dest, desc):
    return TaskSpec(f"ripdash/AbnormalTurns{i}-v0", "AbnormalTurns", i, "abnormal_spec", (i,), TrafficSpec(count=4), start, dest, 1.0, desc)


def _busy(i, start, dest, count, speed, stopping, desc):
    return TaskSpec(
        f"ripdash/BusyTown{i}-v0", "BusyTown", i, "town_spec", (), TrafficSpec(count=count, speed_factor=speed, stopping=stopping, on_route=4), start, dest, 2.0, desc
    )


def _build_registry() -> dict[str, TaskSpec]:
    tasks = [
        TaskSpec("ripdash/Town-v0", "Town", -1, "town_spec", (), TrafficSpec(count=10), None, None, 1.0, "training distribution: grid town, light traffic, random routes"),
        _abnormal(0, ("S", "X"), ("X", "A1"), "Y junction: sharp right turn of 130 deg into an acute arm"),
        _abnormal(1, ("S", "X"), ("X", "A1"), "skewed junction: sharp left turn of 120 deg"),
        _abnormal(2, ("S", "E"), ("S", "E"), "hairpin: 180-degree bend of radius 14 m"),
        _abnormal(3, ("S", "E"), ("S", "E"), "S-bend: two opposite tight curves"),
        _abnormal(4, ("S", "X"), ("X", "A0"), "skewed four-way crossing at 45/135 deg: shallow right of 45 deg"),
        _abnormal(5, ("S", "X"), ("X", "A1"), "skewed four-way: left turn of 110 deg across traffic"),
        _abnormal(6, ("S", "B"), ("X", "A1"), "120-degree bend then a skewed junction"),
    ]
    busy = [
        (("J00", "J10"), ("J30", "J31"), 30, (0.35, 0.6), 0.3),
        (("J01", "J11"), ("J31", "J32"), 34, (0.35, 0.6), 0.3),
        (("J10", "J11"), ("J13", "J23"), 30, (0.3, 0.5), 0.4),
        (("J20", "J21"), ("J22", "J12"), 36, (0.35, 0.6), 0.3),
        (("J30", "J31"), ("J32", "J22"), 32, (0.3, 0.55), 0.35),
        (("J03", "J13"), ("J12", "J11"), 34, (0.35, 0.6), 0.3),
        (("J02", "J12"), ("J22", "J21"), 38, (0.3, 0.5), 0.4),
        (("J13", "J12"), ("J02", "J01"), 32, (0.35, 0.6), 0.3),
        (("J23", "J22"), ("J21", "J20"), 36, (0.3, 0.55), 0.35),
        (("J11", "J12"), ("J23", "J33"), 40, (0.3, 0.5), 0.4),
        (("J21", "J22"), ("J12", "J13"), 38, (0.35, 0.6), 0.35),
    ]
    for i, (s, d, n, sp, st) in enumerate(busy):
        tasks.append(_busy(i, s, d, n, sp, st, f"dense slow traffic ({n} cars, {int(st * 100)}% stopping) on a Town route"))
    hills = [
        (("S", "E"), ("S", "E"), "straight road over a 6 m hill"),
        (("S", "E"), ("S", "E"), "straight road over a 10 m hill (steeper grade)"),
        (("S", "X"), ("X", "W"), "a junction on the crest of an 8 m hill, turn left"),
        (("S", "E"), ("S", "E"), "a long curve over a 12 m hill"),
    ]
    for i, (s, d, desc) in enumerate(hills):
        tasks.append(TaskSpec(f"ripdash/Hills{i}-v0", "Hills", i, "hills_spec", (i,), TrafficSpec(count=4), s, d, 1.0, desc))
    rounds = [
        (("A0", "R0"), ("R1", "A1"), "one-lane roundabout, 3 arms, radius 14 m, first exit"),
        (("A0", "R0"), ("R2", "A2"), "one-lane roundabout, 4 arms, radius 18 m, second exit"),
        (("A0", "R0"), ("R3", "A3"), "two-lane roundabout, 4 arms, radius 22 m, third exit"),
        (("A0", "R0"), ("R2", "A2"), "one-lane roundabout, 5 arms, radius 16 m, second exit"),
        (("A0", "R0"), ("R3", "A3"), "two-lane roundabout, 5 arms, radius 26 m, third exit"),
    ]
    for i, (s, d, desc) in enumerate(rounds):
        tasks.append(TaskSpec(f"ripdash/Roundabouts{i}-v0", "Roundabouts", i, "roundabout_spec", (i,), TrafficSpec(count=8), s, d, 1.0, desc))
    return {t.id: t for t in tasks}


#: road builders by name: ``(*builder_args) -> roads.GraphSpec``
BUILDERS: dict[str, Callable[..., "roads.GraphSpec"]] = {name: getattr(roads, name) for name in ("town_spec", "abnormal_spec", "hills_spec", "roundabout_spec")}

TASKS: dict[str, TaskSpec] = _build_registry()


def register_builder(name: str, builder: Callable[..., "roads.GraphSpec"]) -> None:
    """Make ``builder`` available to ``TaskSpec(builder=name)`` (replaces an earlier one)."""
    if not callable(builder):
        raise TypeError(f"builder {name!r} must be callable, got {type(builder).__name__}")
    BUILDERS[str(name)] = builder


def resolve_builder(task: TaskSpec) -> Callable[..., "roads.GraphSpec"]:
    """The callable that builds ``task``'s road graph."""
    if callable(task.builder):
        return task.builder
    if task.builder not in BUILDERS:
        raise KeyError(f"task {task.id}: unknown builder {task.builder!r}; known: {', '.join(BUILDERS)} (or pass a callable, or register_builder)")
    return BUILDERS[task.builder]


def register_task(task: TaskSpec, replace: bool = False) -> TaskSpec:
    """Add ``task`` to the registry (``get_task``, ``rip`` commands) and to gymnasium
    (``gym.make(task.id)``). The id must look like ``ripdash/Name-v0``; an id already
    taken raises ``ValueError`` unless ``replace``. Returns the task."""
    import gymnasium as gym

    if not isinstance(task, TaskSpec):
        raise TypeError(f"register_task takes a TaskSpec, got {type(task).__name__}")
    if not task.id.startswith("ripdash/") or not task.id.endswith("-v0") or "/" in task.short_id:
        raise ValueError(f"task id {task.id!r} must look like 'ripdash/Name-v0'")
    if task.id in TASKS and not replace:
        raise ValueError(f"task {task.id} is registered already (pass replace=True to replace it)")
    resolve_builder(task)  # an unknown builder name fails here, not at the first episode
    TASKS[task.id] = task
    if task.id not in gym.registry:
        gym.register(id=task.id, entry_point="rip_core.world.env:RipDriveEnv", kwargs={"task_id": task.id})
    return task


def get_task(task_id: str) -> TaskSpec:
    """Look a task up by its gymnasium id or short id ("Roundabouts1-v0")."""
    key = task_id if task_id.startswith("ripdash/") else f"ripdash/{task_id}"
    if key not in TASKS:
        raise KeyError(f"unknown task {task_id!r}; `rip tasks` lists the {len(TASKS)} tasks")
    return TASKS[key]


def task_ids(selector: str = "all") -> list[str]:
    """Resolve 'all', 'ood', a family name, or a comma list of ids to task ids."""
    sel = selector.strip()
    if sel == "all":
        return list(TASKS)
    if sel == "ood":
        return [t.id for t in TASKS.values() if t.ood]
    if sel in FAMILIES:
        return [t.id for t in TASKS.values() if t.family == sel]
    return [get_task(s.strip()).id for s in sel.split(",") if s.strip()]


def build_task_map(task: "TaskSpec | str") -> roads.RoadMap:
    """The task's map (a spec, or a registered id), built once per process per content:
    the cache key is the builder itself and its arguments (maps are deterministic), so a
    re-registered id with another builder gets its own map."""
    spec = get_task(task) if isinstance(task, str) else task
    return _build_map(resolve_builder(spec), tuple(spec.builder_args))


@lru_cache(maxsize=64)
def _build_map(builder: Callable[..., "roads.GraphSpec"], args: tuple) -> roads.RoadMap:
    return roads.build_map(builder(*args))
