"""The detector table of docs/detector.md: per model and attack, the return, the recall (or the share of steps
flagged where nothing attacked) at eval.py's calibrated threshold and at the threshold calibrated on noisy clean
steps (eval.py --calibration-noise), and the return with each repair (--correct) beside the return without it on
the same episodes.

    python experiments/detector_table.py results/sweeps/paper/trident_ppo_lstm__HalfCheetah-v5__default__seed1 \\
        results/sweeps/detector/trident_mixture__HalfCheetah-v5__default__seed1 --out results/tables/detector

Reads each job folder's eval_main/noise/strong.json (the attacks), eval_noisecal.json (the noise-calibrated
threshold) and eval_project/predict.json (the repairs); a missing file leaves its columns empty.
Episode k of every evaluation is the same episode (seed 1,000,000 + k), so a repair's first n episodes are
compared with the first n of the unrepaired evaluation of that attack.
"""
import json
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
    out = []
    for attack in [a for a in ORDER if a in plain]:
        r = plain[attack]
        cal = r["detection"]["calibrated"] if r["detection"] else None
        row = {"attack": attack, "episodes": r["episodes"], "mean": r["mean"], "std": r["std"],
               "recall": cal and cal["recall"], "flagged_not_attacked": cal and cal["false_positive_rate"],
               "recall_at_logit_0": r["detection"] and r["detection"]["recall"],
               "flagged_not_attacked_at_logit_0": r["detection"] and r["detection"]["false_positive_rate"]}
        noisy = next((x for x in rows_of(folder, NOISE_CALIBRATED) if x["attack"] == attack), None)
        if noisy and noisy["detection"]:
            cal = noisy["detection"]["calibrated"]
            row[NOISE_CALIBRATED] = {"episodes": noisy["episodes"], "threshold": cal["threshold"],
                                     "recall": cal["recall"], "flagged_not_attacked": cal["false_positive_rate"]}
        for repair in REPAIRS:
            fixed = next((x for x in rows_of(folder, repair) if x["attack"] == attack), None)
            if fixed:
                n = fixed["episodes"]
                row[repair] = {"episodes": n, "mean": fixed["mean"],
                               "unrepaired_mean": float(np.mean(r["returns"][:n])),  # the same n episodes
                               "repaired_step_rate": fixed["corrected_steps"] / sum(fixed["lengths"])}
        out.append(row)
    return {"folder": str(folder), "arm": job.get("arm", Path(folder).name), "seed": job.get("seed"), "rows": out}


def markdown(models):
    lines = ["| model | attack | episodes | return | recall | flagged, not attacked | at P 0.5: recall, flagged | "
             "noise-calibrated: recall, flagged (episodes) | "
             "project: return (same episodes unrepaired), repaired steps | predict: the same |", "|---" * 10 + "|"]
    for m in models:
        name = m["arm"].split("__")[0] + ("" if m["seed"] is None else f" seed {m['seed']}")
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
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(f"{args.out}.json").write_text(json.dumps({"jobs": args.jobs, "models": models}, indent=1))
    Path(f"{args.out}.md").write_text(markdown(models))
    print(markdown(models))
    print(f"wrote {args.out}.json, {args.out}.md")
    return {"models": models}


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from sweep import parse_args

    main(parse_args(cls=Args, tool="detector_table.py"))
