"""The robust-RL table: each victim's learned adversaries (adversary.py, one process per group of the grid), every
victim under eval.py --protocol robust-rl with all of its adversaries, the paper's own setting beside it, and the
table.

    python experiments/robust_rl.py train results/checkpoints/sb3_baseline_seed1_1M.pt ... [--jobs 2] [--groups G]
    python experiments/robust_rl.py eval results/checkpoints/sb3_baseline_seed1_1M.pt ...
    python experiments/robust_rl.py table

Two grids. `even` (the default) is the same list of configurations for every victim (docs/robustness.md, "The
grids"), in results/robust_rl/even/; `reduced` is the smaller, uneven one measured first, in results/robust_rl/,
which the study's rows keep.
train writes <folder>/adversaries/<victim>__<config>.{pt,png} (the checkpoint stripped of its resume state) and one
<victim>__<group>.log per group; a group whose adversaries are all there is skipped, and a group stopped part way
resumes from its run folder, so a run can be stopped and started again. The even grid's convergence rule: a PPO
group in which any adversary's victim return still fell by more than 5% of the victim's natural return (10
episodes, <folder>/natural/) over its last 10% of steps trains on, all its members in step, to 2M steps, once.
eval writes <folder>/<victim>.json (the protocol: eps 0.15 normalized, every step, 50 episodes) and
<victim>_paper.json (raw eps 0.15 at p 0.3, the same episodes). table writes results/tables/robust_rl.md from the
even grid's files, or results/tables/robust_rl_reduced.md from the reduced grid's (--grid reduced).
"""
import argparse
import glob
import json
import os
import subprocess
import sys
import time

import torch

from robust_rl_table import still_falling  # the table marks what the rule leaves still falling

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)  # the project's modules, imported below
import adversary  # noqa: E402  (after the path above)
import episodes  # noqa: E402
import plumbing  # noqa: E402
FOLDERS = {"reduced": os.path.join(ROOT, "results", "robust_rl"), "even": os.path.join(ROOT, "results", "robust_rl",
                                                                                         "even")}
OUT = FOLDERS["reduced"]
RUNS = os.path.join(ROOT, "runs", "robust_rl")  # the groups' run folders, which a stopped group resumes from
# the published scans' learning rates for the victim's kind (configs/attack_*_halfcheetah_scan.py of ATLA_robust_RL)
LEARNING_RATES = {"recurrent": ["1e-3", "3e-3", "1e-2"], "feed-forward": ["3e-4", "1e-3", "3e-3"]}
# and one below that range, in its own group (against the released ATLA-PPO (LSTM) + SA, lr 3e-4 was the strongest)
BELOW = {"recurrent": "3e-4", "feed-forward": "1e-4"}
RS = {"rs_e0.05_l0.3": ["--kind", "rs", "--rs-eps", "0.05", "--rs-lambda", "0.3"],
      "rs_e0.1_l1": ["--kind", "rs", "--rs-eps", "0.1", "--rs-lambda", "1"],
      "rs_e0.2_l3": ["--kind", "rs", "--rs-eps", "0.2", "--rs-lambda", "3"]}
# the reduced grid: group -> adversary.py flags (a flag given several values makes the group's members)
REDUCED = {
    "sa-rl": ["--kind", "sa-rl", "--learning-rate", "3e-4", "1e-3", "--victim-actions", "sample", "mean"],
    "pa-ad_lr3e-4": ["--kind", "pa-ad", "--learning-rate", "3e-4"],
    **RS,
    "sa-rl_kappa3": ["--kind", "sa-rl", "--learning-rate", "3e-4", "--victim-actions", "mean", "--kappa", "3"],
    "sa-rl_lr3e-4_mean_2M": ["--kind", "sa-rl", "--learning-rate", "3e-4", "--victim-actions", "mean",
                             "--total-timesteps", "2000000"],
    "sa-rl_lr3e-4_mean_2M_seed2": ["--kind", "sa-rl", "--learning-rate", "3e-4", "--victim-actions", "mean",
                                   "--total-timesteps", "2000000", "--seed", "2"],
}
EXTRA = ("sa-rl_lr3e-4_mean_2M", "sa-rl_lr3e-4_mean_2M_seed2")  # a longer budget, run on TRIDENT seed 1 only
PAPER_ATTACKS = ["none", "fgsm", "random", "critic", "pgd", "mad"]
# the convergence rule: an adversary whose victim's return still falls (robust_rl_table.still_falling: by more than 5%
# of the natural return over its last 10% of steps) trains on to TRAIN_ON steps (its whole group, in step), once
TRAIN_ON = 2_000_000


def victim_name(path):
    return os.path.splitext(os.path.basename(path))[0]


def victim_kind(path):
    """(recurrent or feed-forward, whether it has a detection head): what the grid's learning rates and its
    detector-aware configurations depend on."""
    agent = episodes.load(path)[0]
    recurrent = any(isinstance(module, torch.nn.LSTM) for module in agent.modules())
    return "recurrent" if recurrent else "feed-forward", hasattr(agent, "detect")


