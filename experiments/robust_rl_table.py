"""The robust-RL table. even_main: results/tables/robust_rl.{md,json,png} from results/robust_rl/even/<victim>.json,
every row under the one even grid (each column's strongest adversary, mean ± standard error, the convergence rule's
marks, the blind worst case and the one with the detector-aware attack, the median agent per model). main: the
earlier reduced grid's table, results/tables/robust_rl_reduced.{md,json,png}, from results/robust_rl/<victim>.json
(with <victim>_more*.json: adversaries evaluated later on the same episodes, and <victim>_paper.json: the paper's raw
eps 0.15 at p 0.3), which the study's rows keep.

    python experiments/robust_rl.py table              # the table
    python experiments/robust_rl.py table --grid reduced
"""
import glob
import json
import os
import re
import textwrap

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "results", "robust_rl")
TABLE = os.path.join(ROOT, "results", "tables", "robust_rl_reduced")
MODELS = {  # model -> the victims' checkpoint names, seeds 1-3
    "SB3 PPO (clean)": [f"sb3_baseline_seed{s}_1M" for s in (1, 2, 3)],
    "TRIDENT (default)": [f"trident_ppo_lstm_seed{s}_2M" for s in (1, 2, 3)],
    "TRIDENT without detector (nodetect)": [f"nodetect_ablation_seed{s}_1M" for s in (1, 2, 3)],
    "TRIDENT mixture": [f"trident_mixture_seed{s}_2M" for s in (1, 2, 3)],
    "TRIDENT without LSTM (ff_ablation)": ["ff_ablation_seed1_2M",  # the paper sweep's; 2-3: the same defaults
                                           "ff_ablation_seed2_2M", "ff_ablation_seed3_2M"],
    "TRIDENT vs a learned adversary (trident_atla at fc153b9)": [f"trident_atla_seed{s}_3M" for s in (1, 2, 3)],
}
RECURRENCE = [("TRIDENT (default)", "TRIDENT without LSTM (ff_ablation)"),  # the paper's Table 2 question, here
              ("TRIDENT without detector (nodetect)", "TRIDENT without LSTM (ff_ablation)")]  # an LSTM, no detector
COMPARISONS = [("TRIDENT (default)", "SB3 PPO (clean)"),  # does training under FGSM lift the worst case?
               ("TRIDENT mixture", "TRIDENT (default)"),  # and training under the mixture of attacks?
               ("TRIDENT vs a learned adversary (trident_atla at fc153b9)", "TRIDENT (default)"),  # a learned one?
               ("TRIDENT vs a learned adversary (trident_atla at fc153b9)", "TRIDENT mixture")]
STUDY = [  # trident_atla on seed 1, one choice changed at a time: (what changed, victim, the training flags)
    ("nothing (the defaults)", "trident_atla_seed1_3M", ""),
    ("without the learned adversary", "trident_atla_noadv_seed1_2M",
     "--adv-share 0 --adversary-iterations 0 --total-timesteps 2000000"),
    ("without the gradient attacks", "trident_atla_nogradient_seed1_3M", "--p-attack 0"),
    ("eps in raw units", "trident_atla_raw_seed1_3M", "--attack-space raw"),
]
GRADIENT = ("random", "critic", "pgd", "mad")
EVEN = os.path.join(ROOT, "results", "robust_rl", "even")  # experiments/robust_rl.py --grid even writes here
EVEN_TABLE = os.path.join(ROOT, "results", "tables", "robust_rl")
RELEASED = {  # the robust-RL line's released agents (../shared/reference/released_models/): model -> file name
    "vanilla PPO (MLP)": "model-ppo-halfcheetah",
    "SA-PPO, convex (MLP)": "model-sappo-convex-halfcheetah",
    "ATLA-PPO (MLP)": "model-atla-ppo-halfcheetah",
    "vanilla PPO (LSTM)": "model-lstm-ppo-halfcheetah",
    "ATLA-PPO (LSTM)": "model-lstm-atla-ppo-halfcheetah",
    "ATLA-PPO (LSTM) + SA regularizer": "model-atla-lstm-sappo-halfcheetah",
    "WocaR-PPO": "wocar-ppo-halfcheetah",
    "WocaR-PPO (first upload)": "wocar-ppo-halfcheetah-first-release",
}
EVEN_MODELS = {**MODELS,  # and the rows measured under the even grid only: trident_atla by ATLA's whole recipe
               "TRIDENT by ATLA's recipe (trident_atla, 10M steps)": [f"trident_atla_seed{s}_10M" for s in (1, 2, 3)],
               "TRIDENT by ATLA's recipe, 4 co-trained adversaries (--adv-population 4, 10M)": [  # one seed
                   "trident_atla_pop4_seed1_10M"],
               "TRIDENT by ATLA's recipe, then 1M steps with --adv-lag 25 (11M)": [
                   f"trident_atla_lag25_seed{s}_11M" for s in (1, 2, 3)],
               "TRIDENT by ATLA's recipe, then 2M steps with --adv-lag 25 (12M)": [
                   f"trident_atla_lag25_seed{s}_12M" for s in (1, 2, 3)],
               # the recipe's study, seed 1: one part of it left out
               "the SA regularizer without the co-trained adversary "
               "(trident_atla --adv-share 0 --adversary-iterations 0, 5M)": ["trident_atla_sa_only_seed1_5M"]}
