"""The learned adversary's training speed: the batched trainer (adversary.py) against the Stable-Baselines3 one it
replaced, side by side in one run, with the floors beside them.

    python benchmarks/adversary_speed.py --steps 20480 --json results/speed/adversary_speed.json

Every run is its own process on one torch thread, with the published PPO settings (16 envs x 128 steps, 10 epochs
of 32 minibatches, a 64-64 tanh MLP, SA-RL, eps 0.15 normalized, no calibration, no checkpoints): the SB3 trainer
from a git worktree of --baseline (the last commit that had it), the batched one at each --k (K adversaries of K
learning rates, --steps each), each batched run right after an SB3 run of the same victim, so that each ratio is
taken between neighbours (this machine's speed drifts by a factor of two within minutes); --repeats pairs per K,
the median ratio reported. SPS is env steps of all adversaries per second of training, as each trainer prints
it (the envs' construction and the plots are outside it). The floors, measured in this process: gymnasium's
HalfCheetah-v5 step (gym.make, and env.unwrapped as the batched trainer steps it) with fixed random actions, and the
victim's forward alone (normalize, step_lstm, action_dist) at 16 and at K x 16 lanes. The grid's K is what
experiments/robust_rl.py's even grid gives each victim's SA-RL group. Each pair also runs the batched trainer with
`--env-step gymnasium` (each env's own env.step, not step_cheetahs), so that the batched env step's share is a ratio
of neighbours too; --skip-sb3 runs only that comparison. Run it with nothing else on the machine.
"""
import argparse
import json
import os
import re
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
VICTIMS = {"trident_ppo_lstm_seed1_2M.pt": 24, "sb3_baseline_seed1_1M.pt": 12}  # victim -> the even grid's SA-RL K


def trained_sps(command, cwd):
    result = subprocess.run(command, capture_output=True, text=True, cwd=cwd)
    if result.returncode != 0:
        sys.exit(f"adversary_speed.py: error: {' '.join(command)}: {result.stderr.strip().splitlines()[-1:]}")
    return int(re.findall(r"SPS (\d+)", result.stdout)[-1])


def baseline_tree(ref):
    """A worktree of ref, where the SB3 trainer runs unchanged (made once, kept under runs/)."""
    tree = os.path.join(ROOT, "runs", f"adversary_baseline_{ref}")
    if not os.path.isdir(tree):
        subprocess.run(["git", "worktree", "add", "--detach", tree, ref], cwd=ROOT, check=True, capture_output=True)
    return tree


def env_floor(steps):
    import gymnasium as gym

    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 6))
    rates = {"gym.make": 0.0, "unwrapped": 0.0}
    for name in [*rates] * 3:  # interleaved, the best of three
        env = gym.make("HalfCheetah-v5")
        env.reset(seed=0)
        step = env.step if name == "gym.make" else env.unwrapped.step
        started = time.perf_counter()
        for i, action in enumerate(actions):
            step(action)
            if (i + 1) % 1000 == 0:  # HalfCheetah's time limit: a new episode, as the trainers start one
                env.reset()
        rates[name] = max(rates[name], steps / (time.perf_counter() - started))
    return rates


def victim_floor(path, lanes, repeats=300):
    """Steps per second of the victim's forward alone, `lanes` envs at a time."""
    import torch

    import episodes

    torch.set_num_threads(1)
    victim = episodes.load(path)[0].eval()
    obs, state, start = torch.randn(lanes, victim.obs_dim), victim.zero_state(lanes), torch.zeros(lanes)
    with torch.no_grad():
        for _ in range(20):
            victim.action_dist(victim.step_lstm(victim.normalize(obs), state, start)[0]).mean
        started = time.perf_counter()
        for _ in range(repeats):
            victim.action_dist(victim.step_lstm(victim.normalize(obs), state, start)[0]).mean
    return lanes * repeats / (time.perf_counter() - started)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_480, help="env steps per adversary")
    parser.add_argument("--k", type=int, nargs="+", default=[1, 4, 8], help="K of the batched trainer's runs (and the "
                        "grid's)")
    parser.add_argument("--repeats", type=int, default=2, help="pairs per K; the median ratio is reported")
    parser.add_argument("--baseline", default="fc153b9", help="the git commit whose adversary.py is SB3's trainer")
    parser.add_argument("--skip-sb3", action="store_true", help="only the batched env step against env.step")
    parser.add_argument("--json")
    args = parser.parse_args()
    tree = None if args.skip_sb3 else baseline_tree(args.baseline)
    common = ["--total-timesteps", str(args.steps), "--calibration-episodes", "0", "--checkpoint-every", "0",
              "--threads", "1", "--output-dir", os.path.join(ROOT, "runs", "adversary_speed")]
    report = {"steps_per_adversary": args.steps, "baseline": None if args.skip_sb3 else args.baseline, "victims": {},
              "env_floor_sps": env_floor(20_000)}
    print(f"env floor: {report['env_floor_sps']['gym.make']:.0f} SPS (gym.make), "
          f"{report['env_floor_sps']['unwrapped']:.0f} (unwrapped)", flush=True)
    for victim, grid_k in VICTIMS.items():
        path = os.path.join(ROOT, "results", "checkpoints", victim)
        entry = {"grid_k": grid_k, "pairs": {}, "victim_floor_sps": {"16": victim_floor(path, 16)}}
        for k in sorted(set(args.k) | {grid_k}):  # each batched run right after an SB3 run: a ratio of neighbours
            rates = [f"{lr:.3g}" for lr in np.geomspace(3e-4, 1e-2, k)]
            pairs = []
            for _ in range(args.repeats):
                sb3 = None if args.skip_sb3 else trained_sps([sys.executable, "adversary.py", "--victim", path,
                                                              *common], tree)
                batched_flags = [sys.executable, "adversary.py", "--victim", path, "--learning-rate", *rates, *common]
                batched = trained_sps(batched_flags, ROOT)
                env_step = trained_sps([*batched_flags, "--env-step", "gymnasium"], ROOT)
                pairs.append({"sb3_trainer_sps": sb3, "batched_sps": batched, "speedup": sb3 and batched / sb3,
                              "gymnasium_step_sps": env_step, "env_step_speedup": batched / env_step})
                against_sb3 = f", SB3 trainer {sb3} SPS: {batched / sb3:.2f}x" if sb3 else ""
                print(f"{victim}: K={k} batched {batched} SPS{against_sb3}; with env.step {env_step} SPS: "
                      f"{batched / env_step:.2f}x; {batched / report['env_floor_sps']['unwrapped']:.0%} of the "
                      "unwrapped env floor", flush=True)
            entry["pairs"][k] = {"runs": pairs, "speedup": None if args.skip_sb3 else float(np.median(
                [p["speedup"] for p in pairs])), "batched_sps": float(np.median([p["batched_sps"] for p in pairs])),
                "env_step_speedup": float(np.median([p["env_step_speedup"] for p in pairs]))}
            entry["victim_floor_sps"][str(16 * k)] = victim_floor(path, 16 * k)
        entry["speedup_at_grid_k_vs_sb3_trainer"] = entry["pairs"][grid_k]["speedup"]
        entry["grid_k_fraction_of_env_floor"] = entry["pairs"][grid_k]["batched_sps"] / \
            report["env_floor_sps"]["unwrapped"]
        report["victims"][victim] = entry
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
