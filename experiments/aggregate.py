"""Tables and figures from sweeps: per-run rows, summaries over seeds, Welch t-tests, IQM intervals, figures.

    python experiments/aggregate.py results/sweeps/paper --only trident_ppo_lstm sb3_baseline --labels main \\
        --out results/tables/table1 --compare trident_ppo_lstm:sb3_baseline --curves

Reads every complete job (job.json) of the sweep folders given. A row is one (arm, evaluation label, attack, eps);
an arm is a script x env id x flag values (the sweep's job name without the seed). Writes <out>.json and <out>.md:
- runs: one line per training run (the paper's Table 3): mean, std, best, worst, detection metrics;
- summary: over the runs of an arm, the mean +- std of the runs' mean returns, the best and worst run, the best
  and worst episode, the detection accuracy's mean +- std, and the IQM (interquartile mean) of all episodes with a
  95% interval from a bootstrap over runs (scipy.stats.bootstrap, percentile; with one task this is rliable's
  stratified bootstrap);
- tests: for each --compare A:B, Welch's t-test (scipy.stats.ttest_ind, equal_var=False) on the runs' mean
  returns and on their detection accuracies, as the paper's Tables 2 and 6.5.2.
--figure3 LABEL plots detection accuracy and return against eps from that evaluation (mean +- std over runs);
--curves plots each arm's training return against steps, mean +- std over seeds.
"""
import json
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional

import numpy as np
import tyro
from scipy import stats


FAILED_BELOW = 3500.0  # an episode under this return failed (a flip or a stall in HalfCheetah: docs/implementation.md)


@dataclass
class Args:
    sweeps: tyro.conf.Positional[List[str]]
    """sweep folders (results/sweeps/<name>)"""
    out: str = "results/tables/table"
    """write <out>.json, <out>.md and the figures <out>_*.png"""
    compare: List[str] = field(default_factory=list)
    """A:B pairs of arms (an arm's name or a prefix of it, e.g. trident_ppo_lstm:ff_ablation) to t-test"""
    only: List[str] = field(default_factory=list)
    """keep only the arms whose name starts with one of these (default: every arm)"""
    seeds: List[int] = field(default_factory=list)
    """keep only these training seeds (default: every seed)"""
    labels: List[str] = field(default_factory=list)
    """keep only these evaluation labels (default: every label)"""
    figure3: Optional[str] = None
    """the evaluation label with the eps grid to plot (Figure 3)"""
    curves: bool = False
    """plot training curves per arm"""
    bootstrap: int = 2000
    """bootstrap resamples for the IQM intervals"""


def fail(message):
    print(f"aggregate.py: error: {message}", file=sys.stderr)
    sys.exit(2)


def load_runs(folders, only=(), seeds=(), labels=()):
    """One dict per (job, eval label, result row) of every complete job, kept by arm prefix, seed and label."""
    runs = []
    for folder in folders:
        if not Path(folder).is_dir():
            fail(f"no sweep folder {folder}")
        for job_file in sorted(Path(folder).glob("*/job.json")):
            job = json.loads(job_file.read_text())
            if (only and not any(job["arm"].startswith(o) for o in only)) or (seeds and job["seed"] not in seeds):
                continue
            for label in (label for label in job["evals"] if not labels or label in labels):
                report = json.loads((job_file.parent / f"eval_{label}.json").read_text())
                for row in report["checkpoints"][0]["results"]:
                    row = {("eval_seed" if k == "seed" else k): v for k, v in row.items()}
                    runs.append({"arm": job["arm"], "seed": job["seed"], "label": label, "folder": str(job_file.parent),
                                 "train_seconds": job["train"]["seconds"], **row})
    if not runs:
        fail(f"no complete job (of those kept) in {', '.join(folders)}")
    return runs


def iqm(x):
    return float(stats.trim_mean(np.asarray(x, dtype=float).ravel(), 0.25))


def iqm_interval(per_run_returns, resamples=2000, seed=0):
    """IQM of all episodes and its 95% percentile interval, resampling whole runs (their episodes kept)."""
    matrix = [np.asarray(r, dtype=float) for r in per_run_returns]
    point = iqm(np.concatenate(matrix))
    if len(matrix) < 2:
        return point, None, None
    statistic = lambda idx: iqm(np.concatenate([matrix[int(i)] for i in idx]))  # noqa: E731
    res = stats.bootstrap((np.arange(len(matrix)),), statistic, n_resamples=resamples, method="percentile",
                          vectorized=False, random_state=np.random.default_rng(seed))
    return point, float(res.confidence_interval.low), float(res.confidence_interval.high)