# the convergence rule: an adversary whose victim's return still falls by more than FALL_SHARE of the natural return
# over its last 10% of steps trains on (experiments/robust_rl.py), and is marked in the table if it still falls
FALL_SHARE = 0.05
# why a victim's row is not there yet: no file in results/checkpoints, or its grid not finished
NOT_RUN = {
    "grid": "not run yet: the victim is committed, its grid not finished; a grid has cost 35-182 core-minutes of "
            "this machine (adversaries of 6-38 min each on one core, RS 1-2), then 2-20 minutes of evaluation",
    "no checkpoint": "no checkpoint to attack yet: the victim is to be trained (and committed, stripped)",
}
REASON = {v: "no checkpoint" for victims in [*MODELS.values(), [v for _, v, _ in STUDY]] for v in victims
          if not os.path.isfile(os.path.join(ROOT, "results", "checkpoints", f"{v}.pt"))}
COLUMNS = ["random", "critic", "pgd", "mad", "rs", "sa-rl", "pa-ad", "sa-rl detector-aware"]
PUBLISHED = [  # HalfCheetah-v2 on MuJoCo 1.5, eps 0.15: ../shared/reference/robust_rl_protocol.md's sources
    ("vanilla PPO", 7116.7, -660.5, "ATLA_robust_RL README"),
    ("SA-PPO", 3631.5, 3027.9, "ATLA_robust_RL README"),
    ("ATLA-PPO (LSTM) + SA regularizer", 6156.5, 5058.2, "ATLA_robust_RL README (suite without PA-AD)"),
    ("PA-ATLA-PPO", 6289, 3840, "paad_adv_rl README (learned evasion attack)"),
    ("WocaR-PPO", 6032, 4269, "WocaR-RL README (learned evasion attack)"),
]


def column(row):
    """The table column of an eval row: its attack, or its adversary's kind (detector-aware when kappa > 0)."""
    if row["attack"] != "adversary":
        return row["attack"]
    kind = row["adversary"]["kind"]
    return f"{kind} detector-aware" if (row["adversary"]["kappa"] or 0) > 0 else kind


def legend(victims):
    """What each "not run (...)" among these victims' rows means, once per reason that occurs."""
    reasons = {REASON.get(v, "grid") for v in victims}
    return "".join(f"not run ({r}): {text}. " for r, text in NOT_RUN.items() if r in reasons)


def recall(row):
    """An eval row's detector recall at the calibrated threshold, or None (no detector, or no calibration)."""
    return ((row["detection"] or {}).get("calibrated") or {}).get("recall")