def even_grid(kind, detector):
    """The even grid of one victim: 6 blind SA-RL configurations (the published learning rates for its kind x the
    victim's action mode while it trains: sampling, as published, or its mean, as it is evaluated), each trained
    twice (adversary seeds 1 and 2: one run of a configuration is one draw from a wide distribution), and the same
    12 detector-aware (kappa 3) for a victim with a detector, in one process of K = 12 or 24; the same at one lower
    learning rate (K = 4 or 8); PA-AD at the two lower published learning rates, twice each, in one process; robust
    Sarsa's 3 settings."""
    lrs, seeds = LEARNING_RATES[kind], ["--seed", "1", "2"]
    modes = ["--victim-actions", "sample", "mean", *seeds, *(["--kappa", "0", "3"] if detector else [])]
    return {"sa-rl": ["--kind", "sa-rl", "--learning-rate", *lrs, *modes],
            f"sa-rl_lr{BELOW[kind]}": ["--kind", "sa-rl", "--learning-rate", BELOW[kind], *modes],
            "pa-ad": ["--kind", "pa-ad", "--learning-rate", *lrs[:2], *seeds], **RS}


def grid(name, victim):
    """group -> adversary.py flags for this victim: the reduced grid (its detector-aware group only for a victim
    with a detector; its EXTRA groups are trained when named by --groups), or the even one."""
    kind, detector = victim_kind(victim)
    if name == "even":
        return even_grid(kind, detector)
    return {group: flags for group, flags in REDUCED.items() if detector or "kappa" not in group}


def members(group, flags):
    """The configuration names of a group's adversaries, in adversary.py's order: the group's name when it has one,
    else <group>_<label> (sampling, the published mode, left out of the name: sa-rl_lr3e-4_mean, sa-rl_lr1e-3)."""
    configurations = adversary.configurations(plumbing.parse_args(adversary.Args, ["--victim", "v.pt", *flags]))
    if len(configurations) == 1:
        return [group]
    return [f"{group}_{label}".replace("_sample", "") for label, _ in configurations]


def adversary_path(victim, config, folder=OUT):
    return os.path.join(folder, "adversaries", f"{victim_name(victim)}__{config}.pt")


def strip(source, target):
    """The finished adversary without its resume state: what is committed."""
    checkpoint = torch.load(source, weights_only=True)
    checkpoint["resume"] = None
    torch.save(checkpoint, f"{target}.tmp")
    os.replace(f"{target}.tmp", target)


def train(victims, grid_name, groups, jobs):
    """Each victim's groups, --jobs processes at a time (one core each): a group runs when one of its adversaries is
    missing, from its run folder's checkpoint if it has one."""
    folder = FOLDERS[grid_name]
    os.makedirs(os.path.join(folder, "adversaries"), exist_ok=True)
    queue, trained_on = [], set()  # queue: (victim, group, flags, configs, a budget to train on to or None)
    for victim in victims:
        for group, flags in grid(grid_name, victim).items():
            configs = members(group, flags)
            chosen = group in groups if groups else group not in EXTRA
            paths = [adversary_path(victim, c, folder) for c in configs]
            if chosen and not all(os.path.isfile(p) for p in paths):
                queue.append((victim, group, flags, configs, None))
            elif chosen and grid_name == "even" and to_train_on(victim, folder, configs, [
                    torch.load(p, weights_only=True) for p in paths]):
                if glob.glob(os.path.join(RUNS, grid_name, f"{victim_name(victim)}__{group}", "*", "**", "run.pt"),
                             recursive=True):
                    queue.append((victim, group, flags, configs, TRAIN_ON))
                    trained_on.add((victim, group))
                else:
                    print(f"cannot train {victim_name(victim)} {group} on: its run folder is gone", flush=True)
    running = []
    while queue or running:
        while queue and len(running) < jobs:
            victim, group, flags, configs, budget = queue.pop(0)
            run_dir = os.path.join(RUNS, grid_name, f"{victim_name(victim)}__{group}")
            existing = sorted(glob.glob(os.path.join(run_dir, "*", "**", "adversary.pt"), recursive=True),
                              key=os.path.getmtime)[-1:]
            command = [sys.executable, os.path.join(ROOT, "adversary.py"), "--threads", "1"]
            command += ["--resume", existing[0], *(["--total-timesteps", str(budget)] if budget else [])] if existing \
                else ["--victim", victim, *flags, "--output-dir", run_dir]
            log = open(os.path.join(folder, "adversaries", f"{victim_name(victim)}__{group}.log"), "a")
            print(f"start {victim_name(victim)} {group} ({len(configs)} adversaries)", flush=True)
            running.append((victim, group, flags, configs, run_dir, time.time(),
                            subprocess.Popen(command, stdout=log, stderr=log)))
        time.sleep(5)
        for job in list(running):
            victim, group, flags, configs, run_dir, started, proc = job
            if proc.poll() is None:
                continue
            running.remove(job)
            if proc.returncode != 0:  # the grid goes on; a rerun tries this one again
                print(f"FAILED {victim_name(victim)} {group} (exit {proc.returncode}; see its .log)", flush=True)
                continue
            run = max(glob.glob(os.path.join(run_dir, "*", "")), key=os.path.getmtime)  # the run that finished
            done = [os.path.join(run, "adversary.pt")] if len(configs) == 1 else \
                [os.path.join(run, label, "adversary.pt") for label, _ in group_labels(run)]
            finished = [torch.load(path, weights_only=True) for path in done]
            if grid_name == "even" and (victim, group) not in trained_on and to_train_on(victim, folder, configs,
                                                                                           finished):
                trained_on.add((victim, group))  # once
                queue.insert(0, (victim, group, flags, configs, TRAIN_ON))
                continue
            for config, path, checkpoint in zip(configs, done, finished):  # committed: each at its last budget
                target = adversary_path(victim, config, folder)
                if not os.path.isfile(target) or \
                        torch.load(target, weights_only=True)["global_step"] < checkpoint["global_step"]:
                    strip(path, target)
                    os.replace(os.path.join(os.path.dirname(path), "curve.png"), target.replace(".pt", ".png"))
            print(f"done {victim_name(victim)} {group} in {(time.time() - started) / 60:.1f} min", flush=True)