def welch(a, b):
    """Welch's t-test on two samples: (t, p), None where either side has under 2 values."""
    if len(a) < 2 or len(b) < 2:
        return None
    t, p = stats.ttest_ind(np.asarray(a, dtype=float), np.asarray(b, dtype=float), equal_var=False)
    return {"t": float(t), "p": float(p), "n_a": len(a), "n_b": len(b)}


def key(run):
    return run["label"], run["attack"], run["eps"]


def accuracy(run):
    return None if run["detection"] is None else run["detection"]["accuracy"]


def balanced_accuracy(run):
    """(TPR + TNR) / 2: 50% for a detector that flags nothing, where accuracy is 1 - p_attack (70%)."""
    d = run["detection"]
    return None if d is None or d["recall"] is None else (d["recall"] + 1.0 - d["false_positive_rate"]) / 2


def calibrated(run, key):
    """recall or false_positive_rate at eval.py's calibrated threshold (None without a detector or calibration)."""
    cal = run["detection"] and run["detection"]["calibrated"]
    return None if not cal else cal[key]


def mean_of(values):
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def summarize(runs, resamples):
    groups = defaultdict(list)
    for run in runs:
        groups[(run["arm"],) + key(run)].append(run)
    summary = []
    for (arm, label, attack, eps), members in sorted(groups.items(), key=lambda g: tuple(map(str, g[0]))):
        means = [m["mean"] for m in members]
        acc = [accuracy(m) for m in members if accuracy(m) is not None]
        bal = [balanced_accuracy(m) for m in members if balanced_accuracy(m) is not None]
        point, low, high = iqm_interval([m["returns"] for m in members], resamples)
        summary.append({
            "arm": arm, "label": label, "attack": attack, "eps": eps, "runs": len(members),
            "seeds": sorted(m["seed"] for m in members), "episodes_per_run": members[0]["episodes"],
            "mean": float(np.mean(means)), "std": float(np.std(means, ddof=1)) if len(means) > 1 else 0.0,
            "best_run": float(max(means)), "worst_run": float(min(means)),
            "episodes": int(sum(len(m["returns"]) for m in members)),
            "episode_mean": float(np.mean(np.concatenate([m["returns"] for m in members]))),
            "episode_std": float(np.std(np.concatenate([m["returns"] for m in members]))),
            "failed_episodes": int(sum(np.sum(np.asarray(m["returns"]) < FAILED_BELOW) for m in members)),
            "best_episode": float(max(max(m["returns"]) for m in members)),
            "worst_episode": float(min(min(m["returns"]) for m in members)),
            "iqm": point, "iqm_ci95": None if low is None else [low, high],
            "detection_accuracy": float(np.mean(acc)) if acc else None,
            "detection_accuracy_std": float(np.std(acc, ddof=1)) if len(acc) > 1 else None,
            "false_positive_rate": float(np.mean([m["detection"]["false_positive_rate"] for m in members]))
            if acc else None,
            "balanced_accuracy": float(np.mean(bal)) if bal else None,
            "balanced_accuracy_std": float(np.std(bal, ddof=1)) if len(bal) > 1 else None,
            "calibrated_recall": mean_of(calibrated(m, "recall") for m in members),
            "calibrated_false_positive_rate": mean_of(calibrated(m, "false_positive_rate") for m in members),
            "correct": members[0].get("correct", "none"),
            "corrected_step_rate": mean_of(m.get("corrected_steps", 0) / max(sum(m["lengths"]), 1) for m in members)
            if members[0].get("correct", "none") != "none" else None,
        })
    return summary


def arm_matching(runs, name):
    arms = sorted({r["arm"] for r in runs if r["arm"] == name or r["arm"].startswith(name)})
    if len(arms) != 1:
        fail(f"--compare side {name!r} matches {len(arms)} arms ({', '.join(arms) or 'none'}); name one")
    return arms[0]


def compare(runs, pairs):
    tests = []
    for pair in pairs:
        left, sep, right = pair.partition(":")
        if not sep:
            fail(f"--compare entry {pair!r} is not A:B")
        a, b = arm_matching(runs, left), arm_matching(runs, right)
        for k in sorted({key(r) for r in runs if r["arm"] == a} & {key(r) for r in runs if r["arm"] == b}, key=str):
            ra, rb = [sorted((r for r in runs if r["arm"] == arm and key(r) == k), key=lambda r: r["seed"])
                      for arm in (a, b)]
            acc_a, acc_b = [accuracy(r) for r in ra if accuracy(r) is not None], \
                [accuracy(r) for r in rb if accuracy(r) is not None]
            tests.append({"a": a, "b": b, "label": k[0], "attack": k[1], "eps": k[2],
                          "return": welch([r["mean"] for r in ra], [r["mean"] for r in rb]),
                          "detection_accuracy": welch(acc_a, acc_b)})
    return tests