def model_row(name):
    path = os.path.join(OUT, f"{name}.json")
    if not os.path.isfile(path):
        return None
    (entry,) = json.load(open(path))["checkpoints"]
    # adversaries evaluated later, on the same episodes
    for more in sorted(glob.glob(os.path.join(OUT, f"{name}_more*.json"))):
        (extra,) = json.load(open(more))["checkpoints"]
        entry["results"] += [r for r in extra["results"] if r["attack"] == "adversary"]
    natural = next(r for r in entry["results"] if r["attack"] == "none")
    cells = {}  # column -> the strongest row of that column (lowest mean return)
    for r in entry["results"]:
        col = column(r)
        if col != "none" and (col not in cells or r["mean"] < cells[col]["mean"]):
            cells[col] = r
    learned = sum(r["attack"] == "adversary" for r in entry["results"])
    attacks = {col: {"mean": r["mean"], "std": r["std"], "recall": recall(r),
                     "adversary": r["adversary"] and os.path.basename(r["adversary"]["path"]),
                     "configs": sum(column(x) == col for x in entry["results"])} for col, r in cells.items()}
    worst = min(attacks, key=lambda c: attacks[c]["mean"])
    row = {"victim": name, "path": entry["path"], "natural": natural["mean"], "natural_std": natural["std"],
           "natural_lowest_episode": natural["worst"],
           "episodes": natural["episodes"], "attacks": attacks, "learned_adversaries": learned,
           "worst_case": attacks[worst]["mean"],
           "worst_attack": worst, "calibrated_threshold": entry["calibrated_threshold"], "paper_setting": None,
           "minutes": cost(name)}
    paper = os.path.join(OUT, f"{name}_paper.json")
    if os.path.isfile(paper):
        (p,) = json.load(open(paper))["checkpoints"]
        row["paper_setting"] = {r["attack"]: {"mean": r["mean"], "recall": recall(r)} for r in p["results"]}
    return row


def cost(name):
    """Minutes here: each adversary's training (its .log: the seconds of every run segment, a resumed one too) and
    the protocol's evaluation (the episodes' seconds in <victim>.log and <victim>_more.log)."""
    adversaries = {}
    for log in sorted(glob.glob(os.path.join(OUT, "adversaries", f"{name}__*.log"))):
        config, seconds, total = log[:-4].split("__")[-1], None, 0.0
        for line in open(log):
            found = re.search(r"seconds ([0-9.]+)", line)
            seconds = float(found.group(1)) if found else seconds
            if line.startswith("adversary saved") and seconds is not None:
                total, seconds = total + seconds, None
        if total:
            adversaries[config] = total / 60
    logs = [os.path.join(OUT, f"{name}.log"), *sorted(glob.glob(os.path.join(OUT, f"{name}_more*.log")))]
    evaluation = sum(float(x) for log in logs if os.path.isfile(log)
                     for x in re.findall(r"episodes in ([0-9.]+) s", open(log).read()))
    return {"adversaries": adversaries, "evaluation": evaluation / 60}


def welch(models, a, b):
    """Welch's t-test on the per-seed worst cases of models a and b, or None with fewer than 2 seeds of either."""
    from scipy import stats

    x, y = ([r["worst_case"] for r in models[m] if r is not None] for m in (a, b))
    if len(x) < 2 or len(y) < 2:
        return {"models": [a, b], "worst_cases": [x, y], "p": None, "t": None}
    t, p = stats.ttest_ind(x, y, equal_var=False)
    return {"models": [a, b], "worst_cases": [x, y], "t": float(t), "p": float(p)}


def welch_line(test):
    (a, b), (x, y) = test["models"], test["worst_cases"]
    return (f"- {a} {[round(v) for v in x]} against {b} {[round(v) for v in y]}: "
            + (f"t = {test['t']:.2f}, p = {test['p']:.3f}." if test["p"] is not None else
               "the test needs at least 2 seeds of each."))


def fmt(x, pct=False):
    if x is None:
        return "not run"
    return f"{100 * x:.1f}%" if pct else f"{x:.0f}"


def blind_worst_case(row):
    """The lowest mean return over a row's attacks, the detector-aware one left out: comparable across every row."""
    return min(a["mean"] for name, a in row["attacks"].items() if name != "sa-rl detector-aware")


