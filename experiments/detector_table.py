"""The detector tables of docs/detector.md: per model and attack, the return, the recall (or the share of steps
flagged where nothing attacked) at eval.py's calibrated threshold and at the threshold calibrated on noisy clean
steps (eval.py --calibration-noise), and the return with each repair (--correct) beside the return without it on
the same episodes; then one line per arm (the jobs of one script and flags), its seeds averaged: the project's goals
side by side for the paper's detector, the mixture and the mixture with each piece removed or added.

    python experiments/detector_table.py results/sweeps/paper/trident_ppo_lstm__HalfCheetah-v5__default__seed1 \\
        results/sweeps/detector/trident_mixture__HalfCheetah-v5__default__seed1 --out results/tables/detector

Reads each job folder's eval_main/noise/strong.json (the attacks), eval_noisecal.json (the noise-calibrated
threshold) and eval_project/predict.json (the repairs; the adaptive attack's in eval_project/predict_adaptive.json);
a missing file leaves its columns empty.
Episode k of every evaluation is the same episode (seed 1,000,000 + k), so a repair's first n episodes are
compared with the first n of the unrepaired evaluation of that attack.
"""
import json
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import List

import numpy as np
import tyro

from aggregate import pct  # experiments/ is the script's folder: on sys.path

ATTACK_LABELS = ("main", "noise", "strong")
REPAIRS = ("project", "predict")
NOISE_CALIBRATED = "noisecal"
ORDER = ("fgsm", "pgd", "random", "mad", "adaptive", "gaussian", "none")
GOAL_ATTACKS = ("fgsm", "pgd", "random", "mad")  # our goal: recall >= 90% for each


@dataclass
class Args:
    jobs: tyro.conf.Positional[List[str]]
    """job folders of the sweeps (each holding eval_<label>.json)"""
    out: str = "results/tables/detector"
    """write <out>.json and <out>.md"""


def fail(message):
    print(f"detector_table.py: error: {message}", file=sys.stderr)
    sys.exit(2)


def rows_of(folder, label):
    path = Path(folder) / f"eval_{label}.json"
    return json.loads(path.read_text())["checkpoints"][0]["results"] if path.exists() else []


def table(folder):
    job = json.loads((Path(folder) / "job.json").read_text()) if (Path(folder) / "job.json").exists() else {}
    plain = {r["attack"]: r for label in ATTACK_LABELS for r in rows_of(folder, label)}
    if not plain:
        fail(f"{folder}: no eval_main/noise/strong.json")
    noisy_rows = {x["attack"]: x for x in rows_of(folder, NOISE_CALIBRATED)}  # each file read once
    repaired = {fix: {x["attack"]: x for x in rows_of(folder, fix) + rows_of(folder, f"{fix}_adaptive")}
                for fix in REPAIRS}
    out = []
    for attack in [a for a in ORDER if a in plain]:
        r = plain[attack]
        cal = r["detection"]["calibrated"] if r["detection"] else None
        row = {"attack": attack, "episodes": r["episodes"], "mean": r["mean"], "std": r["std"],
               "recall": cal and cal["recall"], "flagged_not_attacked": cal and cal["false_positive_rate"],
               "recall_at_logit_0": r["detection"] and r["detection"]["recall"],
               "flagged_not_attacked_at_logit_0": r["detection"] and r["detection"]["false_positive_rate"]}
        noisy = noisy_rows.get(attack)
        if noisy and noisy["detection"]:
            cal = noisy["detection"]["calibrated"]
            row[NOISE_CALIBRATED] = {"episodes": noisy["episodes"], "threshold": cal["threshold"],
                                     "recall": cal["recall"], "flagged_not_attacked": cal["false_positive_rate"]}
        for repair in REPAIRS:
            fixed = repaired[repair].get(attack)
            if fixed:
                n = fixed["episodes"]
                row[repair] = {"episodes": n, "mean": fixed["mean"],
                               "unrepaired_mean": float(np.mean(r["returns"][:n])),  # the same n episodes
                               "repaired_step_rate": fixed["corrected_steps"] / sum(fixed["lengths"])}
        out.append(row)
    name = re.fullmatch(r"(.*)__seed(\d+)", Path(folder).name)  # a job not yet complete has no job.json
    arm, seed = (name[1], int(name[2])) if name else (Path(folder).name, None)
    return {"folder": str(folder), "arm": job.get("arm", arm), "seed": job.get("seed", seed), "rows": out}


def spread(values):
    """mean, std (None for one value) and count over the seeds that have a value; None where none has."""
    values = [v for v in values if v is not None]
    return None if not values else {"mean": float(np.mean(values)), "n": len(values),
                                    "std": float(np.std(values, ddof=1)) if len(values) > 1 else None}


