"""The robust-RL table: each victim's learned adversaries (adversary.py, a reduced grid), every victim under eval.py
--protocol robust-rl with all of its adversaries, the paper's own setting beside it, and the table.

    python experiments/robust_rl.py train results/checkpoints/sb3_seed1_1M.pt ... [--jobs 2] [--configs ...]
    python experiments/robust_rl.py eval results/checkpoints/sb3_seed1_1M.pt ...
    python experiments/robust_rl.py table

train writes results/robust_rl/adversaries/<victim>__<config>.{pt,png,log} (the checkpoint stripped of its resume
state); a config whose adversary is there is skipped, so a run can be stopped and started again. eval writes
results/robust_rl/<victim>.json (the protocol: eps 0.15 normalized, every step, 50 episodes) and
<victim>_paper.json (raw eps 0.15 at p 0.3, the same episodes). table reads them all.
"""
import argparse
import glob
import json
import os
import subprocess
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)  # eval.py, imported where a victim is loaded
OUT = os.path.join(ROOT, "results", "robust_rl")
# name -> adversary.py flags: the reduced grid (docs/robustness.md says what the published grids add)
GRID = {
    "sa-rl_lr3e-4": ["--kind", "sa-rl", "--learning-rate", "3e-4"],
    "sa-rl_lr1e-3": ["--kind", "sa-rl", "--learning-rate", "1e-3"],
    "sa-rl_lr3e-4_mean": ["--kind", "sa-rl", "--learning-rate", "3e-4", "--victim-actions", "mean"],
    "sa-rl_lr1e-3_mean": ["--kind", "sa-rl", "--learning-rate", "1e-3", "--victim-actions", "mean"],
    "sa-rl_lr3e-4_mean_2M": ["--kind", "sa-rl", "--learning-rate", "3e-4", "--victim-actions", "mean",
                             "--total-timesteps", "2000000"],
    "sa-rl_lr3e-4_mean_2M_seed2": ["--kind", "sa-rl", "--learning-rate", "3e-4", "--victim-actions", "mean",
                                   "--total-timesteps", "2000000", "--seed", "2"],
    "pa-ad_lr3e-4": ["--kind", "pa-ad", "--learning-rate", "3e-4"],
    "rs_e0.05_l0.3": ["--kind", "rs", "--rs-eps", "0.05", "--rs-lambda", "0.3"],
    "rs_e0.1_l1": ["--kind", "rs", "--rs-eps", "0.1", "--rs-lambda", "1"],
    "rs_e0.2_l3": ["--kind", "rs", "--rs-eps", "0.2", "--rs-lambda", "3"],
    "sa-rl_kappa3": ["--kind", "sa-rl", "--learning-rate", "3e-4", "--victim-actions", "mean", "--kappa", "3"],
}
DETECTOR_ONLY = ("sa-rl_kappa3",)
EXTRA = ("sa-rl_lr3e-4_mean_2M", "sa-rl_lr3e-4_mean_2M_seed2")  # a longer budget, run on TRIDENT seed 1 only
STANDARD = [c for c in GRID if c not in EXTRA]  # every victim's grid: what train runs without --configs
PAPER_ATTACKS = ["none", "fgsm", "random", "critic", "pgd", "mad"]


def victim_name(path):
    return os.path.splitext(os.path.basename(path))[0]


def has_detector(path):
    """Whether the victim has a detection head (SB3 PPO and nodetect have none): what a detector-aware config needs."""
    import eval as eval_py

    return hasattr(eval_py.load(path)[0], "detect")


def adversary_path(victim, config):
    return os.path.join(OUT, "adversaries", f"{victim_name(victim)}__{config}.pt")


def strip(source, target):
    """The finished adversary without its resume state (optimizer, random states): what is committed."""
    checkpoint = torch.load(source, weights_only=True)
    checkpoint["resume"] = None
    torch.save(checkpoint, f"{target}.tmp")
    os.replace(f"{target}.tmp", target)


def train(victims, configs, jobs):
    os.makedirs(os.path.join(OUT, "adversaries"), exist_ok=True)
    queue = [(v, c) for v in victims for c in configs
             if not os.path.isfile(adversary_path(v, c)) and (c not in DETECTOR_ONLY or has_detector(v))]
    running = []
    while queue or running:
        while queue and len(running) < jobs:
            victim, config = queue.pop(0)
            run_dir = os.path.join(ROOT, "runs", "robust_rl", f"{victim_name(victim)}__{config}")
            existing = glob.glob(os.path.join(run_dir, "*", "adversary.pt"))
            command = [sys.executable, os.path.join(ROOT, "adversary.py")]
            command += ["--resume", existing[0]] if existing else ["--victim", victim, *GRID[config], "--output-dir",
                                                                   run_dir]
            log = open(adversary_path(victim, config).replace(".pt", ".log"), "a")
            print(f"start {victim_name(victim)} {config}", flush=True)
            running.append((victim, config, run_dir, time.time(), subprocess.Popen(command, stdout=log, stderr=log)))
        time.sleep(5)
        for job in list(running):
            victim, config, run_dir, started, proc = job
            if proc.poll() is None:
                continue
            running.remove(job)
            if proc.returncode != 0:  # the grid goes on; a rerun tries this one again
                print(f"FAILED {victim_name(victim)} {config} (exit {proc.returncode}; see its .log)", flush=True)
                continue
            (done,) = glob.glob(os.path.join(run_dir, "*", "adversary.pt"))
            strip(done, adversary_path(victim, config))
            png = os.path.join(os.path.dirname(done), "curve.png")
            os.replace(png, adversary_path(victim, config).replace(".pt", ".png"))
            print(f"done {victim_name(victim)} {config} in {(time.time() - started) / 60:.1f} min", flush=True)


def evaluate(victims, workers):
    for victim in victims:
        name = victim_name(victim)
        adversaries = sorted(glob.glob(os.path.join(OUT, "adversaries", f"{name}__*.pt")))
        runs = {f"{name}.json": ["--protocol", "robust-rl", "--adversary", *adversaries],
                f"{name}_paper.json": ["--attack", *PAPER_ATTACKS, "--eps", "0.15", "--attack-space", "raw",
                                       "--p-attack", "0.3", "--episodes", "50"]}
        for out, flags in runs.items():
            command = [sys.executable, os.path.join(ROOT, "eval.py"), os.path.relpath(victim, ROOT), *flags,
                       "--workers", str(workers), "--no-progress", "--json", os.path.join(OUT, out)]
            started = time.time()
            with open(os.path.join(OUT, out.replace(".json", ".log")), "w") as log:
                log.write(" ".join(os.path.relpath(c, ROOT) if os.path.isabs(c) else c for c in command) + "\n")
                log.flush()
                code = subprocess.call(command, stdout=log, stderr=log, cwd=ROOT)
            print(f"{out}: exit {code} in {(time.time() - started) / 60:.1f} min", flush=True)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("step", choices=["train", "eval", "table"])
    parser.add_argument("victims", nargs="*")
    parser.add_argument("--configs", nargs="+", default=STANDARD, choices=list(GRID))
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    for victim in args.victims:
        if not os.path.isfile(victim):
            sys.exit(f"robust_rl.py: error: {victim}: no such file")
    if args.step == "train":
        train([os.path.abspath(v) for v in args.victims], args.configs, args.jobs)
    elif args.step == "eval":
        evaluate([os.path.abspath(v) for v in args.victims], args.workers)
    else:
        from robust_rl_table import main

        main()
