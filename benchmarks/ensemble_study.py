"""The selection study's table: per training run (recipe, seed) and method, the Town
validation NLL, Town closed-loop success on development seeds and OOD success, with the
rank correlations between them over runs.

    .venv/bin/python benchmarks/ensemble_study.py benchmarks/ensemble-study/runs.json --out benchmarks/ensemble-study

The spec (JSON) names the runs and where their episodes are:

    {"town": ["out/dev-v3"],                       # benchmarks/town_runs.py folders
     "ood": {"dim-s0": "out/ood/dim-s0", ...},     # rip bench folders, one per run label
     "runs": [{"label": "dim-s0", "recipe": "dim", "seed": 0, "checkpoint": "models/dim-s0.pt",
               "methods": ["dim"]}, ...]}

Town success is read from the town_runs rows whose ``run`` is the label; OOD success from
the bench folder's ``episodes.csv`` (its ``method`` column). Validation NLL is the mean of
the checkpoint's members' best (one value for DIM), read from the checkpoint or, where the
file is absent, from the town folders' ``checkpoints.json``. Writes ``study.md`` and ``study.csv``
to ``--out`` and prints the table. Measure only: the OOD column is never used to choose.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from rip_core.bench.publish import sha256


def spearman(a: list[float], b: list[float]) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3:
        return float("nan")
    ra = np.argsort(np.argsort(a[ok])).astype(float)
    rb = np.argsort(np.argsort(b[ok])).astype(float)
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def town_rows(folders: list[str]) -> list[dict]:
    rows = []
    for f in folders:
        p = Path(f) / "episodes.jsonl"
        if p.exists():
            rows += [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
    return rows


def ood_rows(folder: str | None) -> list[dict]:
    if not folder or not (Path(folder) / "episodes.csv").exists():
        return []
    with open(Path(folder) / "episodes.csv") as f:
        return [r for r in csv.DictReader(f) if r.get("status", "ok") == "ok"]


def recorded_checkpoints(folders: list[str]) -> dict[str, dict]:
    """Run label -> what ``town_runs.py`` recorded of its checkpoint (``checkpoints.json``:
    sha256, recipe, data hash, best validation NLL per member)."""
    out: dict[str, dict] = {}
    for f in folders:
        p = Path(f) / "checkpoints.json"
        if p.exists():
            out.update(json.loads(p.read_text()))
    return out


def checkpoint_info(run: dict, recorded: dict[str, dict]) -> dict:
    """The run's sha256, data hash and per-member best validation NLL: read from its
    checkpoint file where it exists, else from the town folders' record of it (so the
    table can be rebuilt from a published folder without the checkpoints)."""
    path = Path(run["checkpoint"])
    if path.is_file():
        import torch

        meta = torch.load(path, map_location="cpu", weights_only=True)
        summ = meta.get("summary") or {}
        per = summ.get("best_val_per_member") or [summ.get("best_val")]
        return {"sha256": sha256(str(path)), "data_hash": meta.get("data_hash"), "per_member": [v for v in per if v is not None]}
    rec = recorded.get(run["label"])
    if rec is None or rec.get("sha256") is None:
        raise SystemExit(f"run {run['label']!r}: no checkpoint {path} and no record of it in the town folders' checkpoints.json")
    per = rec.get("best_val_per_member") or [rec.get("best_val")]
    return {"sha256": rec["sha256"], "data_hash": rec.get("data_hash"), "per_member": [v for v in per if v is not None]}


def build(spec: dict) -> list[dict]:
    town = town_rows(spec.get("town", []))
    recorded = recorded_checkpoints(spec.get("town", []))
    out = []
    for run in spec["runs"]:
        info = checkpoint_info(run, recorded)
        per = info["per_member"]
        ood = ood_rows(spec.get("ood", {}).get(run["label"]))
        for m in run["methods"]:
            t = [r for r in town if r["run"] == run["label"] and r["method"] == m]
            o = [r for r in ood if r["method"] == m]
            fam = {}
            for r in o:
                fam.setdefault(r["family"], []).append(r["success"] == "True")
            out.append(
                {
                    "label": run["label"],
                    "recipe": run["recipe"],
                    "seed": run.get("seed"),
                    "method": m,
                    "members": len(per),
                    "val_nll": float(np.mean(per)) if per else float("nan"),
                    "val_nll_worst_member": float(np.max(per)) if per else float("nan"),
                    "town_success": sum(r["success"] for r in t),
                    "town_n": len(t),
                    "town_collisions": sum(r["infractions_by_kind"].get("collision", 0) for r in t),
                    "ood_success": sum(r["success"] == "True" for r in o),
                    "ood_n": len(o),
                    **{f"ood_{k}": f"{sum(v)}/{len(v)}" for k, v in sorted(fam.items())},
                    "checkpoint": run["checkpoint"],
                    "sha256": info["sha256"],
                    "data_hash": info["data_hash"],
                    **({"val_name": run["val"]} if "val" in run else {}),  # what the val column measures, when not the NLL (CIL: "L1")
                }
            )
    return out


def val_names(rows: list[dict]) -> str:
    """What the val column measures: the NLL, or what the spec's runs name (``"val": "L1"``)."""
    return " / ".join(sorted({r.get("val_name", "NLL") for r in rows}))


