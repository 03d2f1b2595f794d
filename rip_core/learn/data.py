"""Expert demonstrations D = {(x, y)} (the paper's Assumption 1): collect, store, load.

The autopilot (``world.expert.Autopilot``) drives ``episodes`` episodes through the
shared ``Episode`` loop with ``record_observations=True``. Every decision step
(5 Hz) whose full horizon was driven gives one sample: x = the observation
(raster, ego state, route goals, command) and y = the T ego-frame future
positions actually driven (``Episode.driven_plans``).

Determinism
  Episode ``i`` (0-based) of a run uses seed ``seed * 100003 + i`` and task
  ``tasks[i % len(tasks)]``. The split is a function of the episode seeds only:
  the ``round(val_fraction * episodes)`` episodes (at least 1 when
  ``episodes >= 2`` and ``val_fraction > 0``, at most ``episodes - 1``) with the
  smallest ``sha256("ripdash-split:<seed>")`` go to ``val/``, the rest to
  ``train/``. Each split's episodes, in order, are cut into shards of
  ``episodes_per_shard``; a shard is one unit of work, so the data does not
  depend on ``workers``.

Layout of ``out_dir``
  ``meta.json``            config, package versions, shard plan, counts,
                           per-episode summaries, dataset hash
  ``train/shard-00000.npz`` ...   ``val/shard-00000.npz`` ...

Shard format (``np.savez_compressed``, no pickles; format version 1), N samples:
  ``header``       uint8 [B]: UTF-8 JSON (format_version, split, shard index,
                   episode indices/seeds/tasks, per-episode summaries, counts,
                   config_hash, content_hash)
  ``raster_bits``  uint8 [N, ceil((C-1)*H*W/8)]: every channel but the
                   elevation (0/1 masks: 0-2, and 4, the motion channel, when the
                   config's ``obs.history_s > 0``), packed with ``np.packbits`` over
                   the flattened [C-1, H, W]; C from ``observe.num_channels``
  ``elevation``    float16 [N, H, W]: channel 3, in [-1, 1]
  ``ego``          float32 [N, 3];  ``goals`` float32 [N, G, 2];  ``command`` int8 [N]
  ``y``            float32 [N, T, 2] driven future, ego frame
  ``episode``      int32 [N] episode index in the run;  ``seed`` int64 [N]
  ``task``         unicode [N] task id;  ``step`` int32 [N] control step index;
  ``t``            float32 [N] simulated time [s]
  ``content_hash`` = sha256 over (name, dtype, shape, bytes) of every array but
  the header, in sorted name order. ``dataset_hash`` = sha256 over the shards'
  content hashes, train shards then val shards, in order.

Files are written to a temporary name and ``os.replace``d, so a killed run
leaves whole shards only; rerunning the same ``collect`` call skips shards that
exist and validate and collects the rest. ``out_dir`` holding a collection with
a different config is an error (naming its meta.json), never a mix.
"""

from __future__ import annotations

from ..errors import RipError

import concurrent.futures as cf
import copy
import hashlib
import json
import multiprocessing as mp
import os
import time
import warnings
import zipfile
import zlib
from dataclasses import asdict, dataclass, fields
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from ..loop.episode import Episode, EpisodeConfig
from ..world.env import Observation, WorldConfig
from ..world.observe import ELEVATION, num_channels
from ..world.expert import Autopilot, AutopilotConfig
from ..world.tasks import get_task, task_ids

FORMAT_VERSION = 1
SEED_STRIDE = 100003  # episode i of a run with seed s uses seed s * SEED_STRIDE + i
SPLITS = ("train", "val")
META_NAME = "meta.json"
ARRAY_KEYS = ("raster_bits", "elevation", "ego", "goals", "command", "y", "episode", "seed", "task", "step", "t")
SHARD_KEYS = ("header",) + ARRAY_KEYS
_PACKAGES = ("ripdash", "numpy", "highway-env", "gymnasium", "torch")


class DataError(RipError):
    """A demonstration dataset or shard is missing, corrupt, foreign or mismatched (one line)."""


# ---------------------------------------------------------------------------------------
# The samples
# ---------------------------------------------------------------------------------------
@dataclass
class Demonstrations:
    """N demonstrations (x, y) as numpy arrays (index i is one sample)."""

    raster: np.ndarray  # [N, C, H, W] float32 (C = 5 with the motion channel, 4 without)
    ego: np.ndarray  # [N, 3] float32: speed, yaw rate, acceleration
    goals: np.ndarray  # [N, G, 2] float32 route goals, ego frame
    command: np.ndarray  # [N] int64 index into world.env.COMMANDS
    y: np.ndarray  # [N, T, 2] float32 driven future positions, ego frame
    episode: np.ndarray  # [N] int64 episode index within the collection
    task: np.ndarray  # [N] str task id
    seed: np.ndarray  # [N] int64 episode seed
    step: np.ndarray  # [N] int64 control step of the decision
    t: np.ndarray  # [N] float32 simulated time [s]
    purpose: str = "train"  # "train" or "eval-ood" (from meta.json)

    def __len__(self) -> int:
        return int(self.y.shape[0])

    def subset(self, indices) -> "Demonstrations":
        """The samples at ``indices`` (an int array, a slice or a boolean mask)."""
        idx = np.asarray(indices) if not isinstance(indices, slice) else indices
        kw = {f.name: getattr(self, f.name)[idx] for f in fields(self) if f.name != "purpose"}
        return Demonstrations(**kw, purpose=self.purpose)

    def observation(self, i: int) -> Observation:
        """Sample i's x as the ``Observation`` an agent's ``plan`` receives."""
        return Observation(self.raster[i], self.ego[i], self.goals[i], int(self.command[i]), float(self.t[i]))

    @property
    def episodes(self) -> np.ndarray:
        """Distinct episode indices present -> [E]."""
        return np.unique(self.episode)