def pct(x):
    return "-" if x is None else f"{100 * x:.2f}%"


def markdown(runs, summary, tests):
    lines = ["## Runs", "", "| arm | seed | eval | attack | eps | mean ± std | best | worst | detection | FPR |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(runs, key=lambda r: (r["arm"], key(r)[0], r["attack"], r["eps"], r["seed"])):
        det = r["detection"]
        lines.append(f"| {r['arm']} | {r['seed']} | {r['label']} | {r['attack']} | {r['eps']:g} | {r['mean']:.2f} ± "
                     f"{r['std']:.2f} | {r['best']:.2f} | {r['worst']:.2f} | {pct(det and det['accuracy'])} | "
                     f"{pct(det and det['false_positive_rate'])} |")
    lines += ["", "## Over seeds", "", "| arm | eval | attack | eps | runs | mean ± std of run means | best run | "
              "worst run | all episodes: mean ± std | worst episode | failed (< 3500) | IQM [95% CI] | detection | "
              "FPR |", "|---" * 14 + "|"]
    for s in summary:
        ci = "" if s["iqm_ci95"] is None else f" [{s['iqm_ci95'][0]:.0f}, {s['iqm_ci95'][1]:.0f}]"
        det = "-" if s["detection_accuracy"] is None else pct(s["detection_accuracy"]) + (
            "" if s["detection_accuracy_std"] is None else f" ± {pct(s['detection_accuracy_std'])}")
        lines.append(f"| {s['arm']} | {s['label']} | {s['attack']} | {s['eps']:g} | {s['runs']} | {s['mean']:.2f} ± "
                     f"{s['std']:.2f} | {s['best_run']:.2f} | {s['worst_run']:.2f} | {s['episode_mean']:.2f} ± "
                     f"{s['episode_std']:.2f} | {s['worst_episode']:.2f} | {s['failed_episodes']}/{s['episodes']} | "
                     f"{s['iqm']:.2f}{ci} | {det} | {pct(s['false_positive_rate'])} |")
    if any(s["calibrated_recall"] is not None or s["calibrated_false_positive_rate"] is not None for s in summary):
        lines += ["", "## At the calibrated threshold (1% of clean calibration steps flagged)", "",
                  "| arm | eval | attack | eps | runs | return | vs clean | recall | steps flagged that were not "
                  "attacked | repaired steps |", "|---" * 10 + "|"]
        clean = {s["arm"]: s["mean"] for s in summary if s["attack"] == "none" and s["correct"] == "none"
                 and s["label"] == "main"}
        for s in summary:
            if s["calibrated_recall"] is None and s["calibrated_false_positive_rate"] is None:
                continue
            vs = f"{100 * (s['mean'] / clean[s['arm']] - 1):+.1f}%" if s["arm"] in clean else "-"
            repaired = "-" if s["corrected_step_rate"] is None else f"{pct(s['corrected_step_rate'])} ({s['correct']})"
            lines.append(f"| {s['arm']} | {s['label']} | {s['attack']} | {s['eps']:g} | {s['runs']} | "
                         f"{s['mean']:.2f} ± {s['std']:.2f} | {vs} | {pct(s['calibrated_recall'])} | "
                         f"{pct(s['calibrated_false_positive_rate'])} | {repaired} |")
    if tests:
        lines += ["", "## Welch's t-tests (run means)", "", "| A | B | eval | attack | eps | return: t, p | "
                  "detection: t, p |", "|---|---|---|---|---|---|---|"]
        for t in tests:
            cell = lambda w: "-" if w is None else f"{w['t']:.2f}, {w['p']:.4g}"  # noqa: E731
            lines.append(f"| {t['a']} | {t['b']} | {t['label']} | {t['attack']} | {t['eps']:g} | {cell(t['return'])} "
                         f"| {cell(t['detection_accuracy'])} |")
    return "\n".join(lines) + "\n"


def plot_figure3(summary, label, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [s for s in summary if s["label"] == label and s["attack"] == "fgsm"]
    if not rows:
        fail(f"--figure3 {label}: no FGSM rows with that evaluation label")
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    for arm in sorted({s["arm"] for s in rows}):
        mine = sorted((s for s in rows if s["arm"] == arm), key=lambda s: s["eps"])
        eps = np.array([s["eps"] for s in mine])
        name = arm.split("__")[0] + f" ({mine[0]['runs']} runs)"
        if mine[0]["detection_accuracy"] is not None:
            acc = np.array([100 * s["detection_accuracy"] for s in mine])
            sd = np.array([100 * (s["detection_accuracy_std"] or 0.0) for s in mine])
            line = left.plot(eps, acc, marker="o", ms=3, label=f"{name}: accuracy (the paper's metric)")[0]
            left.fill_between(eps, acc - sd, acc + sd, alpha=0.25)
            bal = np.array([100 * s["balanced_accuracy"] for s in mine])
            bsd = np.array([100 * (s["balanced_accuracy_std"] or 0.0) for s in mine])
            left.plot(eps, bal, marker="s", ms=3, ls="--", color=line.get_color(), label=f"{name}: balanced accuracy")
            left.fill_between(eps, bal - bsd, bal + bsd, alpha=0.15, color=line.get_color())
        ret, sd = np.array([s["mean"] for s in mine]), np.array([s["std"] for s in mine])
        right.plot(eps, ret, marker="o", ms=3, label=name)
        right.fill_between(eps, ret - sd, ret + sd, alpha=0.25)
    for ax in (left, right):
        ax.axvline(0.11, color="grey", ls="--", lw=0.8, label="paper's threshold eps = 0.11")
        ax.set_xlabel("evaluation eps (FGSM, raw units, p = 0.3)")
        ax.legend(fontsize=8)
    left.axhline(80, color="grey", ls=":", lw=0.8)
    left.set_ylabel("detection (%)")
    right.set_ylabel("episode return")
    left.set_title("Detection against eps (mean ± std over runs)")
    right.set_title("Return against eps (mean ± std over runs)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def training_curve(folder, bin_steps):
    """(bin centres, mean episodic return per bin) of one job's tensorboard events."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    steps, values = [], []
    for events in Path(folder).glob("runs/*"):
        acc = EventAccumulator(str(events), size_guidance={"scalars": 0})
        acc.Reload()
        tag = next((t for t in ("charts/episodic_return", "rollout/ep_rew_mean") if t in acc.Tags()["scalars"]), None)
        if tag:
            for e in acc.Scalars(tag):
                steps.append(e.step)
                values.append(e.value)
    steps, values = np.array(steps), np.array(values)
    bins = (steps // bin_steps).astype(int)
    centres = np.unique(bins)
    return (centres + 0.5) * bin_steps, np.array([values[bins == b].mean() for b in centres])


def plot_curves(runs, path, bin_steps=20_000):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for arm in sorted({r["arm"] for r in runs}):
        folders = sorted({r["folder"] for r in runs if r["arm"] == arm})
        curves = [training_curve(f, bin_steps) for f in folders]
        length = min(len(c[0]) for c in curves)
        if length == 0:
            continue
        x = curves[0][0][:length]
        y = np.stack([c[1][:length] for c in curves])
        ax.plot(x, y.mean(0), label=f"{arm.split('__')[0]} ({len(curves)} seeds)")
        ax.fill_between(x, y.mean(0) - y.std(0), y.mean(0) + y.std(0), alpha=0.25)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("training episode return (each arm in its own training setting)")
    ax.set_title("Training curves: mean ± std over seeds")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(args):
    runs = load_runs(args.sweeps, args.only, args.seeds, args.labels)
    summary = summarize(runs, args.bootstrap)
    tests = compare(runs, args.compare)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    slim = [{k: v for k, v in r.items() if k not in ("returns", "lengths")} for r in runs]
    with open(f"{args.out}.json", "w") as f:
        json.dump({"sweeps": args.sweeps, "runs": slim, "summary": summary, "tests": tests}, f, indent=1)
    Path(f"{args.out}.md").write_text(markdown(runs, summary, tests))
    written = [f"{args.out}.json", f"{args.out}.md"]
    if args.figure3:
        plot_figure3(summary, args.figure3, f"{args.out}_figure3.png")
        written.append(f"{args.out}_figure3.png")
    if args.curves:
        plot_curves(runs, f"{args.out}_curves.png")
        written.append(f"{args.out}_curves.png")
    print("wrote " + ", ".join(written))


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from sweep import parse_args

    main(parse_args(cls=Args, tool="aggregate.py"))