def markdown(rows: list[dict]) -> str:
    fams = sorted({k for r in rows for k in r if k.startswith("ood_") and k not in ("ood_success", "ood_n")})
    val = val_names(rows)
    head = f"| run | recipe | method | val {val} (mean / worst member) | Town dev success | collisions | OOD success |" + "".join(f" {f[4:]} |" for f in fams)
    lines = [head, "|" + "---|" * (7 + len(fams))]
    for r in rows:
        town = f"{r['town_success']}/{r['town_n']}" if r["town_n"] else "-"
        ood = f"{r['ood_success']}/{r['ood_n']} ({100 * r['ood_success'] / r['ood_n']:.0f} %)" if r["ood_n"] else "-"
        lines.append(f"| {r['label']} | {r['recipe']} | {r['method']} | {r['val_nll']:.3f} / {r['val_nll_worst_member']:.3f} | {town} | {r['town_collisions']} | {ood} |" + "".join(f" {r.get(f, '-')} |" for f in fams))
    lines.append("")
    lines.append("Rank correlation over runs (Spearman), per method with at least 3 runs:")
    lines.append("")
    lines.append(f"| method | runs | val {val} vs Town success | val {val} vs OOD success | Town success vs OOD success |")
    lines.append("|---|---:|---:|---:|---:|")
    for m in sorted({r["method"] for r in rows}):
        v = [r for r in rows if r["method"] == m and r["town_n"]]
        if len(v) < 3:
            continue
        nll = [-r["val_nll"] for r in v]  # higher = better fit
        ts = [r["town_success"] / r["town_n"] for r in v]
        os_ = [r["ood_success"] / r["ood_n"] if r["ood_n"] else float("nan") for r in v]
        fmt = lambda x: "-" if not np.isfinite(x) else f"{x:+.2f}"  # noqa: E731
        lines.append(f"| {m} | {len(v)} | {fmt(spearman(nll, ts))} | {fmt(spearman(nll, os_))} | {fmt(spearman(ts, os_))} |")
    lines.append("")
    lines.append(f"(val {val} is negated for the correlations: a positive value means a better fit goes with more success; - : not measured.)")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("spec", help="the study's JSON spec")
    ap.add_argument("--out", default=None, help="folder for study.md and study.csv; with --publish, also run.json and report/summary.json (a published run of kind 'study')")
    ap.add_argument("--publish", action="store_true", help="write the published layout into --out: run.json naming every run's checkpoint by sha256 and the raw tables, report/summary.json with the rows")
    ap.add_argument("--title", default="The selection study: Town validation NLL and Town closed loop on development seeds per training run", help="the published run's title")
    args = ap.parse_args()
    if args.publish and not args.out:
        raise SystemExit("ensemble_study.py: --publish needs --out FOLDER")
    spec = json.loads(Path(args.spec).read_text())
    rows = build(spec)
    text = markdown(rows)
    print(text)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "study.md").write_text(text + "\n")
        keys = sorted({k for r in rows for k in r}, key=lambda k: (k.startswith("ood_") and k not in ("ood_success", "ood_n"), k))
        with open(out / "study.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(rows)
        if args.publish:
            publish_study(out, spec, rows, args.spec, args.title)


def publish_study(out: Path, spec: dict, rows: list[dict], spec_path: str, title: str) -> None:
    """run.json (kind 'study') and report/summary.json for the folder ``out``: the
    tables are the study's CSV and, where they lie inside ``out``, the town folders'
    episodes.jsonl and steps.csv.gz (the per-episode and per-decision rows)."""
    from rip_core.bench import publish

    tables = {"study": "study.csv"}
    for i, f in enumerate(spec.get("town", [])):
        for name, file in (("episodes", "episodes.jsonl"), ("steps", "steps.csv.gz")):
            p = Path(f) / file
            try:
                rel = p.resolve().relative_to(out.resolve())
            except ValueError:
                continue  # a town folder outside the published one: not its table
            if p.is_file():
                tables[f"{name}{'' if i == 0 else i}"] = str(rel)
    seen: dict[str, dict] = {}
    for r in rows:
        seen.setdefault(r["label"], {"role": r["label"], "path": r["checkpoint"], "sha256": r["sha256"], "recipe": r["recipe"], "data_hash": r["data_hash"]})
    rec = publish.run_record(
        "study", command=publish.command_line(), checkpoints=list(seen.values()), title=title,
        seeds={"town": "the town folders' seed column (benchmarks/town_runs.py --first-seed); development seeds, apart from every reported seed"},
        trials=None, wall_s=None, cpu_s=None, spec=spec_path,
    )  # fmt: skip
    rec["tables"] = tables
    publish.write_run(out, rec)
    (out / "report").mkdir(parents=True, exist_ok=True)
    publish.write_json(out / "report" / "summary.json", {"rows": rows})


if __name__ == "__main__":
    main()
