"""How often a training set holds the state the learned planners crash in: a car 5-12 m
ahead within 1.2 m of the ego's axis that stands still (its footprint in that box the
same in the raster's car channel 2 and in the motion channel 4, the cars 1 s ago), with
the ego faster than 3.5 m/s. Counts per data folder (train split), so expert data and
DAgger rounds can be compared.

    .venv/bin/python benchmarks/dagger_states.py data/town-v3 data/dagger-dim/iter-1/new data/dagger-dim/iter-2/new

``--collect N`` first collects N autopilot Town episodes (seed 0) into each named folder
(``rip collect``'s defaults; resumed where one exists), then counts.
"""

from __future__ import annotations

import argparse

import numpy as np

from rip_core.learn.data import iter_shards, load_meta
from rip_core.world.observe import ObsConfig


def box_mask(obs: dict) -> np.ndarray:
    """``[H, W]`` bool: the cells 5-12 m ahead within 1.2 m of the ego's axis."""
    cfg = ObsConfig(**{k: v for k, v in obs.items() if k in ObsConfig.__dataclass_fields__})
    c = cfg.cell_centres()
    return (c[..., 0] >= 5.0) & (c[..., 0] <= 12.0) & (np.abs(c[..., 1]) <= 1.2)


def count(folder: str) -> dict:
    meta = load_meta(folder)
    box = box_mask(meta["config"]["obs"])
    n = ahead = stopped = fast_stopped = fast_ahead = 0
    for sh in iter_shards(folder, "train"):
        r, v = sh.demos.raster, sh.demos.ego[:, 0]
        cars, past = r[:, 2][:, box] > 0.5, r[:, 4][:, box] > 0.5 if r.shape[1] > 4 else None
        a = cars.any(axis=1)
        # stands still: its footprint in the box is the same now and 1 s ago (1 m cells)
        s = a & (cars == past).all(axis=1) if past is not None else np.zeros_like(a)
        n += len(v)
        ahead += int(a.sum())
        stopped += int(s.sum())
        fast_ahead += int((a & (v > 3.5)).sum())
        fast_stopped += int((s & (v > 3.5)).sum())
    return {"samples": n, "car_ahead": ahead, "car_ahead_fast_ego": fast_ahead, "stopped_ahead": stopped, "stopped_ahead_fast_ego": fast_stopped}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folders", nargs="+")
    ap.add_argument("--collect", type=int, default=0, metavar="N", help="collect N autopilot Town episodes into each folder first")
    args = ap.parse_args()
    if args.collect:
        from rip_core.learn.data import collect

        for f in args.folders:
            collect(f, args.collect, seed=0, val_fraction=0.0, progress=False)
    print("| data | samples | car 5-12 m ahead | ... ego > 3.5 m/s | stopped car 5-12 m ahead | ... ego > 3.5 m/s |")
    print("|---|---:|---:|---:|---:|---:|")
    for f in args.folders:
        c = count(f)
        print(f"| {f} | {c['samples']} | {c['car_ahead']} | {c['car_ahead_fast_ego']} | {c['stopped_ahead']} | {c['stopped_ahead_fast_ego']} |")
    print(f"counted {len(args.folders)} data folder(s)")


if __name__ == "__main__":
    main()
