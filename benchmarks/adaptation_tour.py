"""The Demo's tour as a user gets it (``app.session.TourSession``, the dashboard's
defaults: sample planner, the autopilot answering AdaRIP's queries, ``DEMO_SECONDS`` a
stage), driven headless to its end: per stage the median and p90 of u, queries, who
drove (RIP's share of the steps), how it ended, the model version; then the summary line
the page shows. The issue's figure: the adapted stage's median u at most half of the OOD
stage's, RIP driving most of its steps, and a success.

    nice -n 5 .venv/bin/python benchmarks/adaptation_tour.py --model M --out out/tour.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="adaptation_tour.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=None, help="ensemble checkpoint (default: the shipped one)")
    p.add_argument("--seconds", type=float, default=None, help="simulated seconds a stage (default: the Demo's)")
    p.add_argument("--adapt-steps", type=int, default=None, help="fine-tune steps of the update (default: the dashboard's)")
    p.add_argument("--out", default=None, help="write the stages (JSON) here")
    args = p.parse_args(argv)

    import torch

    from app.session import ModelCache, SessionConfig, TourSession

    torch.set_num_threads(1)
    kw = {}
    if args.seconds is not None:
        kw["demo_seconds"] = args.seconds
    if args.adapt_steps is not None:
        kw["adapt_steps"] = args.adapt_steps
    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        s = TourSession(SessionConfig(demo=True, record=False, query="autopilot", **kw), ModelCache(args.model), Path(tmp))
        try:
            log = s.drive_to_end()
            summary = s.tour_summary
            update = s.ada.versions[-1] if s.ada.versions else None
        finally:
            s.close()
    print("| stage | task | median u | p90 u | queries | RIP's steps | end | model version |")
    print("|---|---|---:|---:|---:|---:|---|---:|")
    for e in log:
        print(f"| {e['stage']} | {e['task']} | {e['u_median']} | {e['u_p90']} | {e['queries']} | {e['rip_steps']}/{e['steps']} | {e['end']} | {e['model_version']} |")
    by = {e["stage"]: e for e in log}
    ood, ad = by.get("ood"), by.get("adapted")
    if ood and ad and ood["u_median"] and ad["u_median"] is not None:
        ratio = ad["u_median"] / ood["u_median"]
        met = ratio <= 0.5 and ad["rip_steps"] > ad["steps"] / 2 and ad["end"] == "success"
        print(f"adapted / OOD median u: {ratio:.3f}; RIP drove {ad['rip_steps']}/{ad['steps']} steps; end: {ad['end']} -> figure {'met' if met else 'missed'}")
    print(f"summary: {summary}")
    print(f"{time.time() - t0:.0f} s")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"model": args.model, "argv": sys.argv[1:], "stages": log, "summary": summary, "update": update}, indent=1))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
