"""The study behind the PPO defaults of trident_ppo_lstm.py (defaults chosen by measurement).

    python experiments/tune_defaults.py --round 1            # train + score each variant (sweep 'tuning')
    python experiments/tune_defaults.py --round 1 --report   # results/sweeps/tuning/rounds/round1.json and its plot
    python experiments/tune_defaults.py --round 0 --report   # all rounds: results/sweeps/tuning/rounds/trials.*

A small explicit grid, one knob changed at a time from the defaults, on training seeds the reported tables do not
use, each trial scored by eval.py on held-out episode seeds (3,000,000 + k; the reported tables use 1,000,000 + k):
30 clean and 30 FGSM episodes (eps 0.15, p 0.3). A failed episode is one with a return under 3,500 (the project's
floor; in HalfCheetah they are the cheetah flipping onto its back or stalling, see experiments/failed_episodes.py).
"""
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import sweep  # noqa: E402

SCORE_EVAL = "study=--attack none fgsm --episodes 30 --seed 3000000 --calibration-episodes 5"
FAILED_BELOW = 3500.0
ROUNDS = {  # round: (training seeds, variants; each variant is a --grid of the sweep, [] = the defaults)
    1: ([101], [["total-timesteps=2000000"], [], ["log-std-init=-2"], ["update-epochs=10"], ["gamma=0.995"],
                ["num-steps=512"],
                ["clip-coef=0.1"]]),
    2: ([102, 103], [["total-timesteps=2000000", "update-epochs=10"], ["total-timesteps=2000000"]]),  # 1's two best
}


@dataclass
class Args:
    round: int = 1
    """which round of ROUNDS to run or report (0 with --report: every round)"""
    report: bool = False
    """write the round's table (JSON) and plot instead of running it"""
    workers: int = 2
    """jobs at once"""


def jobs_of(round_):
    seeds, variants = ROUNDS[round_]
    jobs = []
    for grid in variants:
        jobs += sweep.expand(sweep.Args(name="tuning", seeds=seeds, grid=grid, evals=[SCORE_EVAL], threads=1))
    return sorted(jobs, key=lambda job: job["seed"])  # seed by seed, the variants interleaved


def score(job):
    report = json.loads((Path(job["folder"]) / "eval_study.json").read_text())["checkpoints"][0]
    rows = {r["attack"]: r for r in report["results"]}
    returns = rows["none"]["returns"] + rows["fgsm"]["returns"]
    return {
        "variant": sweep.slug(job["flags"]), "seed": job["seed"], "clean": rows["none"]["mean"],
        "fgsm": rows["fgsm"]["mean"], "worst": min(returns), "failed": int(sum(r < FAILED_BELOW for r in returns)),
        "episodes": len(returns), "detection_fgsm": rows["fgsm"]["detection"]["accuracy"],
        "fpr_clean": rows["none"]["detection"]["false_positive_rate"],
        "train_seconds": json.loads((Path(job["folder"]) / "train.json").read_text())["seconds"],
    }


def report(round_):
    todo = jobs_of(round_) if round_ else [job for r in sorted(ROUNDS) for job in jobs_of(r)]
    rows = [score(job) for job in todo if (Path(job["folder"]) / "job.json").exists()]
    stem = f"round{round_}" if round_ else "trials"
    out = Path("results/sweeps/tuning/rounds")
    out.mkdir(parents=True, exist_ok=True)
    with open(out / f"{stem}.json", "w") as f:
        json.dump({"score_eval": SCORE_EVAL, "failed_below": FAILED_BELOW, "trials": rows}, f, indent=1)
    print(f"| variant | seed | clean | FGSM | worst | failed | det. FGSM | FPR clean | train s |\n|{'---|' * 9}")
    for r in rows:
        print(f"| {r['variant']} | {r['seed']} | {r['clean']:.0f} | {r['fgsm']:.0f} | {r['worst']:.0f} | "
              f"{r['failed']}/{r['episodes']} | {100 * r['detection_fgsm']:.2f}% | {100 * r['fpr_clean']:.2f}% | "
              f"{r['train_seconds']:.0f} |")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted({r["variant"] for r in rows}, key=lambda v: (v != "default", v))
    fig, ax = plt.subplots(figsize=(10, 4.5))
    for i, name in enumerate(names):
        mine = [r for r in rows if r["variant"] == name]
        ax.scatter([i - 0.1] * len(mine), [r["clean"] for r in mine], color="tab:blue",
                   label="clean mean" if i == 0 else None)
        ax.scatter([i + 0.1] * len(mine), [r["fgsm"] for r in mine], color="tab:red",
                   label="FGSM mean" if i == 0 else None)
        ax.scatter([i] * len(mine), [r["worst"] for r in mine], marker="v", color="grey",
                   label="worst episode" if i == 0 else None)
    ax.axhline(5500, color="tab:blue", ls=":", lw=0.8)
    ax.axhline(5000, color="tab:red", ls=":", lw=0.8)
    ax.axhline(3500, color="grey", ls=":", lw=0.8)
    short = [n.replace("total-timesteps=2000000", "2M steps").replace("_", " + ") for n in names]
    ax.set_xticks(range(len(names)), short, rotation=20, fontsize=8)
    ax.set_ylabel("return (30 + 30 held-out episodes)")
    which = f"round {round_}" if round_ else "rounds " + ", ".join(map(str, ROUNDS))
    ax.set_title(f"Tuning {which} (dotted: the goals, clean 5500, FGSM 5000, worst episode 3500)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / f"{stem}.png", dpi=110)
    print(f"wrote {out / f'{stem}.json'} and {out / f'{stem}.png'}")


def main(args):
    if args.round not in ROUNDS and not (args.report and args.round == 0):
        print(f"tune_defaults.py: error: --round must be one of {sorted(ROUNDS)}, got {args.round}", file=sys.stderr)
        return 2
    if args.report:
        return report(args.round)
    reports = sweep.launch(sweep.Args(name="tuning", workers=args.workers), jobs_of(args.round))
    return 1 if any(r["status"] == "failed" for r in reports) else 0


if __name__ == "__main__":
    sys.exit(main(sweep.parse_args(cls=Args, tool="tune_defaults.py")))