@dataclass
class Shard:
    path: Path
    header: dict
    demos: Demonstrations


# ---------------------------------------------------------------------------------------
# Encoding
# ---------------------------------------------------------------------------------------
def _json_bytes(obj) -> np.ndarray:
    return np.frombuffer(json.dumps(obj, sort_keys=True).encode("utf-8"), dtype=np.uint8).copy()


def content_hash(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for k in sorted(ARRAY_KEYS):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _config_hash(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:16]


def _encode_episode(ep: Episode, episode_index: int, task: str) -> dict[str, np.ndarray]:
    keep, y = ep.driven_plans()  # keep: indices into decision steps; y [D, T, 2]
    noisy = getattr(ep.agent, "perturbed", None)
    if noisy:
        # recovery data: keep a sample only if the clean expert drove its whole horizon
        # (its start state may be perturbed: that is what teaches recovery)
        span = int(round(ep.cfg.horizon_s * ep.world.config.sim_hz))
        ok = [j for j, d in enumerate(keep) if not any(k in noisy for k in range(ep.decision_steps[d], ep.decision_steps[d] + span))]
        keep, y = [keep[j] for j in ok], y[ok]
    return _encode_samples(ep, keep, y, episode_index, task)


def _encode_learner_episode(ep: Episode, episode_index: int, task: str) -> dict[str, np.ndarray]:
    """DAgger samples: the learner-visited decisions the ``DAggerDriver`` labelled with a
    clean-expert future forked from that state."""
    labels = ep.agent.labels  # {decision index: y [T, 2]}
    keep = sorted(labels)
    y = np.array([labels[d] for d in keep], dtype=np.float32).reshape(len(keep), ep.cfg.plan_steps, 2)
    return _encode_samples(ep, keep, y, episode_index, task)


def _encode_samples(ep: Episode, keep: list[int], y: np.ndarray, episode_index: int, task: str) -> dict[str, np.ndarray]:
    """The shard arrays of ``ep``'s decisions ``keep`` (indices into its decision steps)
    labelled ``y [D, T, 2]``."""
    obs = [ep.observations[d] for d in keep]
    n = len(obs)
    if n:
        r = np.stack([o.raster for o in obs])  # [D, C, H, W]
        bits = pack_masks(r)
        elev = r[:, ELEVATION].astype(np.float16)
        ego = np.stack([o.ego for o in obs]).astype(np.float32)
        goals = np.stack([o.goals for o in obs]).astype(np.float32)
    else:
        size = ep.world.config.obs.size
        g = ep.world.config.obs.n_goals
        bits = np.zeros((0, _packed_width(num_channels(ep.world.config.obs), size)), np.uint8)
        elev = np.zeros((0, size, size), np.float16)
        ego = np.zeros((0, 3), np.float32)
        goals = np.zeros((0, g, 2), np.float32)
    return {
        "raster_bits": bits,
        "elevation": elev,
        "ego": ego,
        "goals": goals,
        "command": np.array([o.command for o in obs], dtype=np.int8),
        "y": y.astype(np.float32),
        "episode": np.full(n, episode_index, dtype=np.int32),
        "seed": np.full(n, ep.seed, dtype=np.int64),
        "task": np.array([task] * n, dtype="<U64"),
        "step": np.array([ep.decision_steps[d] for d in keep], dtype=np.int32),
        "t": np.array([o.t for o in obs], dtype=np.float32),
    }


def pack_masks(raster: np.ndarray) -> np.ndarray:
    """Rasters ``[N, C, H, W]`` -> ``[N, B]`` uint8: every channel but ``ELEVATION`` (0/1
    masks) packed with ``np.packbits`` over the flattened ``[C-1, H, W]`` (a shard's
    ``raster_bits``; the recordings store them so too). A mask with another value is a
    ``ValueError``."""
    r = np.asarray(raster)
    masks = np.delete(r, ELEVATION, axis=1)
    if not np.all((masks == 0.0) | (masks == 1.0)):
        raise ValueError("raster channels other than the elevation must be 0/1 masks to be bit-packed")
    return np.packbits(masks.reshape(len(r), -1).astype(np.uint8), axis=1)


def unpack_raster(bits: np.ndarray, elevation: np.ndarray, channels: int) -> np.ndarray:
    """``pack_masks``' bits ``[N, B]`` + the elevation ``[N, H, W]`` -> rasters ``[N, C, H, W]``
    float32 (bit-exact for a float32 elevation; a shard's is float16)."""
    return _decode_raster(bits, elevation, channels)


def _packed_width(channels: int, size: int) -> int:
    """Bytes per sample of ``raster_bits``: every channel but the elevation, one bit a cell."""
    return ((channels - 1) * size * size + 7) // 8


def _decode_raster(bits: np.ndarray, elev: np.ndarray, channels: int = 4) -> np.ndarray:
    """[N, B] packed masks + [N, H, W] float16 elevation -> [N, C, H, W] float32
    (the masks are every channel but ``ELEVATION``, in channel order)."""
    n, h, w = elev.shape
    out = np.empty((n, channels, h, w), dtype=np.float32)
    if n:
        m = channels - 1
        masks = np.unpackbits(bits, axis=1, count=m * h * w).reshape(n, m, h, w)
        out[:, :ELEVATION] = masks[:, :ELEVATION]
        out[:, ELEVATION + 1 :] = masks[:, ELEVATION:]
        out[:, ELEVATION] = elev
    return out


def _atomic_write_bytes(path: Path, write: Callable[[Any], None]) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_json(path: Path, obj: dict) -> None:
    """``obj`` as sorted, indented JSON at ``path``, written atomically."""
    data = (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode()
    _atomic_write_bytes(path, lambda f: f.write(data))


# ---------------------------------------------------------------------------------------
# Reading and validating one shard
# ---------------------------------------------------------------------------------------
def _one_line(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}".replace("\n", " ")[:300]


def _read_shard(path: Path, expect: dict | None = None) -> tuple[dict, dict[str, np.ndarray]]:
    """Load and validate one shard -> (header, stored arrays); DataError on any problem.

    ``expect`` may hold config_hash, content_hash, seeds, split, index to check."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: shard file is missing")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in SHARD_KEYS if k not in z.files]
            if missing:
                raise DataError(f"{path}: not a ripdash shard (missing keys: {', '.join(missing)})")
            arrays = {k: z[k] for k in SHARD_KEYS}
    except DataError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, KeyError) as e:
        raise DataError(f"{path}: unreadable or truncated shard ({_one_line(e)})") from None
    try:
        header = json.loads(arrays.pop("header").tobytes().decode("utf-8"))
        if not isinstance(header, dict):
            raise ValueError("header is not a JSON object")
    except (ValueError, UnicodeDecodeError) as e:
        raise DataError(f"{path}: bad shard header ({_one_line(e)})") from None
    if header.get("format_version") != FORMAT_VERSION:
        raise DataError(f"{path}: format version {header.get('format_version')!r}, this ripdash reads {FORMAT_VERSION}")
    n = len(arrays["y"])
    bad = [k for k in ARRAY_KEYS if len(arrays[k]) != n]
    if bad or header.get("samples") != n:
        raise DataError(f"{path}: inconsistent sample counts ({', '.join(bad) or 'header'} vs y={n})")
    got = content_hash(arrays)
    if got != header.get("content_hash"):
        raise DataError(f"{path}: content hash mismatch (header {str(header.get('content_hash'))[:12]}, data {got[:12]}): corrupt shard")
    if expect:
        if "config_hash" in expect and header.get("config_hash") != expect["config_hash"]:
            raise DataError(f"{path}: foreign shard (config {header.get('config_hash')}, this collection {expect['config_hash']})")
        if "content_hash" in expect and expect["content_hash"] and got != expect["content_hash"]:
            raise DataError(f"{path}: content hash {got[:12]} differs from meta.json's {expect['content_hash'][:12]}")
        if "seeds" in expect and header.get("seeds") != list(expect["seeds"]):
            raise DataError(f"{path}: holds episode seeds {header.get('seeds')}, meta.json plans {list(expect['seeds'])}")
    return header, arrays


def _arrays_to_demos(parts: list[dict[str, np.ndarray]], obs_cfg: dict, horizon: int, purpose: str) -> Demonstrations:
    size, g = int(obs_cfg["size"]), int(obs_cfg["n_goals"])

    def cat(k, empty_shape, dtype):
        xs = [p[k] for p in parts]
        return np.concatenate(xs) if xs else np.zeros(empty_shape, dtype)

    C = num_channels(obs_cfg)
    bits = cat("raster_bits", (0, _packed_width(C, size)), np.uint8)
    elev = cat("elevation", (0, size, size), np.float16)
    return Demonstrations(
        raster=_decode_raster(bits, elev, C),
        ego=cat("ego", (0, 3), np.float32).astype(np.float32),
        goals=cat("goals", (0, g, 2), np.float32).astype(np.float32),
        command=cat("command", (0,), np.int8).astype(np.int64),
        y=cat("y", (0, horizon, 2), np.float32).astype(np.float32),
        episode=cat("episode", (0,), np.int32).astype(np.int64),
        task=cat("task", (0,), "<U64").astype(str),
        seed=cat("seed", (0,), np.int64).astype(np.int64),
        step=cat("step", (0,), np.int32).astype(np.int64),
        t=cat("t", (0,), np.float32).astype(np.float32),
        purpose=purpose,
    )


# ---------------------------------------------------------------------------------------
# DAgger: the learner drives, the autopilot labels
# ---------------------------------------------------------------------------------------
#: the fork's label is dropped when its autopilot commits one of these (not a clean future)
_FORK_FAILURES = ("collision", "offroad")


@dataclass
class LearnerConfig:
    """The learner of a DAgger collection (Ross et al. 2011): who drives, how the states it
    visits are labelled.

    Attributes:
        checkpoint: the learner's model (a ``dim`` or ``ensemble`` checkpoint).
        agent: the learned agent that drives (``dim``, ``rip-wcm``, ...); "" picks ``dim``
            for a dim checkpoint and ``rip-wcm`` for an ensemble.
        beta: probability that the autopilot, not the learner, drives each decision
            interval (0.2 s): the mixture policy beta pi* + (1 - beta) pi_hat.
        label_every: label every this-many-th decision. A label forks the world at that
            state and lets a copy of the autopilot drive the whole horizon (4 s): the
            label is that clean-expert future (dropped if the copy collides, leaves the
            road or the episode ends within it).
        planner: the learner's planner (``rip_core.names.PLANNER_NAMES``).
        focus_m: also label EVERY decision at which the autopilot sees a leader closer than
            this (metres along its path; its own gap keeping's reading): the states where
            the learned planners crash, driving into a slower or stopped car, get all the
            labels, the rest every ``label_every``-th (0: off).
    """

    checkpoint: str
    agent: str = ""
    beta: float = 0.5
    label_every: int = 2
    planner: str = "gradient"
    focus_m: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= float(self.beta) <= 1.0:
            raise ValueError(f"beta is a probability, in [0, 1]; got {self.beta}")
        if int(self.label_every) < 1:
            raise ValueError(f"label_every must be at least 1, got {self.label_every}")
        if not float(self.focus_m) >= 0.0:
            raise ValueError(f"focus_m must be >= 0, got {self.focus_m}")


class DAggerDriver:
    """DAgger's mixture policy as a switching agent (``rip_core.loop.types``).

    At every decision the learner plans; with probability ``beta`` the autopilot drives
    until the next decision, otherwise the Tracker follows the learner's plan. The
    autopilot is asked for its action at EVERY control step (its gap keeping and yielding
    keep their state along the driven trajectory), and that action drives when it is its
    turn. Every ``label_every``-th decision forks the world (``copy_world``) with a copy
    of the autopilot, which then drives the horizon alone; its positions, in the frame of
    the decision, are the label. So every label is a clean-expert future from a state the
    mixture visited, and the autopilot is the only labeller.

    ``labels``: {decision index: y [T, 2]}; ``stats``: forks, labels, fork seconds, the
    decisions each driver drove.
    """

    kind = "switching"
    name = "dagger"

    def __init__(self, learner: Any, autopilot: Autopilot, beta: float, label_every: int, offsets: Sequence[int], focus_m: float = 0.0) -> None:
        self.learner = learner
        self.autopilot = autopilot
        self.beta = float(beta)
        self.label_every = int(label_every)
        self.focus_m = float(focus_m)
        self.offsets = [int(o) for o in offsets]  # control steps from a decision to each label position
        self.world = None
        self.tau = None
        self.model_version = 0
        self.queried = False
        self.reset(None)

    def reset(self, world) -> None:
        self.world = world
        seed = 0 if world is None or world.seed is None else int(world.seed)
        self.learner.reset(world, seed=seed)
        self.autopilot.reset(world)
        self.rng = np.random.default_rng([seed, 15485863])
        self.labels: dict[int, np.ndarray] = {}
        self.stats = {"forks": 0, "labels": 0, "fork_s": 0.0, "learner_decisions": 0, "expert_decisions": 0, "focus_forks": 0}
        self.decision = -1
        self.follow_plan = True
        self.driver = "rip"
        self._next = self.autopilot.control(world) if world is not None else (0.0, 0.0)

    def plan(self, observation):
        self.decision += 1
        gap = self.autopilot.driver.leader_gap  # the expert's reading of this state (its last control call)
        focus = self.focus_m > 0 and gap is not None and gap < self.focus_m
        if self.decision % self.label_every == 0 or focus:
            self.stats["focus_forks"] += int(self.decision % self.label_every != 0)
            self._label(self.decision)
        result = self.learner.plan(observation)
        self.follow_plan = bool(self.rng.random() >= self.beta)
        self.driver = "rip" if self.follow_plan else "autopilot"
        self.stats["learner_decisions" if self.follow_plan else "expert_decisions"] += 1
        return result

    def control(self, world) -> tuple[float, float]:
        return self._next

    def observe_step(self, episode, record) -> None:
        self._next = self.autopilot.control(self.world)  # the expert's action in the state now reached

    def _label(self, decision: int) -> None:
        from ..world.env import copy_world
        from ..world.geometry import world_to_ego

        t0 = time.perf_counter()
        self.stats["forks"] += 1
        sim = copy_world(self.world)
        ap = copy.deepcopy(self.autopilot)  # as after its call in this state, whose action is _next
        p0, h0 = sim.ego.position.copy(), float(sim.ego.heading)
        want = set(self.offsets)
        pts = []
        action = self._next
        for k in range(1, self.offsets[-1] + 1):
            if sim.done:
                break
            if k > 1:
                action = ap.control(sim)
            info = sim.step(*action)
            if any(i.kind in _FORK_FAILURES for i in info.new_infractions):
                break
            if k in want:
                pts.append(sim.ego.position.copy())
        self.stats["fork_s"] += time.perf_counter() - t0
        if len(pts) == len(self.offsets):
            self.labels[decision] = world_to_ego(np.array(pts), p0, h0).astype(np.float32)
            self.stats["labels"] += 1


def _learner_config_dict(learner: LearnerConfig | None) -> dict | None:
    if learner is None:
        return None
    path = Path(learner.checkpoint)
    if not path.is_file():
        raise DataError(f"{path}: no such learner checkpoint")
    d = asdict(learner)
    if not d["focus_m"]:
        del d["focus_m"]  # off: the config (and hash) of collections made before the option
    from .checkpoint import file_sha256

    return {**d, "checkpoint": str(path), "sha256": file_sha256(path)}


def _learner_driver(job: dict, ep_cfg: EpisodeConfig, world_config: WorldConfig, cache: dict):
    """The shard's ``DAggerDriver`` and Tracker (the learner loaded once per shard)."""
    if "driver" not in cache:
        lc = job["learner"]
        agent, tracker = job["make_learner"](lc)
        spacing = ep_cfg.horizon_s / ep_cfg.plan_steps
        offsets = np.round(np.arange(1, ep_cfg.plan_steps + 1) * spacing * world_config.sim_hz).astype(int)
        cache["driver"] = (DAggerDriver(agent, Autopilot(job["autopilot"]), lc["beta"], lc["label_every"], offsets, lc.get("focus_m", 0.0)), tracker)
    return cache["driver"]


# ---------------------------------------------------------------------------------------
# Collection
# ---------------------------------------------------------------------------------------
def _resolve_tasks(tasks) -> list[str]:
    if isinstance(tasks, str):
        tasks = task_ids(tasks)
    out = [get_task(t).id for t in tasks]
    if not out:
        raise ValueError("tasks is empty")
    if max(len(t) for t in out) > 64:
        raise ValueError("task ids longer than 64 characters cannot be stored")
    return out


def episode_seed(seed: int, i: int) -> int:
    """The seed of episode i of a collection run with seed ``seed``."""
    return int(seed) * SEED_STRIDE + int(i)


def split_episodes(seeds: Sequence[int], val_fraction: float) -> list[str]:
    """Deterministic split of whole episodes by seed -> ['train' | 'val'] per episode."""
    n = len(seeds)
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    n_val = int(round(val_fraction * n))
    if val_fraction > 0 and n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    else:
        n_val = 0 if n < 2 else n_val
    keys = [hashlib.sha256(f"ripdash-split:{s}".encode()).hexdigest() for s in seeds]
    val = set(sorted(range(n), key=lambda i: (keys[i], i))[:n_val])
    return ["val" if i in val else "train" for i in range(n)]


def _versions() -> dict:
    out = {}
    for p in _PACKAGES:
        try:
            out[p] = importlib_metadata.version(p)
        except importlib_metadata.PackageNotFoundError:
            out[p] = None
    return out


def _make_config(episodes, seed, tasks, val_fraction, episodes_per_shard, world_config: WorldConfig, episode_config: EpisodeConfig, autopilot: AutopilotConfig, learner: dict | None = None, episode_offset: int = 0) -> dict:
    extra: dict[str, Any] = {}  # only what is set, so plain autopilot collections keep their config (and hash)
    if learner is not None:
        extra["learner"] = learner
    if episode_offset:
        extra["episode_offset"] = int(episode_offset)
    return json.loads(
        json.dumps(
            {
                **extra,
                "format_version": FORMAT_VERSION,
                "episodes": int(episodes),
                "seed": int(seed),
                "seed_scheme": f"episode i uses seed * {SEED_STRIDE} + i; task tasks[i % len(tasks)]",
                "tasks": list(tasks),
                "val_fraction": float(val_fraction),
                "episodes_per_shard": int(episodes_per_shard),
                "obs": world_config.obs.to_dict(),
                "world": asdict(world_config),
                "decision_hz": episode_config.decision_hz,
                "T": episode_config.plan_steps,
                "horizon_s": episode_config.horizon_s,
                "spacing_s": episode_config.horizon_s / episode_config.plan_steps,
                "autopilot": asdict(autopilot),
                "storage": "raster channels 0-2 bit-packed uint8 (np.packbits), channel 3 float16",
            }
        )
    )


def _plan(config: dict) -> dict[str, list[dict]]:
    n, tasks = config["episodes"], config["tasks"]
    offset = int(config.get("episode_offset", 0))  # stored episode ids start here (unique in an aggregate)
    seeds = [episode_seed(config["seed"], i) for i in range(n)]
    splits = split_episodes(seeds, config["val_fraction"])
    plan: dict[str, list[dict]] = {}
    for split in SPLITS:
        idx = [i for i in range(n) if splits[i] == split]
        k = config["episodes_per_shard"]
        plan[split] = [
            {
                "file": f"{split}/shard-{j // k:05d}.npz",
                "index": j // k,
                "episodes": [offset + i for i in idx[j : j + k]],
                "seeds": [seeds[i] for i in idx[j : j + k]],
                "tasks": [tasks[i % len(tasks)] for i in idx[j : j + k]],
            }
            for j in range(0, len(idx), k)
        ]
    return plan


def _collect_shard(job: dict, on_episode: Callable[[], None] | None = None) -> dict:
    """Drive one shard's episodes with the autopilot and write the shard -> its header.

    Runs in a worker process (no torch here)."""
    world_config: WorldConfig = job["world_config"]
    ep_cfg = EpisodeConfig(**{**asdict(job["episode_config"]), "record_observations": True})
    parts, summaries = [], []
    cache: dict = {}
    for i, s, task in zip(job["episodes"], job["seeds"], job["tasks"]):
        t0 = time.perf_counter()
        if job.get("learner"):
            driver, tracker = _learner_driver(job, ep_cfg, world_config, cache)
            ep = Episode(task, driver, seed=s, world_config=world_config, config=ep_cfg, tracker=tracker)
            summ = ep.run()
            arr = _encode_learner_episode(ep, i, task)
            extra = {"learner": {k: (round(v, 3) if isinstance(v, float) else v) for k, v in driver.stats.items()}}
        else:
            ep = Episode(task, Autopilot(job["autopilot"]), seed=s, world_config=world_config, config=ep_cfg)
            summ = ep.run()
            arr = _encode_episode(ep, i, task)
            extra = {}
        parts.append(arr)
        summaries.append({"episode": i, "seed": s, "task": task, "split": job["split"], "samples": int(len(arr["y"])), "decisions": len(ep.decision_steps), "success": summ["success"], "infractions": summ["infractions"], "infractions_by_kind": summ["infractions_by_kind"], "duration_s": summ["duration_s"], "progress": summ["progress"], "wall_s": round(time.perf_counter() - t0, 3), **extra})
        del ep
        if on_episode is not None:
            on_episode()
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in ARRAY_KEYS}
    header = {
        "format_version": FORMAT_VERSION,
        "split": job["split"],
        "index": job["index"],
        "episodes": list(job["episodes"]),
        "seeds": list(job["seeds"]),
        "tasks": list(job["tasks"]),
        "samples": int(len(arrays["y"])),
        "samples_per_episode": [s["samples"] for s in summaries],
        "summaries": summaries,
        "config_hash": job["config_hash"],
        "content_hash": content_hash(arrays),
    }
    path = Path(job["out_dir"]) / job["file"]
    _atomic_write_bytes(path, lambda f: np.savez_compressed(f, header=_json_bytes(header), **arrays))
    header["bytes"] = path.stat().st_size
    return header


def _read_meta(out: Path) -> dict:
    p = out / META_NAME
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise DataError(f"{p}: unreadable meta.json ({_one_line(e)})") from None


def collect(out_dir, episodes, workers=1, seed=0, tasks=("ripdash/Town-v0",), val_fraction=0.1, episodes_per_shard=4, progress=True, *, world_config: WorldConfig | None = None, episode_config: EpisodeConfig | None = None, autopilot: AutopilotConfig | None = None, mp_context: str | None = None, learner: LearnerConfig | None = None, make_learner: Callable[[dict], tuple] | None = None, episode_offset: int = 0) -> dict:
    """Let the autopilot drive ``episodes`` episodes and store the demonstrations.

    ``learner`` (DAgger): the learned planner drives instead, mixed with the autopilot
    by ``learner.beta`` (``DAggerDriver``), and the samples are the visited decisions
    labelled with forked clean-autopilot futures; the learner's file and sha256 are part
    of the config. ``make_learner`` (required with ``learner``): ``LearnerConfig`` as a
    dict -> ``(agent, tracker)``, called once per shard in the worker
    (``rip_core.agents.learner_agent``: this layer builds no agents). ``episode_offset``:
    the stored episode ids start there, so that collections can be aggregated
    (``aggregate``) with unique ids.

    ``tasks``: task ids (or a selector string such as "ood"), cycled over episodes.
    ``workers > 1`` collects shards in a process pool, one shard per task; the
    data is identical for any ``workers``. ``mp_context``: "fork" (default where
    the OS has it: works from any script, workers never touch torch) or "spawn"
    (clean workers; the calling script needs an ``if __name__ == "__main__"`` guard). Rerunning skips valid shards (resume); a
    different config in ``out_dir`` raises ``DataError``. Keyword-only
    ``world_config``/``episode_config``/``autopilot`` override defaults (tests,
    experiments) and are part of the config. Returns the meta dict (also written
    to ``out_dir/meta.json``).
    """
    if int(episodes) < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if int(episodes_per_shard) < 1:
        raise ValueError(f"episodes_per_shard must be >= 1, got {episodes_per_shard}")
    tasks = _resolve_tasks(tasks)
    world_config = world_config or WorldConfig()
    episode_config = episode_config or EpisodeConfig()
    autopilot = autopilot or AutopilotConfig()
    if int(episode_offset) < 0:
        raise ValueError(f"episode_offset must be >= 0, got {episode_offset}")
    if learner is not None:
        if any(get_task(t).ood for t in tasks):
            raise ValueError("a learner collection trains models: Town tasks only, not OOD tasks")
        if autopilot.perturb_rate > 0 or autopilot.perturb_accel_rate > 0:
            raise ValueError("a learner collection labels with the clean autopilot: no perturbations")
        if make_learner is None:
            raise ValueError("a learner collection needs make_learner (rip_core.agents.learner_agent) to build the learner")
    learner_dict = _learner_config_dict(learner)
    config = _make_config(episodes, seed, tasks, val_fraction, episodes_per_shard, world_config, episode_config, autopilot, learner_dict, episode_offset)
    chash = _config_hash(config)
    out = Path(out_dir)
    meta_path = out / META_NAME
    versions = _versions()
    if meta_path.exists():
        old = _read_meta(out)
        if old.get("config") != config:
            diff = sorted(k for k in set(config) | set(old.get("config") or {}) if (old.get("config") or {}).get(k) != config.get(k))
            raise DataError(f"{meta_path}: holds a collection with a different config (differs in: {', '.join(diff)}); use another out_dir")
        if old.get("versions") != versions:
            warnings.warn(f"{meta_path}: resuming a collection made with other package versions {old.get('versions')}", stacklevel=2)
    else:
        stray = [p for s in SPLITS for p in (out / s).glob("shard-*.npz")] if out.exists() else []
        if stray:
            raise DataError(f"{meta_path}: missing, but {out} already holds shards (e.g. {stray[0]}); use an empty out_dir")
    for s in SPLITS:
        (out / s).mkdir(parents=True, exist_ok=True)
        for tmp in (out / s).glob(".shard-*.tmp-*"):
            tmp.unlink(missing_ok=True)  # leftovers of a killed run
    plan = _plan(config)
    purpose = "eval-ood" if any(get_task(t).ood for t in tasks) else "train"
    meta = {
        "format_version": FORMAT_VERSION,
        "purpose": purpose,
        "config": config,
        "config_hash": chash,
        "versions": versions,
        "complete": False,
        "shards": plan,
    }
    if not meta_path.exists():
        write_json(meta_path, meta)

    t_start = time.perf_counter()
    headers: dict[str, dict] = {}
    todo = []
    for split in SPLITS:
        for sh in plan[split]:
            path = out / sh["file"]
            if path.exists():
                try:
                    header, _ = _read_shard(path, {"config_hash": chash, "seeds": sh["seeds"]})
                    header["bytes"] = path.stat().st_size
                    headers[sh["file"]] = header
                    continue
                except DataError as e:
                    warnings.warn(f"re-collecting: {e}", stacklevel=2)
            todo.append({**sh, "split": split, "out_dir": str(out), "config_hash": chash, "world_config": world_config, "episode_config": episode_config, "autopilot": autopilot, "learner": learner_dict, "make_learner": make_learner})

    from tqdm.auto import tqdm

    done_eps = sum(len(h["episodes"]) for h in headers.values())
    bar = tqdm(total=int(episodes), initial=done_eps, unit="ep", desc="collect", disable=not progress, dynamic_ncols=True)
    try:
        if workers <= 1 or len(todo) <= 1:
            for job in todo:
                headers[job["file"]] = _collect_shard(job, on_episode=lambda: bar.update(1))
        else:
            # a learner loads torch in the workers: spawned ones, never forks of a process that may hold torch's threads
            ctx = mp.get_context(mp_context or ("fork" if "fork" in mp.get_all_start_methods() and learner is None else "spawn"))
            with cf.ProcessPoolExecutor(max_workers=min(int(workers), len(todo)), mp_context=ctx) as pool:
                futs = {pool.submit(_collect_shard, job): job for job in todo}
                try:
                    for fut in cf.as_completed(futs):
                        job = futs[fut]
                        try:
                            headers[job["file"]] = fut.result()
                        except Exception as e:
                            raise RuntimeError(f"collecting {out / job['file']} failed: {_one_line(e)}") from e
                        bar.update(len(job["episodes"]))
                finally:
                    for f in futs:
                        f.cancel()
    finally:
        bar.close()
    wall = time.perf_counter() - t_start

    # assemble the meta from the shard headers, in plan order
    counts, per_episode, hashes, total_bytes = {}, [], [], 0
    for split in SPLITS:
        n_samples = 0
        for sh in plan[split]:
            h = headers[sh["file"]]
            sh["samples"] = h["samples"]
            sh["content_hash"] = h["content_hash"]
            sh["bytes"] = h["bytes"]
            n_samples += h["samples"]
            total_bytes += h["bytes"]
            hashes.append(h["content_hash"])
            per_episode.extend(h["summaries"])
        counts[split] = {"episodes": sum(len(sh["episodes"]) for sh in plan[split]), "shards": len(plan[split]), "samples": n_samples}
    per_episode.sort(key=lambda s: s["episode"])
    n_all = sum(c["samples"] for c in counts.values())
    fresh = {i for j in todo for i in j["episodes"]}
    collected = [s for s in per_episode if s["episode"] in fresh]
    meta.update(
        {
            "complete": True,
            "counts": counts,
            "episodes": [{k: v for k, v in s.items() if k != "wall_s"} for s in per_episode],
            "dataset_hash": hashlib.sha256("".join(hashes).encode()).hexdigest(),
            "stats": {
                "samples": n_all,
                "bytes": total_bytes,
                "bytes_per_sample": round(total_bytes / max(n_all, 1), 1),
                "samples_per_episode": round(n_all / len(per_episode), 2),
                "success_rate": round(sum(s["success"] for s in per_episode) / len(per_episode), 4),
                "wall_s_per_episode": round(sum(s["wall_s"] for s in per_episode) / len(per_episode), 3),
                **({"learner": _learner_stats(per_episode)} if learner is not None else {}),
            },
            "last_run": {
                "collected_shards": len(todo),
                "skipped_shards": sum(len(plan[s]) for s in SPLITS) - len(todo),
                "collected_episodes": len(collected),
                "workers": int(workers),
                "wall_s": round(wall, 3),
            },
        }
    )
    write_json(meta_path, meta)
    return meta


def _learner_stats(per_episode: list[dict]) -> dict:
    """A learner collection's totals: forks and kept labels, the share of decisions the
    learner drove, and the labels' cost (fork seconds against the episodes' wall time)."""
    tot = {k: sum(s["learner"].get(k, 0) for s in per_episode) for k in ("forks", "labels", "fork_s", "learner_decisions", "expert_decisions", "focus_forks")}
    wall = sum(s["wall_s"] for s in per_episode)
    dec = tot["learner_decisions"] + tot["expert_decisions"]
    return {
        **{k: (round(v, 3) if isinstance(v, float) else v) for k, v in tot.items()},
        "learner_share": round(tot["learner_decisions"] / max(dec, 1), 4),
        "labels_kept": round(tot["labels"] / max(tot["forks"], 1), 4),
        "fork_share_of_wall": round(tot["fork_s"] / max(wall, 1e-9), 4),
        "learner_success_rate": round(sum(s["success"] for s in per_episode) / len(per_episode), 4),
    }


# ---------------------------------------------------------------------------------------
# Aggregation (DAgger's D <- D u D_i)
# ---------------------------------------------------------------------------------------
#: the config fields every part of an aggregate must share (what the arrays mean)
_SHAPE_KEYS = ("format_version", "obs", "T", "horizon_s", "spacing_s", "decision_hz")


def aggregate(out_dir, sources: Sequence[Any]) -> dict:
    """D = the union of complete training collections ``sources`` (``rip collect`` outputs or
    earlier aggregates), written to ``out_dir`` as one demonstrations folder: every shard
    hard-linked (copied where links fail), train shards then val shards in source order,
    each keeping the config hash it was collected under. ``dataset_hash`` is computed as for
    a collection (over the shards' content hashes), so it names the union. The parts must
    agree on the observation and horizon, hold training (not OOD) data and carry distinct
    episode ids and seeds (collect the later ones with another seed and an
    ``episode_offset``). Rerunning with the same sources rebuilds the same folder.
    Returns the meta (also ``out_dir/meta.json``)."""
    if len(sources) < 1:
        raise ValueError("aggregate needs at least one source collection")
    out = Path(out_dir)
    metas = []
    for src in sources:
        m = load_meta(src)
        if not m.get("complete"):
            raise DataError(f"{Path(src) / META_NAME}: collection is incomplete; finish it before aggregating")
        if m.get("purpose", "train") != "train":
            raise DataError(f"{Path(src) / META_NAME}: {m.get('purpose')!r} data cannot be aggregated into training data")
        metas.append(m)
    first = metas[0]["config"]
    for src, m in zip(sources, metas):
        diff = [k for k in _SHAPE_KEYS if m["config"].get(k) != first.get(k)]
        if diff:
            raise DataError(f"{Path(src) / META_NAME}: differs from {sources[0]} in {', '.join(diff)}; cannot aggregate")
    ids: dict[int, str] = {}
    seeds: dict[int, str] = {}
    for src, m in zip(sources, metas):
        for e in m.get("episodes", []):
            for table, key in ((ids, int(e["episode"])), (seeds, int(e["seed"]))):
                if key in table:
                    what = "episode id" if table is ids else "episode seed"
                    raise DataError(f"{src}: {what} {key} is also in {table[key]}; collect with another --seed and --episode-offset")
                table[key] = str(src)
    config = {
        **{k: first.get(k) for k in _SHAPE_KEYS},
        "aggregate_of": [{"dir": str(src), "dataset_hash": m.get("dataset_hash"), "config_hash": m.get("config_hash")} for src, m in zip(sources, metas)],
    }
    chash = _config_hash(config)
    if (out / META_NAME).exists():
        old = _read_meta(out)
        if old.get("config") != config:
            raise DataError(f"{out / META_NAME}: holds other data than this aggregate; use another out_dir")
    shards: dict[str, list[dict]] = {s: [] for s in SPLITS}
    hashes, counts, episodes = [], {}, []
    for split in SPLITS:
        (out / split).mkdir(parents=True, exist_ok=True)
        n_samples, n_eps = 0, 0
        for j, (src, m) in enumerate(zip(sources, metas)):
            for sh in m["shards"][split]:
                name = f"{split}/part{j:02d}-{Path(sh['file']).name}"
                target, origin = out / name, Path(src) / sh["file"]
                if target.exists():
                    target.unlink()
                try:
                    os.link(origin, target)
                except OSError:
                    _atomic_write_bytes(target, lambda f, o=origin: f.write(o.read_bytes()))
                shards[split].append({**sh, "file": name, "config_hash": sh.get("config_hash", m["config_hash"]), "part": j})
                hashes.append(sh["content_hash"])
                n_samples += int(sh["samples"])
                n_eps += len(sh["episodes"])
        counts[split] = {"episodes": n_eps, "shards": len(shards[split]), "samples": n_samples}
    for j, m in enumerate(metas):
        episodes += [{**e, "part": j} for e in m.get("episodes", [])]
    meta = {
        "format_version": FORMAT_VERSION,
        "purpose": "train",
        "config": config,
        "config_hash": chash,
        "versions": _versions(),
        "complete": True,
        "shards": shards,
        "counts": counts,
        "episodes": sorted(episodes, key=lambda e: e["episode"]),
        "dataset_hash": hashlib.sha256("".join(hashes).encode()).hexdigest(),
        "stats": {"samples": sum(c["samples"] for c in counts.values()), "parts": [{"dir": str(src), "samples": sum(c["samples"] for c in m["counts"].values())} for src, m in zip(sources, metas)]},
    }
    write_json(out / META_NAME, meta)
    return meta


def load_meta(data_dir) -> dict:
    """``data_dir/meta.json`` -> dict; DataError if the dir or the file is missing."""
    d = Path(data_dir)
    if not d.is_dir():
        raise DataError(f"{d}: no such demonstrations directory")
    if not (d / META_NAME).is_file():
        raise DataError(f"{d / META_NAME}: missing; {d} is not a ripdash demonstrations directory (run `rip collect`)")
    meta = _read_meta(d)
    if meta.get("format_version") != FORMAT_VERSION or "shards" not in meta or "config" not in meta:
        raise DataError(f"{d / META_NAME}: not a ripdash format-{FORMAT_VERSION} meta.json")
    return meta


def _splits(split: str) -> tuple[str, ...]:
    if split == "all":
        return SPLITS
    if split not in SPLITS:
        raise ValueError(f"split must be 'train', 'val' or 'all', got {split!r}")
    return (split,)


def _iter_raw(data_dir, split: str, skip_bad: bool) -> Iterator[tuple[Path, dict, dict]]:
    d = Path(data_dir)
    meta = load_meta(d)
    if not meta.get("complete"):
        msg = f"{d / META_NAME}: collection is incomplete; rerun the same `rip collect` to finish it"
        if not skip_bad:
            raise DataError(msg)
        warnings.warn(msg + " (loading the shards present)", stacklevel=3)
    for s in _splits(split):
        for sh in meta["shards"][s]:
            path = d / sh["file"]
            try:
                # an aggregate's shards keep the config hash of the collection they came from
                header, arrays = _read_shard(path, {"config_hash": sh.get("config_hash", meta["config_hash"]), "content_hash": sh.get("content_hash"), "seeds": sh["seeds"]})
            except DataError as e:
                if not skip_bad:
                    raise
                warnings.warn(f"skipping bad shard: {e}", stacklevel=3)
                continue
            yield path, header, arrays


def iter_shards(data_dir, split: str = "train", skip_bad: bool = False) -> Iterator[Shard]:
    """Validated shards of a split, in order, one ``Shard(path, header, demos)`` at a time."""
    meta = load_meta(data_dir)
    T, purpose = meta["config"]["T"], meta.get("purpose", "train")
    for path, header, arrays in _iter_raw(data_dir, split, skip_bad):
        yield Shard(path, header, _arrays_to_demos([arrays], meta["config"]["obs"], T, purpose))


def load_demonstrations(data_dir, split: str = "train", skip_bad: bool = False, purpose: str | None = None) -> Demonstrations:
    """All samples of ``split`` ("train", "val" or "all") -> ``Demonstrations``.

    A bad shard raises ``DataError`` (one line naming the file); ``skip_bad=True``
    warns and skips it. ``purpose="train"`` refuses evaluation-only (OOD) data.
    """
    meta = load_meta(data_dir)
    have = meta.get("purpose", "train")
    if purpose is not None and purpose != have:
        raise DataError(f"{Path(data_dir) / META_NAME}: data is for {have!r}, asked for {purpose!r}")
    parts = [arrays for _, _, arrays in _iter_raw(data_dir, split, skip_bad)]
    return _arrays_to_demos(parts, meta["config"]["obs"], meta["config"]["T"], have)