def figure(table_json, png, grid="the reduced grid"):
    """Each model's natural return and blind worst case, each seed a point and the median a bar, drawn from the
    table's JSON."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(table_json) as f:
        models = {m: [r for r in rows if r is not None] for m, rows in json.load(f)["models"].items()}
    models = {m: rows for m, rows in models.items() if rows}  # the measured ones
    # one line per model, top to bottom in the table's order: the long names stay legible
    fig, ax = plt.subplots(figsize=(10, 1.2 + 0.42 * max(len(models), 4)))
    for i, (model, rows) in enumerate(models.items()):
        for j, (values, color, label) in enumerate(((
                [r["natural"] for r in rows], "tab:green", "natural"),
                ([blind_worst_case(r) for r in rows], "tab:red", "blind worst case"))):
            y = i + (j - 0.5) * 0.36
            if values:
                ax.barh(y, float(np.median(values)), height=0.34, color=color, alpha=0.35,
                        label=label if i == 0 else None)
                ax.scatter(values, [y] * len(values), color=color, s=14, zorder=3)
    ax.set_yticks(range(len(models)))
    ax.set_yticklabels([textwrap.fill(m.replace(", released (v2-trained), measured here", " (released)"), 48,
                                      break_on_hyphens=False)
                        for m in models], fontsize=7)  # a long name wrapped, not cut at the figure's edge
    ax.set_ylim(max(len(models), 4) - 0.4, -0.6)  # the first model on top
    ax.axvline(0, color="black", lw=0.5)
    ax.set_xlabel("return, 50 episodes (median bar, seeds as points)", fontsize=8)
    ax.set_title(f"HalfCheetah-v5, the robust-RL protocol (eps 0.15 normalized, every step), {grid}", fontsize=9)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))  # outside: no bar hidden
    fig.tight_layout()
    fig.savefig(png, dpi=110)


def still_falling(curve, natural):
    """(whether, by how much): the mean victim return of the episodes that ended in the adversary's last 10% of steps,
    against those of the 10% before, fell by more than FALL_SHARE of the natural return."""
    points = [(s, r) for s, r in zip(curve["step"], curve["victim_return"]) if r is not None]
    if not points:
        return False, 0.0
    end = points[-1][0]
    last = [r for s, r in points if s > 0.9 * end]
    before = [r for s, r in points if 0.8 * end < s <= 0.9 * end]
    if not last or not before:
        return False, 0.0
    drop = sum(before) / len(before) - sum(last) / len(last)
    return drop > FALL_SHARE * abs(natural), drop


def even_row(name, folder=None):
    """One victim under the even grid, from <folder>/<name>.json: each column's strongest row (mean and its standard
    error over the episodes, the adversary, its steps, whether it still falls), the blind worst case (the detector-aware
    column left out) and the worst case with it, and which learned adversaries still fall at the end of training."""
    folder = folder or EVEN
    path = os.path.join(folder, f"{name}.json")
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        (entry,) = json.load(f)["checkpoints"]
    natural = next(r for r in entry["results"] if r["attack"] == "none")
    natural_file = os.path.join(folder, "natural", f"{name}.json")  # the 10 episodes the convergence rule used
    rule_natural = (json.load(open(natural_file))["checkpoints"][0]["results"][0]["mean"]
                    if os.path.isfile(natural_file) else natural["mean"])
    cells, falling, blind_count = {}, [], 0
    for r in entry["results"]:
        col, config, steps, falls = column(r), None, None, False
        if col == "none":
            continue
        if r["attack"] == "adversary":
            config = os.path.basename(r["adversary"]["path"])[:-3].split("__")[-1]
            steps, blind_count = r["adversary"]["global_step"], blind_count + (not col.endswith("detector-aware"))
            if r["adversary"]["kind"] != "rs":
                adversary = os.path.join(folder, "adversaries", f"{name}__{config}.pt")
                if not os.path.isfile(adversary):
                    raise SystemExit(f"robust_rl_table.py: error: {path} names {config}, but {adversary} is missing")
                checkpoint = torch.load(adversary, weights_only=True)
                falls = still_falling(checkpoint["curve"], rule_natural)[0]
                falling += [config] if falls else []
        cell = {"mean": r["mean"], "se": standard_error(r), "adversary": config, "steps": steps,
                "still_falling": falls, "recall": recall(r)}
        cells.setdefault(col, []).append(cell)
    attacks = {col: {**min(found, key=lambda c: c["mean"]), "configs": len(found)} for col, found in cells.items()}
    blind = min((c for c in attacks if c != "sa-rl detector-aware"), key=lambda c: attacks[c]["mean"])
    worst = min(attacks, key=lambda c: attacks[c]["mean"])
    return {"victim": name, "path": entry["path"], "natural": natural["mean"],
            "natural_se": standard_error(natural), "natural_lowest_episode": natural["worst"],
            "episodes": natural["episodes"], "attacks": attacks, "blind_adversaries": blind_count,
            "learned_adversaries": sum(c["configs"] for col, c in attacks.items() if col in ("rs", "sa-rl", "pa-ad",
                                                                                           "sa-rl detector-aware")),
            "still_falling": falling, "blind_worst_case": attacks[blind]["mean"], "blind_worst_attack": blind,
            "worst_case": attacks[worst]["mean"], "worst_attack": worst,
            "calibrated_threshold": entry["calibrated_threshold"], "minutes": even_cost(name, folder)}


def training_seconds(log):
    """One group log's training seconds, over its run segments (one per adversary.py process): a segment's closing
    line ("... steps in X s: SPS"), or, for one a stop cut before it closed, its last checkpoint line ("... in X s so
    far"; the steps it ran past that checkpoint, which the resumed run redoes, are not counted), and any line written
    for a cut segment after the fact ("cut by a stop after X s", from that segment's tensorboard event times)."""
    total = pending = 0.0
    for line in log.splitlines():
        if closing := re.search(r"steps in ([0-9.]+) s: SPS", line):
            total, pending = total + float(closing[1]), 0.0
        elif so_far := re.search(r"steps in ([0-9.]+) s so far", line):
            pending = float(so_far[1])
        elif line.startswith("segment from step"):  # a new process: the one before it closed or was cut
            total, pending = total + pending, 0.0
        elif recovered := re.search(r"cut by a stop after ([0-9.]+) s", line):
            total += float(recovered[1])
    return total + pending


def even_cost(name, folder):
    """Minutes here: the adversaries' training (each group's log, training_seconds) and the evaluation."""
    training = sum(training_seconds(open(log).read())
                   for log in glob.glob(os.path.join(folder, "adversaries", f"{name}__*.log")))
    log = os.path.join(folder, f"{name}.log")
    evaluation = sum(float(x) for x in re.findall(r"episodes in ([0-9.]+) s", open(log).read())) if os.path.isfile(
        log) else 0.0
    return {"adversaries": training / 60, "evaluation": evaluation / 60}


def standard_error(r):
    """The standard error of an eval row's mean: eval.py's std is the episodes' population one (numpy's), so
    std / sqrt(n - 1), the sample standard deviation over sqrt(n)."""
    return r["std"] / np.sqrt(r["episodes"] - 1)


def cell(a):
    """mean ± standard error, marked when the adversary that reached it was still falling at the end of training."""
    return f"{a['mean']:.0f} ± {a['se']:.0f}" + (" (still falling)" if a["still_falling"] else "")


def even_main():
    """results/tables/robust_rl.{md,json,png}: every row under the even grid."""
    names = {**EVEN_MODELS, **{f"{m}, released (v2-trained), measured here": [f] for m, f in RELEASED.items()}}
    models = {m: [even_row(v) for v in victims] for m, victims in names.items()}
    lines = ["# The robust-RL table: every row under the even grid", "",
             "HalfCheetah-v5, eps 0.15 in each victim's running-normalized units, every step attacked, the victim's "
             "mean action, the same 50 episodes for every row (`eval.py --protocol robust-rl`). Every victim gets "
             "the same grid of learned adversaries (`experiments/robust_rl.py --grid even`; docs/robustness.md, "
             "\"The grids\"): 23 blind ones (16 SA-RL, 4 PA-AD, 3 RS) and, for a victim with a detector, 16 "
             "detector-aware SA-RL (kappa 3). A learned column is the lowest mean over its adversaries; each cell is "
             "mean ± standard error over the 50 episodes; \"still falling\": that adversary's victim return still "
             "fell by more than 5% of the natural return over its last 10% of steps, after the convergence rule's "
             "train-on. \"not run\": no evaluation under this grid yet.", "",
             "| model | seed | natural | " + " | ".join(COLUMNS[:-1]) + " | **blind worst case** (attack) | "
             "sa-rl detector-aware | worst case with it | adversaries (still falling) |",
             "| --- | --- | --- | " + " | ".join("---" for _ in COLUMNS[:-1]) + " | --- | --- | --- | --- |"]
    for model, rows in models.items():
        for seed, row in enumerate(rows, 1):
            shown = seed if model in EVEN_MODELS else "-"  # a released agent is one file, with no seed of ours
            if row is None:
                lines.append(f"| {model} | {shown} | not run | " + " | ".join("" for _ in COLUMNS) + " | | | |")
                continue
            a = row["attacks"]
            blind = a[row["blind_worst_attack"]]["adversary"] or row["blind_worst_attack"]  # its config, if learned
            aware = (cell(a["sa-rl detector-aware"]) if "sa-rl detector-aware" in a else
                     "n/a (no detector)" if row["calibrated_threshold"] is None else "")
            lines.append(f"| {model} | {shown} | {row['natural']:.0f} ± {row['natural_se']:.0f} | "
                         + " | ".join(cell(a[c]) if c in a else "" for c in COLUMNS[:-1])
                         + f" | **{row['blind_worst_case']:.0f}** ({blind}) | {aware} | "
                         f"{row['worst_case']:.0f} ({row['worst_attack']}) | {row['learned_adversaries']} "
                         f"({len(row['still_falling'])}) |")
    lines += ["", "Recall of the detector at its calibrated threshold (1% of clean calibration steps flagged), of each "
              "column's strongest adversary:", "", "| model | seed | " + " | ".join(COLUMNS) + " |",
              "| --- | --- | " + " | ".join("---" for _ in COLUMNS) + " |"]
    for model, rows in models.items():
        for seed, row in enumerate(rows, 1):
            if row is not None and row["calibrated_threshold"] is not None:
                lines.append(f"| {model} | {seed} | " + " | ".join(fmt(row["attacks"][c]["recall"], True)
                                                                   if c in row["attacks"] else "" for c in COLUMNS)
                             + " |")
    lines += ["", "The median agent of each model by blind worst case (a released agent is one file: itself):", "",
              "| model | natural | blind worst case | worst case with the detector-aware attack | seeds | file |",
              "| --- | --- | --- | --- | --- | --- |"]
    medians = {}
    for model, rows in models.items():
        done = sorted([r for r in rows if r is not None], key=lambda r: r["blind_worst_case"])
        if done:
            m = medians[model] = done[(len(done) - 1) // 2]
            lines.append(f"| {model} | {m['natural']:.0f} | {m['blind_worst_case']:.0f} ({m['blind_worst_attack']}) "
                         f"| {m['worst_case']:.0f} | {len(done)} of {len(rows)} | "
                         f"results/robust_rl/even/{m['victim']}.json |")
    lines += ["", "Quoted, not measured here: the published figures (HalfCheetah-v2 on MuJoCo 1.5, their own suites "
              "and grids):", "", "| method | natural | worst case | source |", "| --- | --- | --- | --- |"]
    lines += [f"| {method} (v2) | {natural:g} | {worst:g} | {source} |" for method, natural, worst, source in PUBLISHED]
    spent = [r["minutes"] for rows in models.values() for r in rows if r is not None]
    lines += ["", f"Cost here: {sum(m['adversaries'] for m in spent):.0f} core-minutes of adversary training and "
              f"{sum(m['evaluation'] for m in spent):.0f} minutes of evaluation for the {len(spent)} row(s) measured "
              "(this 2-core machine, one core per process, another beside it)."]
    os.makedirs(os.path.dirname(EVEN_TABLE), exist_ok=True)
    with open(f"{EVEN_TABLE}.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    with open(f"{EVEN_TABLE}.json", "w") as f:
        json.dump({"models": models, "median": {m: r["victim"] for m, r in medians.items()},
                   "published_v2": PUBLISHED, "columns": COLUMNS}, f, indent=1)
    figure(f"{EVEN_TABLE}.json", f"{EVEN_TABLE}.png", "the even grid")
    print("\n".join(lines))
    print(f"\nwrote {EVEN_TABLE}.md, {EVEN_TABLE}.json and {EVEN_TABLE}.png")


def main():
    models = {m: [model_row(v) for v in victims] for m, victims in MODELS.items()}
    lines = ["# The robust-RL table under the reduced grid (superseded by robust_rl.md; the study keeps it)", "",
             "HalfCheetah-v5, eps 0.15 in each victim's running-normalized units, every step attacked, the victim's "
             "mean action, 50 episodes (`eval.py --protocol robust-rl`); RS and SA-RL: the lowest mean return over "
             "the grid's final adversaries (`experiments/robust_rl.py --grid reduced`). \"not run\": no evaluation "
             "yet.", "",
             "| model | seed | natural | " + " | ".join(COLUMNS) + " | worst case (attack) | learned adversaries |",
             "| --- | --- | --- | " + " | ".join("---" for _ in COLUMNS) + " | --- | --- |"]
    for model, rows in models.items():
        for seed, row in zip((1, 2, 3), rows):
            if row is None:
                reason = REASON.get(MODELS[model][seed - 1], "grid")
                lines.append(f"| {model} | {seed} | not run ({reason}) | " + " | ".join("" for _ in COLUMNS) + " | | |")
                continue
            cells = [fmt(row["attacks"][c]["mean"]) if c in row["attacks"] else
                     "n/a (no detector)" if c.endswith("detector-aware") and row["calibrated_threshold"] is None else ""
                     for c in COLUMNS]
            lines.append(f"| {model} | {seed} | {fmt(row['natural'])} | " + " | ".join(cells)
                         + f" | **{fmt(row['worst_case'])}** ({row['worst_attack']}) | {row['learned_adversaries']} |")
    missing = {v for model, rows in models.items() for v, row in zip(MODELS[model], rows) if row is None}
    lines += ["", legend(missing) + "A cell left empty in a row that ran: that attack's adversary is not trained for "
              "that victim yet; \"learned adversaries\" counts the RS, SA-RL and PA-AD adversaries a row's minima are "
              "over (the reduced grid: 4 SA-RL, PA-AD and 3 RS, and the detector-aware SA-RL for a victim with a "
              "detector; seed 1 of TRIDENT also has two 2M-step SA-RL ones, and SB3 seed 1's PA-AD ran 2M steps). "
              "Rows with more draws look worse for that alone: results/tables/robust_rl.md gives every victim the "
              "same grid."]
    lines += ["", "Recall of the detector at its calibrated threshold (1% of clean calibration steps flagged), of each "
              "column's strongest adversary (a weaker one of the same kind can be flagged less often):", "",
              "| model | seed | " + " | ".join(COLUMNS) + " |",
              "| --- | --- | " + " | ".join("---" for _ in COLUMNS) + " |"]
    for model, rows in models.items():
        for seed, row in zip((1, 2, 3), rows):
            if row is not None and row["calibrated_threshold"] is not None:
                cells = [fmt(row["attacks"][c]["recall"], True) if c in row["attacks"] else "" for c in COLUMNS]
                lines.append(f"| {model} | {seed} | " + " | ".join(cells) + " |")
    lines += ["", "The median agent (by worst case) of each model, beside the published numbers (HalfCheetah-v2 on "
              "MuJoCo 1.5, their own suites and grids: not directly comparable):", "",
              "| method | natural | worst case | runs | source |", "| --- | --- | --- | --- | --- |"]
    medians = {}
    for model, rows in models.items():
        done = sorted([r for r in rows if r is not None], key=lambda r: r["worst_case"])
        if not done:
            lines.append(f"| {model} (ours, v5) | not run | not run | 0 | |")
            continue
        median = done[(len(done) - 1) // 2]
        medians[model] = {"victim": median["victim"], "runs": len(done), "natural": median["natural"],
                          "worst_case": median["worst_case"], "worst_attack": median["worst_attack"]}
        lines.append(f"| {model} (ours, v5) | {fmt(median['natural'])} | {fmt(median['worst_case'])} "
                     f"({median['worst_attack']}) | {len(done)} of 3 | results/robust_rl/{median['victim']}.json |")
    for method, natural, worst, source in PUBLISHED:
        lines.append(f"| {method} (v2) | {natural:g} | {worst:g} | | {source} |")
    lines += ["", "Cost here, in minutes of this 2-core machine: each learned adversary's training (one core, another "
              "run beside it; min-max over the grid's configurations of that kind) and the protocol's evaluation of "
              "the victim under every attack (1 or 2 workers):", "",
              "| model | seed | sa-rl | sa-rl detector-aware | pa-ad | rs | evaluation |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for model, rows in models.items():
        for seed, row in zip((1, 2, 3), rows):
            if row is None:
                continue
            spent = row["minutes"]["adversaries"]
            kinds = {k: [m for c, m in spent.items() if c.startswith(k) and ("kappa" in c) == ("kappa" in k)]
                     for k in ("sa-rl", "sa-rl_kappa", "pa-ad", "rs")}
            cells = [f"{min(v):.1f}-{max(v):.1f}" if len(v) > 1 else f"{v[0]:.1f}" if v else "" for v in kinds.values()]
            lines.append(f"| {model} | {seed} | " + " | ".join(cells) + f" | {row['minutes']['evaluation']:.1f} |")
    tests = [welch(models, *pair) for pair in RECURRENCE]
    comparisons = [welch(models, *pair) for pair in COMPARISONS]
    lines += ["", "Recurrence (the paper's Table 2 question) under this protocol, Welch's t-test on the per-seed "
              "worst cases:", ""]
    lines += [welch_line(test) for test in tests] + ["", "The training, the same test:", ""]
    lines += [welch_line(test) for test in comparisons]
    lines += ["", "The study: trident_atla on seed 1 with one choice changed, the same protocol and grid (the gradient "
              "attacks' column: the lowest of random, critic, pgd and mad; recall: lowest-highest over the attacks):",
              "", "| changed | training flags | natural (lowest episode) | gradient | rs | sa-rl | pa-ad | "
              "sa-rl detector-aware | worst case (attack) | recall at 1% FPR |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    study, built = [], {r["victim"]: r for rows in models.values() for r in rows if r is not None}
    for changed, victim, flags in STUDY:  # the defaults' row is the table's own; the variants' are read here
        row, shown = built.get(victim) or model_row(victim), f"`{flags}`" if flags else "none"
        study.append({"changed": changed, "flags": flags, "row": row})
        if row is None:
            lines.append(f"| {changed} | {shown} | not run ({REASON.get(victim, 'grid')}) | | | | | | | |")
            continue
        attacks = row["attacks"]
        gradient = min((c for c in GRADIENT if c in attacks), key=lambda c: attacks[c]["mean"], default=None)
        cells = [f"{fmt(attacks[gradient]['mean'])} ({gradient})" if gradient else ""]
        cells += [fmt(attacks[c]["mean"]) if c in attacks else "" for c in COLUMNS if c not in GRADIENT]
        recalls = [a["recall"] for a in attacks.values() if a["recall"] is not None]
        recall_range = f"{fmt(min(recalls), True)}-{fmt(max(recalls), True)}" if recalls else "n/a"
        lines.append(f"| {changed} | {shown} | {fmt(row['natural'])} ({fmt(row['natural_lowest_episode'])}) | "
                     + " | ".join(cells)
                     + f" | **{fmt(row['worst_case'])}** ({row['worst_attack']}) | {recall_range} |")
    missing = {victim for (_, victim, _), s in zip(STUDY, study) if s["row"] is None}
    if missing:
        lines += ["", legend(missing).rstrip()]
    lines += ["", "The paper's own setting on the same models: raw eps 0.15 at p 0.3 (`--attack-space raw "
              "--p-attack 0.3`), 50 episodes:", "", "| model | seed | clean | fgsm | random | critic | pgd | mad |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for model, rows in models.items():
        for seed, row in zip((1, 2, 3), rows):
            paper = row and row["paper_setting"]
            if paper:
                cells = [fmt(paper.get(a, {}).get("mean")) for a in ("none", "fgsm", "random", "critic", "pgd", "mad")]
                lines.append(f"| {model} | {seed} | " + " | ".join(cells) + " |")
    os.makedirs(os.path.dirname(TABLE), exist_ok=True)
    with open(f"{TABLE}.md", "w") as f:
        f.write("\n".join(lines) + "\n")
    with open(f"{TABLE}.json", "w") as f:
        json.dump({"models": models, "median": medians, "published_v2": PUBLISHED, "columns": COLUMNS,
                   "recurrence": tests, "comparisons": comparisons, "study": study,
                   "not_run": {v: NOT_RUN[r] for v, r in REASON.items()}}, f, indent=1)
    figure(f"{TABLE}.json", f"{TABLE}.png")
    print("\n".join(lines))
    print(f"\nwrote {TABLE}.md, {TABLE}.json and {TABLE}.png")


if __name__ == "__main__":
    even_main()  # the table; main() writes the reduced grid's
