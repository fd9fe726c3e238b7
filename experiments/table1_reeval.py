"""Table 1 evaluated again with today's eval.py (blocks of lanes), set beside the numbers the batch-of-one eval.py
gave the same models (results/sweeps/paper/<job>/eval_main.json).

    python experiments/table1_reeval.py results/evaluations/table1_blocks/trident.json \
        results/evaluations/table1_blocks/sb3.json --out results/tables/table1_reeval

Each model is matched to its old evaluation by script and training seed. Per model and attack: the old and new
mean ± std over the same 200 episode indices, the difference, and whether the new mean lies inside the old
episodes' spread (old mean ± old std) and within two standard errors of the old mean (the two evaluations run
the same episodes, so they differ only by float rounding along 1,000-step trajectories). Per arm: the mean over
seeds, old and new, and whether the new one lies between the old runs' lowest and highest mean.
"""
import argparse
import json
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OLD = os.path.join(ROOT, "results", "sweeps", "paper", "{algo}__HalfCheetah-v5__default__seed{seed}", "eval_main.json")


def rows_of(path):
    report = json.load(open(path))
    for entry in report["checkpoints"]:
        yield entry, {r["attack"]: r for r in entry["results"]}, report.get("eval_py")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("new", nargs="+", help="eval.py JSON files of the Table 1 models")
    parser.add_argument("--out", required=True, help="writes OUT.md and OUT.json")
    args = parser.parse_args()
    models, arms = [], {}
    for path in args.new:
        if not os.path.isfile(path):
            sys.exit(f"table1_reeval.py: error: {path}: no such file")
        for entry, new, version in rows_of(path):
            old_path = OLD.format(algo=entry["algo"], seed=entry["train_seed"])
            if not os.path.isfile(old_path):
                sys.exit(f"table1_reeval.py: error: no old evaluation {old_path} for {entry['path']}")
            (_, old, _), = list(rows_of(old_path))
            for attack in ("fgsm", "none"):
                o, n = old[attack], new[attack]
                if o["episodes"] != n["episodes"] or o["seed"] != n["seed"]:
                    sys.exit(f"table1_reeval.py: error: {entry['path']} {attack}: not the same episodes")
                sem = o["std"] / np.sqrt(o["episodes"])
                detection = lambda r: r["detection"]["accuracy"] if r["detection"] else None  # noqa: E731
                models.append({"algo": entry["algo"], "seed": entry["train_seed"], "attack": attack,
                               "old_mean": o["mean"], "old_std": o["std"], "new_mean": n["mean"], "new_std": n["std"],
                               "difference": n["mean"] - o["mean"], "old_sem": float(sem),
                               "inside_old_spread": bool(abs(n["mean"] - o["mean"]) <= o["std"]),
                               "within_two_sem": bool(abs(n["mean"] - o["mean"]) <= 2 * sem),
                               "old_detection": detection(o), "new_detection": detection(n),
                               "eval_py": version, "block_size": n.get("block_size")})
                arms.setdefault((entry["algo"], attack), []).append(models[-1])
    summary = []
    for (algo, attack), rows in sorted(arms.items()):
        old_means, new_means = [r["old_mean"] for r in rows], [r["new_mean"] for r in rows]
        summary.append({"algo": algo, "attack": attack, "seeds": [r["seed"] for r in rows],
                        "old_mean": float(np.mean(old_means)), "old_std": float(np.std(old_means, ddof=1)),
                        "new_mean": float(np.mean(new_means)), "new_std": float(np.std(new_means, ddof=1)),
                        "inside_old_runs": bool(min(old_means) <= np.mean(new_means) <= max(old_means))})
    lines = ["| model | attack | old mean ± std | new mean ± std | new − old | inside old spread | within 2 SE |"
             " old / new detection |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    pct = lambda x: "-" if x is None else f"{100 * x:.2f}%"  # noqa: E731
    for r in models:
        lines.append(f"| {r['algo']} seed {r['seed']} | {r['attack']} | {r['old_mean']:.1f} ± {r['old_std']:.1f} | "
                     f"{r['new_mean']:.1f} ± {r['new_std']:.1f} | {r['difference']:+.1f} | "
                     f"{'yes' if r['inside_old_spread'] else 'no'} | {'yes' if r['within_two_sem'] else 'no'} | "
                     f"{pct(r['old_detection'])} / {pct(r['new_detection'])} |")
    lines += ["", "| arm | attack | seeds | old mean ± std over runs | new mean ± std over runs "
              "| new inside the old runs |", "| --- | --- | --- | --- | --- | --- |"]
    for s in summary:
        lines.append(f"| {s['algo']} | {s['attack']} | {', '.join(map(str, s['seeds']))} | {s['old_mean']:.1f} ± "
                     f"{s['old_std']:.1f} | {s['new_mean']:.1f} ± {s['new_std']:.1f} | "
                     f"{'yes' if s['inside_old_runs'] else 'no'} |")
    tests = []  # Welch's t-test on the new run means, TRIDENT against SB3, per attack
    for attack in ("fgsm", "none"):
        groups = [[r["new_mean"] for r in arms.get((algo, attack), [])]
                  for algo in ("trident_ppo_lstm", "sb3_baseline")]
        if all(len(g) >= 2 for g in groups):
            from scipy import stats

            result = stats.ttest_ind(*groups, equal_var=False)
            tests.append({"attack": attack, "t": float(result.statistic), "p": float(result.pvalue),
                          "ratio": float(np.mean(groups[0]) / np.mean(groups[1]))})
            lines.append(f"\nWelch, TRIDENT against SB3 PPO, {attack}: t {result.statistic:.2f}, "
                         f"p {result.pvalue:.3f}; TRIDENT's mean is {tests[-1]['ratio']:.2f}x SB3's")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(f"{args.out}.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    with open(f"{args.out}.json", "w") as f:
        json.dump({"new": args.new, "models": models, "summary": summary, "welch": tests}, f, indent=1)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
