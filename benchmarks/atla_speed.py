"""trident_atla.py's training speed against its first version, side by side: both at their defaults, one core
each, started together, so that each sees the same machine.

    python benchmarks/atla_speed.py --steps 40960 --json results/speed/atla_speed.json

The first version runs from a git worktree of --baseline (the commit before ATLA's recipe). SPS is env steps per
second as each script prints it at its last iteration (imports and env construction outside it), the adversary's
phases included. --repeats pairs; the median ratio is reported.
"""
import argparse
import json
import os
import re
import subprocess
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from adversary_speed import baseline_tree  # noqa: E402


def script_stdout(process, name):
    """A training run's stdout once it ends; one line and exit if it failed."""
    out, err = process.communicate()
    if process.returncode != 0:
        sys.exit(f"{os.path.basename(sys.argv[0])}: error: {name} failed: {err.strip().splitlines()[-1:]}")
    return out


def last_sps(process, name):
    return int(re.findall(r"SPS (\d+)", script_stdout(process, name))[-1])


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40_960, help="env steps of each run (both phases)")
    parser.add_argument("--repeats", type=int, default=1, help="pairs; the median ratio is reported")
    parser.add_argument("--baseline", default="fc153b9", help="the commit whose trident_atla.py is the first version")
    parser.add_argument("--json")
    args = parser.parse_args()
    tree = baseline_tree(args.baseline)
    flags = ["--total-timesteps", str(args.steps), "--threads", "1", "--no-save-model"]
    pairs = []
    for _ in range(args.repeats):
        runs = {name: subprocess.Popen([sys.executable, "trident_atla.py", *flags], cwd=cwd, stdout=subprocess.PIPE,
                                       stderr=subprocess.PIPE, text=True)  # each writes its events under cwd/runs
                for name, cwd in (("first", tree), ("now", ROOT))}
        sps = {name: last_sps(process, name) for name, process in runs.items()}
        pairs.append({"first_version_sps": sps["first"], "now_sps": sps["now"], "speedup": sps["now"] / sps["first"]})
        print(f"trident_atla.py now {sps['now']} SPS, first version {sps['first']} SPS: "
              f"{sps['now'] / sps['first']:.2f}x", flush=True)
    report = {"steps": args.steps, "baseline": args.baseline, "pairs": pairs,
              "speedup_vs_first_version": float(np.median([p["speedup"] for p in pairs]))}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