def natural_return(victim, folder):
    """The victim's mean clean return over 10 episodes (eval.py, written once to <folder>/natural/<victim>.json)."""
    out = os.path.join(folder, "natural", f"{victim_name(victim)}.json")
    if not os.path.isfile(out):
        os.makedirs(os.path.dirname(out), exist_ok=True)
        subprocess.run([sys.executable, os.path.join(ROOT, "eval.py"), victim, "--attack", "none", "--episodes", "10",
                        "--workers", "1", "--no-progress", "--json", out], check=True, capture_output=True, cwd=ROOT)
    with open(out) as f:
        return json.load(f)["checkpoints"][0]["results"][0]["mean"]


def to_train_on(victim, folder, configs, checkpoints):
    """The convergence rule for one group's adversaries (PPO kinds, below TRAIN_ON steps): True, with one line,
    if any of them is still falling."""
    if checkpoints[0]["kind"] == "rs" or min(c["global_step"] for c in checkpoints) >= TRAIN_ON:
        return False
    natural = natural_return(victim, folder)
    falling = [config for config, c in zip(configs, checkpoints) if still_falling(c["curve"], natural)[0]]
    if falling:
        print(f"train on {victim_name(victim)} to {TRAIN_ON} steps, the group of {' '.join(falling)}: still "
              "falling", flush=True)
    return bool(falling)


def group_labels(run):
    """(label, flags) of each member of a finished run, from its run state."""
    args = torch.load(os.path.join(run, adversary.RUN_STATE), weights_only=True)["args"]
    return adversary.configurations(adversary.Args(**args))


def evaluate(victims, workers, folder=OUT):
    for victim in victims:
        name = victim_name(victim)
        adversaries = sorted(glob.glob(os.path.join(folder, "adversaries", f"{name}__*.pt")))
        runs = {f"{name}.json": ["--protocol", "robust-rl", "--adversary", *adversaries],
                f"{name}_paper.json": ["--attack", *PAPER_ATTACKS, "--eps", "0.15", "--attack-space", "raw",
                                       "--p-attack", "0.3", "--episodes", "50"]}
        for out, flags in runs.items():
            command = [sys.executable, os.path.join(ROOT, "eval.py"), os.path.relpath(victim, ROOT), *flags,
                       "--workers", str(workers), "--no-progress", "--json", os.path.join(folder, out)]
            started = time.time()
            with open(os.path.join(folder, out.replace(".json", ".log")), "w") as log:
                log.write(" ".join(os.path.relpath(c, ROOT) if os.path.isabs(c) else c for c in command) + "\n")
                log.flush()
                code = subprocess.call(command, stdout=log, stderr=log, cwd=ROOT)
            print(f"{out}: exit {code} in {(time.time() - started) / 60:.1f} min", flush=True)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("step", choices=["train", "eval", "table"])
    parser.add_argument("victims", nargs="*")
    parser.add_argument("--grid", choices=list(FOLDERS), default="even")
    parser.add_argument("--groups", nargs="+", help="only these groups of the grid (default: all)")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    for victim in args.victims:
        if not os.path.isfile(victim):
            sys.exit(f"robust_rl.py: error: {victim}: no such file")
    if args.step == "train":
        train([os.path.abspath(v) for v in args.victims], args.grid, args.groups, args.jobs)
    elif args.step == "eval":
        evaluate([os.path.abspath(v) for v in args.victims], args.workers, FOLDERS[args.grid])
    else:
        from robust_rl_table import even_main, main

        even_main() if args.grid == "even" else main()