def over_seeds(models):
    """One entry per arm, in the order the arms first appear: each goal's value averaged over the arm's seeds."""
    arms = {}
    for m in models:
        arms.setdefault(m["arm"], []).append(m)
    out = []
    for arm, members in arms.items():
        rows = [{r["attack"]: r for r in m["rows"]} for m in members]

        def over(attack, get):
            return spread(get(r[attack]) if attack in r else None for r in rows)

        out.append({
            "arm": arm, "seeds": [m["seed"] for m in members],
            "return": {a: over(a, lambda r: r["mean"]) for a in ("none", "fgsm")},
            "recall": {a: over(a, lambda r: r["recall"]) for a in GOAL_ATTACKS + ("adaptive",)},
            "flagged": {a: over(a, lambda r: r["flagged_not_attacked"]) for a in ("gaussian", "none")},
            "adaptive_return_vs_clean": spread(r["adaptive"]["mean"] / r["none"]["mean"] - 1 for r in rows
                                               if "adaptive" in r and "none" in r),
            NOISE_CALIBRATED: {a: over(a, lambda r: r.get(NOISE_CALIBRATED) and r[NOISE_CALIBRATED][
                "flagged_not_attacked" if a == "gaussian" else "recall"]) for a in GOAL_ATTACKS + ("gaussian",)},
            "repair_gain": {fix: {a: over(a, lambda r: r.get(fix) and r[fix]["mean"] - r[fix]["unrepaired_mean"])
                                  for a in ORDER} for fix in REPAIRS},  # on the same episodes
        })
    return out


def arm_title(arm):
    """trident_mixture__HalfCheetah-v5__attacks=fgsm -> trident_mixture, attacks=fgsm"""
    script, _, flags = (arm.split("__") + ["", ""])[:3]
    return script if flags in ("", "default") else f"{script}, {flags.replace('__', ', ')}"


def summary_markdown(arms):
    def cell(x, fmt, seeds, with_std=False):
        if x is None:
            return "-"
        text = fmt(x["mean"]) + (f" ± {x['std']:.0f}" if with_std and x["std"] is not None else "")
        return text + ("" if x["n"] == seeds else f" ({x['n']})")  # fewer seeds than the arm has: say how many

    number = lambda v: f"{v:.0f}"  # noqa: E731
    signed_pct = lambda v: f"{100 * v:+.1f}%"  # noqa: E731
    lines = ["| arm | seeds | clean return | FGSM return | recall: fgsm | pgd | random | mad | gaussian flagged | "
             "clean flagged | adaptive: recall, return vs clean | noisy threshold: fgsm | pgd | random | mad | "
             "gaussian flagged |", "|---" * 16 + "|"]
    for a in arms:
        n = len(a["seeds"])
        vs = cell(a["adaptive_return_vs_clean"], signed_pct, n)
        lines.append("| " + " | ".join(
            [arm_title(a["arm"]), ", ".join(map(str, a["seeds"]))]
            + [cell(a["return"][k], number, n, with_std=True) for k in ("none", "fgsm")]
            + [cell(a["recall"][k], pct, n) for k in GOAL_ATTACKS]
            + [cell(a["flagged"][k], pct, n) for k in ("gaussian", "none")]
            + [f"{cell(a['recall']['adaptive'], pct, n)}, {vs}"]
            + [cell(a[NOISE_CALIBRATED][k], pct, n) for k in GOAL_ATTACKS + ("gaussian",)]) + " |")
    lines += ["", "Each repair's return minus the return without it on the same episodes, over the seeds:", "",
              "| arm | repair | " + " | ".join(ORDER) + " |", "|---" * (2 + len(ORDER)) + "|"]
    for a in arms:
        for fix in REPAIRS:
            gains = [a["repair_gain"][fix][k] for k in ORDER]
            if any(gains):
                cells = [cell(g, lambda v: f"{v:+.0f}", len(a["seeds"]), with_std=True) for g in gains]
                lines.append(f"| {arm_title(a['arm'])} | {fix} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def markdown(models):
    lines = ["| model | attack | episodes | return | recall | flagged, not attacked | at P 0.5: recall, flagged | "
             "noise-calibrated: recall, flagged (episodes) | "
             "project: return (same episodes unrepaired), repaired steps | predict: the same |", "|---" * 10 + "|"]
    for m in models:
        name = arm_title(m["arm"]) + ("" if m["seed"] is None else f" seed {m['seed']}")
        for r in m["rows"]:
            cells = []
            for repair in REPAIRS:
                x = r.get(repair)
                cells.append("-" if not x else f"{x['mean']:.0f} ({x['unrepaired_mean']:.0f}), "
                             f"{pct(x['repaired_step_rate'])}")
            noisy = r.get(NOISE_CALIBRATED)
            noisy = "-" if not noisy else (f"{pct(noisy['recall'])}, {pct(noisy['flagged_not_attacked'])} "
                                           f"({noisy['episodes']})")
            lines.append(f"| {name} | {r['attack']} | {r['episodes']} | {r['mean']:.2f} ± {r['std']:.2f} | "
                         f"{pct(r['recall'])} | {pct(r['flagged_not_attacked'])} | {pct(r['recall_at_logit_0'])}, "
                         f"{pct(r['flagged_not_attacked_at_logit_0'])} | {noisy} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines) + "\n"


def main(args):
    models = [table(folder) for folder in args.jobs]
    arms = over_seeds(models)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(f"{args.out}.json").write_text(json.dumps({"jobs": args.jobs, "models": models, "arms": arms}, indent=1))
    text = (f"## Per arm, over its seeds (at the calibrated threshold unless named)\n\n{summary_markdown(arms)}\n"
            f"## Per model\n\n{markdown(models)}")
    Path(f"{args.out}.md").write_text(text)
    print(text)
    print(f"wrote {args.out}.json, {args.out}.md")
    return {"models": models, "arms": arms}


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from sweep import parse_args

    main(parse_args(cls=Args, tool="detector_table.py"))
