"""trident_atla.py's training curve: the return of the episodes its co-trained adversary attacks at every step, and
of the clean episodes, per iteration (the last 10 episodes of each kind), from the adversary.pt a run writes.

    python experiments/atla_curve.py runs/<run>/adversary.pt --png docs/trident_atla_curve.png
    python experiments/atla_curve.py A.pt B.pt --labels "defaults" "--sa-kappa 0" --png docs/study.png
    python experiments/atla_curve.py A.pt B.pt --table

--table prints the means per million env steps (both phases) of both curves, as docs/atla.md's tables; a
million not finished is in parentheses. --from 10e6 --bin 0.125e6 takes finer bins from a resumed leg's start.

One file: both curves against the run's env steps (both phases). Several (the study's arms, whose phases differ):
each run's clean-episode curve, smoothed over 50 iterations, against the agent's own steps (its phases' share of
the env steps), with its adversary's curve dashed where it has one.
"""
import argparse
import os
import sys

import numpy as np
import torch


def read(path):
    """(env steps, return under the adversary, clean return, the run's args) of a trident_atla adversary.pt."""
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
        curve = checkpoint["curve"]
        steps, attacked, clean = (np.asarray(curve[k], dtype=float) for k in
                                  ("step", "return_under_adversary", "clean_return"))
        return steps, attacked, clean, checkpoint["args"]
    except Exception as e:
        sys.exit(f"atla_curve.py: error: {path}: not a trident_atla adversary.pt ({type(e).__name__})")


def per_bin(steps, x, start=0.0, size=1e6):
    """The mean of the finite values of x in each bin of `size` env steps from `start`, as text; a bin the run did
    not finish in parentheses (left out below 10 iterations)."""
    cells = []
    for m in range(max(0, int(np.ceil((steps[-1] - start) / size)))):
        lo, hi = start + m * size, start + (m + 1) * size
        inside = (steps > lo) & (steps <= hi)
        if inside.sum() < 10:
            break
        mean = f"{np.nanmean(x[inside]):.0f}" if np.isfinite(x[inside]).any() else "-"
        cells.append(mean if steps[-1] >= hi else f"({mean})")
    return cells


def bin_name(lo, hi):
    """A column's name: 0-1M, or 10.125-10.25M for bins that are not whole millions."""
    return f"{lo / 1e6:g}-{hi / 1e6:g}M"


def table(runs, labels, start=0.0, size=1e6):
    """docs/atla.md's table of the study's arms: per run, its clean episodes and those under its adversary."""
    rows = [(label if kind == "clean" else "", kind, per_bin(steps, x, start, size))
            for (steps, attacked, clean, _), label in zip(runs, labels)
            for kind, x in (("clean", clean), ("under the co-trained adversary", attacked))]
    width = max(len(cells) for _, _, cells in rows)
    lines = ["| run | episodes | " + " | ".join(bin_name(start + m * size, start + (m + 1) * size)
                                               for m in range(width)) + " |",
             "| --- | --- | " + " | ".join("---" for _ in range(width)) + " |"]
    lines += [f"| {label} | {kind} | " + " | ".join(cells + [""] * (width - len(cells))) + " |"
              for label, kind, cells in rows]
    return "\n".join(lines)


def smooth(x, window=50):
    """The mean of the last `window` finite values at each point (nan until there is one)."""
    out = np.full_like(x, np.nan)
    for i in range(len(x)):
        recent = x[max(0, i - window + 1) : i + 1]
        if np.isfinite(recent).any():
            out[i] = np.nanmean(recent)
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("adversary", nargs="+", help="the adversary.pt beside a trident_atla run's trident.pt")
    parser.add_argument("--labels", nargs="+", help="one per file, for the legend (default: the file names)")
    parser.add_argument("--png", help="draw the curves to this file")
    parser.add_argument("--table", action="store_true", help="print the means per bin (a million env steps)")
    parser.add_argument("--from", dest="start", type=float, default=0.0, help="the table starts at this env step")
    parser.add_argument("--bin", type=float, default=1e6, help="the table's bin, in env steps (default 1e6)")
    args = parser.parse_args()
    if args.labels and len(args.labels) != len(args.adversary):
        sys.exit(f"atla_curve.py: error: --labels: {len(args.labels)} labels for {len(args.adversary)} files")
    if not (0 <= args.start < np.inf and 0 < args.bin < np.inf):
        sys.exit(f"atla_curve.py: error: --from must be finite and >= 0, --bin finite and > 0; "
                 f"got {args.start} and {args.bin}")
    if not (args.png or args.table):
        sys.exit("atla_curve.py: error: nothing to do: give --png, --table or both")
    runs = [read(path) for path in args.adversary]
    labels = args.labels or [os.path.basename(os.path.dirname(os.path.abspath(path))) for path in args.adversary]
    if args.table:
        print(table(runs, labels, args.start, args.bin))
    if not args.png:
        sys.exit(0)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5) if len(runs) == 1 else (8, 4.8))
    if len(runs) == 1:
        steps, attacked, clean, run_args = runs[0]
        ax.plot(steps / 1e6, clean, label="clean episodes", color="tab:green")
        ax.plot(steps / 1e6, attacked, label="under the co-trained adversary (every step)", color="tab:red")
        ax.set_xlabel("env steps (millions, both phases)")
        ax.set_title(f"trident_atla.py, seed {run_args.get('seed')}: {int(steps[-1]):,} steps", fontsize=10)
        ax.legend(fontsize=8)
    else:
        for (steps, attacked, clean, run_args), label in zip(runs, labels):
            agent, adversary = run_args["agent_iterations"], run_args["adversary_iterations"]
            agent_steps = steps * agent / (agent + adversary) / 1e6
            line, = ax.plot(agent_steps, smooth(clean), label=f"{label}: clean episodes")
            if np.isfinite(attacked).any():
                ax.plot(agent_steps, smooth(attacked), ls="--", color=line.get_color(),
                        label=f"{label}: under its adversary")
        ax.set_xlabel("the agent's steps (millions; the adversary's phases left out)")
        ax.set_title("trident_atla.py, the study's arms (last 10 episodes, mean of 50 iterations)", fontsize=10)
        ax.legend(fontsize=7, ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.16))  # below: the curves fill it
    ax.set_ylabel("episode return")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(args.png)), exist_ok=True)
    fig.savefig(args.png, dpi=110)
    print(f"wrote {args.png}")
