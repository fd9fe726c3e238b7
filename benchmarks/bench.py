"""Side-by-side training speed on HalfCheetah-v5: TRIDENT against SB3 PPO and sb3-contrib RecurrentPPO.

    python benchmarks/bench.py                      # 16,384 steps each, 2 threads, 3 rounds
    python benchmarks/bench.py --repeats 5 --json results/speed/benchmark.json --main /tmp/main_checkout

One invocation runs, one after another, each in its own process, for the same env steps and threads:
random-action stepping of the vector env TRIDENT steps (make_envs: the floor) and of the bare
SyncVectorEnv under it; TRIDENT at the reference geometry (8 envs x 256 steps, minibatches of 512
samples, 10 epochs) and at its own defaults, with FGSM at p_attack 0.3 and detection on: the accelerated
defaults (--accel auto), the readable path (--accel off), each accel piece alone (TRIDENT_ACCEL_PIECES),
and, with --main, the trident_ppo_lstm.py of another checkout (an older commit, to compare against);
SB3 PPO and RecurrentPPO (LSTM 256) at the reference geometry. SPS is end to end: env steps / wall-clock
of the training loop (envs built, imports done). The entries run in rounds (every entry once per round)
and each figure is the median over its rounds, so a noisy minute hurts one sample of every entry rather
than all samples of one. Compare the ratios of one run, never absolute numbers across runs.
"""
import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV_ID = "HalfCheetah-v5"
NUM_ENVS, NUM_STEPS, BATCH, EPOCHS = 8, 256, 512, 10  # the reference geometry
REFERENCE_FLAGS = ["--num-envs", "8", "--num-steps", "256", "--num-minibatches", "4", "--update-epochs", "10"]


