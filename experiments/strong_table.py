"""The gradient attacks on the same episodes as clean: today's eval.py (strong pgd, critic, mad, adaptive,
adaptive-mad) beside the attacks of eval.py up to 004144c (the sweep's `strong` label), per model.

    python experiments/strong_table.py results/evaluations/strong_pgd/default_seed1.json \
        results/evaluations/strong_pgd/default_seeds23.json --out results/tables/strong_pgd

Each new file is an eval.py report whose attacks include `none`, over the same episode indices as the attacks, so
"vs clean" is the change of the mean return on the same episodes. The old rows come from
results/sweeps/paper/<script>__HalfCheetah-v5__default__seed<N>/eval_strong.json (pgd, mad, adaptive, 50
episodes), set against the first episodes of that job's eval_main.json clean row (the same indices, the same
eval.py). Recall is at the calibrated threshold (1% of clean calibration steps flagged).
"""
import argparse
import json
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
JOB = os.path.join(ROOT, "results", "sweeps", "paper", "{algo}__HalfCheetah-v5__default__seed{seed}")


def recall(row):
    d = row["detection"]
    return d["calibrated"]["recall"] if d and d["calibrated"] else None


def cells(rows, clean_returns, source):
    out = []
    for r in rows:
        if r["attack"] == "none":
            continue
        clean = float(np.mean(clean_returns[: len(r["returns"])]))
        out.append({"source": source, "attack": r["attack"], "episodes": len(r["returns"]), "mean": r["mean"],
                    "clean_same_episodes": clean, "vs_clean": (r["mean"] - clean) / clean, "recall": recall(r)})
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("new", nargs="+")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    models = []
    for path in args.new:
        if not os.path.isfile(path):
            sys.exit(f"strong_table.py: error: {path}: no such file")
        for entry in json.load(open(path))["checkpoints"]:
            rows = {r["attack"]: r for r in entry["results"]}
            if "none" not in rows:
                sys.exit(f"strong_table.py: error: {path}: {entry['path']} has no clean (none) row")
            model = {"path": entry["path"], "seed": entry["train_seed"],
                     "rows": cells(entry["results"], rows["none"]["returns"], "now")}
            job = JOB.format(algo=entry["algo"], seed=entry["train_seed"])
            if os.path.isfile(os.path.join(job, "eval_strong.json")):
                (old,) = json.load(open(os.path.join(job, "eval_strong.json")))["checkpoints"]
                (main_entry,) = json.load(open(os.path.join(job, "eval_main.json")))["checkpoints"]
                clean = next(r for r in main_entry["results"] if r["attack"] == "none")["returns"]
                model["rows"] += cells(old["results"], clean, "004144c")
            models.append(model)
    lines = ["| seed | eval.py | attack | episodes | return | clean, same episodes | vs clean | recall |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for m in models:
        for r in m["rows"]:
            rec = "-" if r["recall"] is None else f"{100 * r['recall']:.2f}%"
            lines.append(f"| {m['seed']} | {r['source']} | {r['attack']} | {r['episodes']} | {r['mean']:.1f} | "
                         f"{r['clean_same_episodes']:.1f} | {100 * r['vs_clean']:+.1f}% | {rec} |")
    summary = {}
    for m in models:
        for r in m["rows"]:
            summary.setdefault((r["source"], r["attack"]), []).append(r)
    lines += ["", "| eval.py | attack | seeds | vs clean, mean over seeds (range) | recall, mean over seeds |",
              "| --- | --- | --- | --- | --- |"]
    table = []
    for (source, attack), rows in summary.items():
        change = [r["vs_clean"] for r in rows]
        recalls = [r["recall"] for r in rows if r["recall"] is not None]
        table.append({"source": source, "attack": attack, "n": len(rows), "vs_clean": float(np.mean(change)),
                      "vs_clean_min": min(change), "vs_clean_max": max(change),
                      "recall": float(np.mean(recalls)) if recalls else None})
        rec = "-" if not recalls else f"{100 * np.mean(recalls):.2f}%"
        lines.append(f"| {source} | {attack} | {len(rows)} | {100 * np.mean(change):+.1f}% ({100 * min(change):+.1f}% "
                     f"to {100 * max(change):+.1f}%) | {rec} |")
    with open(f"{args.out}.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    with open(f"{args.out}.json", "w") as f:
        json.dump({"new": args.new, "models": models, "summary": table}, f, indent=1)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
