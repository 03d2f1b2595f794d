"""`rip train` (moved from ``rip_core.learn.train``, which keeps the training itself).

Its flags are derived from ``TrainConfig`` (``rip_core.cli.flags``): name, type and
default come from the field. Importing this module is light; torch loads with
``rip_core.learn.train`` when the command runs or its options are built.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from .flags import Flag, add_config_flags, config_values

#: rip train's options, one per TrainConfig field they set
FLAGS: tuple[Flag, ...] = (
    Flag("kind", "ensemble: K imitative models (RIP; their data: --members-recipe); dim: one imitative model on all the data (DIM); dropout: one model with MC dropout; cil: CIL baseline (default %(default)s)"),
    Flag("members", "ensemble members K (MC-dropout passes for --kind dropout; default %(default)s)", metavar="K"),
    Flag("epochs", "maximum epochs, one pass of N samples per member (default %(default)s)"),
    Flag("batch_size", "samples per member per step (default %(default)s)"),
    Flag("lr", "Adam learning rate (default %(default)s)"),
    Flag("weight_decay", "decoupled (AdamW) weight decay (default %(default)s)"),
    Flag("patience", "stop after this many epochs without a validation improvement; 0 = never (default %(default)s)"),
    Flag("seed", "seed for init, bootstrap, shuffling and dropout (default %(default)s)"),
    Flag("max_samples", "train on at most N samples (a seeded random subset)", metavar="N"),
    Flag("num_threads", "torch CPU threads (default %(default)s; 0 = torch's choice). On a busy machine run with OMP_WAIT_POLICY=PASSIVE in the environment or use --threads 1: spinning OpenMP threads slow training several-fold there", name="--threads", metavar="THREADS"),
    Flag("dropout", "dropout p for --kind dropout (default %(default)s)"),
    Flag("members_recipe", "the ensemble members' data: bootstrap (the paper's Alg. 1: each member its own resample of the episodes) or full (every member all the data, differing only in initialisation and batch order: deep ensembles; default %(default)s)", choices=("bootstrap", "full")),
    Flag("bootstrap", "what the ensemble's bootstrap resamples: whole episodes or single frames (default %(default)s)", choices=("episode", "frame")),
    Flag("cil_speed_weight", "weight of the CIL speed-prediction loss (default %(default)s)"),
    Flag("cil_perturb", "share of each CIL batch trained from a shifted and turned ego pose with a plan back to the expert's path (recovery augmentation; default %(default)s; 0 = off)"),
    Flag("cil_perturb_lateral", "largest lateral shift (m) of that augmentation (default %(default)s)"),
    Flag("cil_perturb_yaw", "largest turn (degrees) of that augmentation (default %(default)s)"),
    Flag("plan_noise", "std (m) of Gaussian noise added to training plans, so the autoregressive model tolerates off-path prefixes (default %(default)s; 0 = off)"),
)


def _override(text: str) -> tuple[str, Any]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    try:
        return key.strip(), json.loads(value)
    except ValueError:
        return key.strip(), value


def add_train_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``rip train`` options to ``parser`` (a sub-command parser)."""
    import dataclasses

    from ..learn.checkpoint import KINDS
    from ..learn.train import TrainConfig

    p = parser
    p.add_argument("--data", metavar="DIR", help="demonstrations: a folder written by `rip collect` (train/ and val/ splits), or a dashboard recording, a folder of recordings or a LeRobot export of one (`rip export --format lerobot`): its labelled decisions, whole episodes to validation; required unless --join or --member-of")
    p.add_argument("--out", required=True, metavar="FILE", help="checkpoint to write (e.g. models/ensemble.pt)")
    p.add_argument("--join", nargs="+", metavar="FILE", help="no training: stack the members of these dim/ensemble checkpoints (same data and normalisation) into one ensemble")
    p.add_argument("--member-of", metavar="FILE", help="no training: write member --member of this ensemble as a dim checkpoint")
    p.add_argument("--member", type=int, default=0, metavar="K", help="the member --member-of extracts (default %(default)s)")
    add_config_flags(p, TrainConfig, [dataclasses.replace(f, choices=KINDS) if f.field == "kind" else f for f in FLAGS])
    p.add_argument("--model", action="append", type=_override, default=[], metavar="KEY=VALUE", help="override a model setting, e.g. --model hidden=128 (repeatable)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def config_from_args(args: argparse.Namespace):
    """The ``TrainConfig`` the parsed flags describe."""
    from ..learn.train import TrainConfig

    return TrainConfig(**config_values(args, FLAGS), model_overrides=dict(args.model or []))


def run_from_args(args: argparse.Namespace) -> int:
    """Run ``rip train`` from parsed arguments -> exit code (0 ok, 2 bad input, one line on stderr)."""
    from ..learn.checkpoint import CheckpointError
    from ..learn.data import DataError
    from ..learn.train import extract_member, join_members, train
    from ..recording import RecordingError, training_data

    try:
        if args.join and args.member_of:
            raise ValueError("--join and --member-of are two different commands; give one")
        if args.join:
            summary = join_members(args.join, args.out)
        elif args.member_of:
            summary = extract_member(args.member_of, args.member, args.out)
        else:
            if not args.data:
                raise ValueError("--data DIR is required (or --join FILES / --member-of FILE)")
            config = config_from_args(args)
            summary = train(training_data(args.data), args.out, config, progress=not args.quiet)
    except (DataError, CheckpointError, RecordingError, ValueError, TypeError) as e:
        print(f"rip train: error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summary))
    elif args.join or args.member_of:
        vals = ", ".join("-" if v is None else f"{v:.4f}" for v in summary["best_val_per_member"])
        print(f"wrote {summary['checkpoint']}: {summary['kind']} K={summary['members']} (members' best val {summary['val_metric']}: {vals}), data {str(summary['data_hash'])[:12]}")
    else:
        metric = summary["val_metric"]
        print(
            f"wrote {summary['checkpoint']}: {summary['recipe']} K={summary['members']}, "
            f"best val {metric} {summary['best_val']:.4f} (epoch {summary['best_epoch']}; untrained {summary['initial_val']:.4f}), "
            f"{summary['epochs_run']} epochs ({summary['stopped']}) in {summary['seconds']:.1f} s, "
            f"{summary['n_train']} train / {summary['n_val']} val samples"
        )
    return 0