def run_random(steps, threads, bare=False):
    """The floor: random actions through the vector env TRIDENT steps (make_envs: SyncVectorEnv with the
    batched episode-statistics and reward-scaling wrappers), or through the bare SyncVectorEnv."""
    import gymnasium as gym
    import numpy as np

    if bare:
        envs = gym.vector.SyncVectorEnv([lambda: gym.make(ENV_ID) for _ in range(NUM_ENVS)],
                                        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    else:
        sys.path.insert(0, ROOT)
        from trident_ppo_lstm import make_envs

        envs = make_envs(ENV_ID, NUM_ENVS, 0.99)
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    act_dim = envs.single_action_space.shape[0]
    start = time.perf_counter()
    for _ in range(steps // NUM_ENVS):
        envs.step(rng.uniform(-1, 1, size=(NUM_ENVS, act_dim)).astype(np.float32))
    return {"sps": steps / (time.perf_counter() - start)}


def run_sb3(steps, threads, recurrent):
    import torch
    from stable_baselines3.common.env_util import make_vec_env

    torch.set_num_threads(threads)
    env = make_vec_env(ENV_ID, n_envs=NUM_ENVS, seed=0)
    common = dict(n_steps=NUM_STEPS, batch_size=BATCH, n_epochs=EPOCHS, device="cpu", seed=0, verbose=0)
    if recurrent:
        from sb3_contrib import RecurrentPPO

        model = RecurrentPPO("MlpLstmPolicy", env, policy_kwargs=dict(lstm_hidden_size=256), **common)
    else:
        from stable_baselines3 import PPO

        model = PPO("MlpPolicy", env, **common)
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    return {"sps": model.num_timesteps / (time.perf_counter() - start)}


def run_trident(steps, threads, reference, flags=(), pieces=None, script=None):
    flags = (REFERENCE_FLAGS if reference else []) + list(flags) + [
        "--total-timesteps", str(steps), "--threads", str(threads), "--no-track", "--no-save-model"]
    env = {**os.environ, **({"TRIDENT_ACCEL_PIECES": pieces} if pieces is not None else {})}
    script = script or os.path.join(ROOT, "trident_ppo_lstm.py")
    with tempfile.TemporaryDirectory() as cwd:  # the run's tensorboard events go there, not into the checkout
        out = subprocess.run([sys.executable, script, *flags], capture_output=True, text=True, check=True, cwd=cwd,
                             env=env)
    sps = int(re.findall(r"SPS (\d+)", out.stdout)[-1])
    if "phase seconds:" in out.stdout:  # scripts before the readable rewrite: per-phase timers
        phases = dict((k, float(v)) for k, v in re.findall(r"(\w+) ([0-9.]+)", out.stdout.split("phase seconds:")[-1]))
        total = phases.pop("total")
        rollout = sum(phases.get(k, 0.0) for k in ("env", "forward", "fgsm"))
        seconds = {"rollout": rollout, "update": phases.get("update", 0.0)}
    else:
        seconds = dict((k, float(v)) for k, v in re.findall(r"(\w+) ([0-9.]+)", out.stdout.split("seconds:")[-1]))
        total = seconds.pop("total")
    return {"sps": sps, "rollout_sps": steps / seconds["rollout"], "phase_seconds": seconds, "total_seconds": total,
            "flags": flags, "accel": out.stderr.strip().splitlines()[-1:] or [""]}


def child(name, steps, threads, main_checkout=None):
    if name in ("random", "random_bare"):
        return run_random(steps, threads, bare=(name == "random_bare"))
    if name == "sb3_ppo":
        return run_sb3(steps, threads, recurrent=False)
    if name == "recurrent_ppo":
        return run_sb3(steps, threads, recurrent=True)
    if name == "trident_main":
        return run_trident(steps, threads, False, script=os.path.join(main_checkout, "trident_ppo_lstm.py"))
    if name == "trident_main_reference":
        return run_trident(steps, threads, True, script=os.path.join(main_checkout, "trident_ppo_lstm.py"))
    if name == "trident_readable":
        return run_trident(steps, threads, False, flags=["--accel", "off"])
    if name == "trident_readable_reference":
        return run_trident(steps, threads, True, flags=["--accel", "off"])
    if name == "trident_step_only":
        return run_trident(steps, threads, False, pieces="rollout_step")
    if name == "trident_unroll_only":
        return run_trident(steps, threads, False, pieces="unroll")
    return run_trident(steps, threads, reference=(name == "trident_reference"))


ENTRIES = ["random", "random_bare", "trident_reference", "trident_default", "trident_readable",
           "trident_readable_reference", "trident_step_only", "trident_unroll_only", "trident_main",
           "trident_main_reference", "sb3_ppo", "recurrent_ppo"]
MAIN_ENTRIES = ("trident_main", "trident_main_reference")
LABELS = {
    "random": "random actions, TRIDENT's vector env (floor)",
    "random_bare": "random actions, bare SyncVectorEnv",
    "trident_reference": "TRIDENT accelerated, reference geometry",
    "trident_default": "TRIDENT accelerated, its defaults",
    "trident_readable": "TRIDENT readable (--accel off), defaults",
    "trident_readable_reference": "TRIDENT readable (--accel off), reference geometry",
    "trident_step_only": "TRIDENT, defaults, accel C rollout step only",
    "trident_unroll_only": "TRIDENT, defaults, accel fused unroll only",
    "trident_main": "TRIDENT of --main checkout, defaults",
    "trident_main_reference": "TRIDENT of --main checkout, reference geometry",
    "sb3_ppo": "SB3 PPO MlpPolicy, reference geometry",
    "recurrent_ppo": "sb3-contrib RecurrentPPO lstm 256, reference geometry",
}
TRIDENTS = [name for name in ENTRIES if name.startswith("trident")]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=16384, help="env steps per entry (a multiple of 2048)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads for every entry")
    parser.add_argument("--only", nargs="+", choices=ENTRIES, default=None,
                        help="entries to run (default: all; the --main entries only with --main)")
    parser.add_argument("--main", help="a checkout of another commit whose trident_ppo_lstm.py to run beside")
    parser.add_argument("--repeats", type=int, default=3, help="rounds; each figure is the median over them")
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--child", choices=ENTRIES, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.steps < 2048 or args.steps % 2048:
        parser.error(f"--steps must be a positive multiple of 2048 (one rollout at both geometries), got {args.steps}")
    if args.threads < 1 or args.repeats < 1:
        parser.error(f"--threads and --repeats must be >= 1, got {args.threads} and {args.repeats}")
    if args.child:
        print(json.dumps(child(args.child, args.steps, args.threads, args.main)))
        return
    if args.only is None:
        args.only = [name for name in ENTRIES if args.main or name not in MAIN_ENTRIES]
    if any(name in MAIN_ENTRIES for name in args.only) and not args.main:
        parser.error("the trident_main entries need --main CHECKOUT")

    samples = {name: [] for name in args.only}
    for round_ in range(args.repeats):
        for name in args.only:
            command = [sys.executable, __file__, "--child", name, "--steps", str(args.steps),
                       "--threads", str(args.threads)] + (["--main", args.main] if args.main else [])
            proc = subprocess.run(command, capture_output=True, text=True)
            if proc.returncode != 0:
                why = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else proc.returncode
                sys.exit(f"bench.py: {name} failed: {why}")
            samples[name].append(json.loads(proc.stdout.strip().splitlines()[-1]))
            sps = samples[name][-1]["sps"]
            print(f"round {round_ + 1}/{args.repeats} {LABELS[name]:58s} {sps:8.0f} SPS", flush=True)
    results = {}
    for name, runs in samples.items():  # the median run of each entry, with every sample's SPS beside it
        median = sorted(runs, key=lambda r: r["sps"])[(len(runs) - 1) // 2]
        sps_samples = [r["sps"] for r in runs]
        results[name] = {**median, "sps": statistics.median(sps_samples), "sps_samples": sps_samples}
    print()
    for name, r in results.items():
        print(f"{LABELS[name]:58s} {r['sps']:8.0f} SPS (median of {', '.join(f'{x:.0f}' for x in r['sps_samples'])})")

    print(f"\nsteps {args.steps} per entry, {args.threads} threads, {args.repeats} rounds, {os.cpu_count()} cores")
    for trident in TRIDENTS:
        if trident not in results:
            continue
        r = results[trident]
        for peer in ("recurrent_ppo", "sb3_ppo"):
            if peer in results:
                print(f"{trident} / {peer}: {r['sps'] / results[peer]['sps']:.2f}x")
        for floor in ("random", "random_bare"):
            if floor in results:
                ratio = r["rollout_sps"] / results[floor]["sps"]
                print(f"{trident} rollout SPS {r['rollout_sps']:.0f} = {ratio:.2f} x {LABELS[floor]}")
        total = sum(r["phase_seconds"].values())
        print(f"{trident} time: " + ", ".join(f"{k} {100 * v / total:.0f}%" for k, v in r["phase_seconds"].items()))
    for a, b in (("trident_default", "trident_readable"), ("trident_default", "trident_main"),
                 ("trident_reference", "trident_readable_reference"), ("trident_reference", "trident_main_reference"),
                 ("trident_step_only", "trident_readable"), ("trident_unroll_only", "trident_readable"),
                 ("trident_default", "trident_step_only"), ("trident_default", "trident_unroll_only")):
        if a in results and b in results:
            print(f"{a} / {b}: {results[a]['sps'] / results[b]['sps']:.2f}x")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump({"steps": args.steps, "threads": args.threads, "repeats": args.repeats,
                       "cpu_count": os.cpu_count(), "main": args.main, "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
