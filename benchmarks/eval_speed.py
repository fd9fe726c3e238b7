"""eval.py's speed side by side with an older eval.py (a worktree of another commit), on one checkpoint.

    python benchmarks/eval_speed.py --json results/speed/eval_speed.json
    python benchmarks/eval_speed.py --baseline 004144c --attacks fgsm pgd --episodes 200 --baseline-episodes 200 40

Each entry is one eval.py command line, timed wall-clock from launch to exit (imports, worker start-up and the
episodes all count), with no calibration (--calibration-episodes 0), so the time is the episodes'. The baseline
is the eval.py of --baseline, checked out with `git worktree` into a temporary folder: by default 004144c, the
last commit whose eval.py stepped each episode alone (a batch of one, --num-envs 8, one thread). It may be timed
on fewer episodes than the new one (--baseline-episodes, one per attack): its episodes are stepped one at a time,
so its time grows in proportion to their number, and the ratio is of seconds per episode. The new eval.py runs
with its defaults (blocks of 25 lanes, 2 worker processes). Nothing else should run on the machine meanwhile.
The returns of both are printed beside the times: the new pgd is a stronger attack than the baseline's (best
iterate, steps of 2.5 eps/k), so its returns are expected lower.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CHECKPOINT = os.path.join(ROOT, "results", "checkpoints", "trident_ppo_lstm_seed1_2M.pt")


def timed_eval(eval_py, checkpoint, attack, episodes, flags, out):
    command = [sys.executable, eval_py, checkpoint, "--attack", attack, "--episodes", str(episodes),
               "--calibration-episodes", "0", "--no-progress", "--json", out, *flags]
    start = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if result.returncode != 0:
        sys.exit(f"eval_speed.py: error: {' '.join(command)} exited {result.returncode}: "
                 f"{(result.stderr.strip().splitlines() or [''])[-1]}")
    (row,) = json.load(open(out))["checkpoints"][0]["results"]
    return {"command": command[1:], "seconds": seconds, "episodes": episodes, "seconds_per_episode": seconds / episodes,
            "mean": row["mean"], "std": row["std"]}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=CHECKPOINT)
    parser.add_argument("--baseline", default="004144c", help="the commit whose eval.py is the baseline")
    parser.add_argument("--attacks", nargs="+", default=["fgsm", "pgd"])
    parser.add_argument("--episodes", type=int, default=200, help="episodes of the new eval.py, per attack")
    parser.add_argument("--baseline-episodes", type=int, nargs="+", default=[200, 40],
                        help="episodes of the baseline, one number per attack")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    if len(args.baseline_episodes) != len(args.attacks) or min(args.episodes, *args.baseline_episodes) < 1:
        sys.exit("eval_speed.py: error: give one --baseline-episodes count (>= 1) per attack, and --episodes >= 1")
    if not os.path.isfile(args.checkpoint):
        sys.exit(f"eval_speed.py: error: {args.checkpoint}: no such file")
    commit = subprocess.run(["git", "-C", ROOT, "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    report = {"checkpoint": args.checkpoint, "commit": commit, "baseline": args.baseline, "cpus": os.cpu_count(),
              "results": {}}
    with tempfile.TemporaryDirectory() as tmp:
        worktree = os.path.join(tmp, "baseline")
        subprocess.run(["git", "-C", ROOT, "worktree", "add", "--detach", "-q", worktree, args.baseline], check=True)
        try:
            for attack, baseline_episodes in zip(args.attacks, args.baseline_episodes):
                old = timed_eval(os.path.join(worktree, "eval.py"), args.checkpoint, attack, baseline_episodes,
                                 ["--num-envs", "8", "--threads", "1"], os.path.join(tmp, "old.json"))
                new = timed_eval(os.path.join(ROOT, "eval.py"), args.checkpoint, attack, args.episodes, [],
                                 os.path.join(tmp, "new.json"))
                speedup = old["seconds_per_episode"] / new["seconds_per_episode"]
                report["results"][attack] = {"baseline": old, "new": new, "speedup": speedup}
                print(f"{attack}: baseline {old['seconds']:.1f} s for {old['episodes']} episodes "
                      f"(return {old['mean']:.0f} ± {old['std']:.0f}); new {new['seconds']:.1f} s for "
                      f"{new['episodes']} (return {new['mean']:.0f} ± {new['std']:.0f}); {speedup:.1f}x per episode",
                      flush=True)
        finally:
            subprocess.run(["git", "-C", ROOT, "worktree", "remove", "--force", worktree], check=False)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
