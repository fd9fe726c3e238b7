"""The learned adversary's training speed, side by side with the same Stable-Baselines3 PPO on HalfCheetah alone.

    python benchmarks/adversary_speed.py --steps 200000 --json results/adversary_speed.json

Both runs are one process and one torch thread, with adversary.py's PPO settings (16 envs x 128 steps, 10 epochs of
32 minibatches, a 64-64 tanh MLP). The peer learns HalfCheetah itself on 16 plain envs (SB3's DummyVecEnv); the
adversary learns against the victim, whose batched forward (and, for TRIDENT, LSTM) runs inside every env step. The
ratio is the victim's cost; the projected minutes are for adversary.py's default 1M steps. Nothing else should run
on the machine meanwhile.
"""
import argparse
import json
import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VICTIMS = ["paper_trident_ppo_lstm_seed1_2M.pt", "sb3_seed1_1M.pt"]
PEER = """
import sys, time, torch, torch.nn as nn
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
torch.set_num_threads(1)
env = make_vec_env("HalfCheetah-v5", n_envs=16, seed=0)
model = PPO("MlpPolicy", env, n_steps=128, batch_size=64, n_epochs=10, device="cpu", seed=0,
            policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=nn.Tanh))
start = time.perf_counter()
model.learn(int(sys.argv[1]))
print(time.perf_counter() - start)
"""


def timed(command):
    start = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True, cwd=ROOT)
    if result.returncode != 0:
        sys.exit(f"adversary_speed.py: error: {' '.join(command)}: {result.stderr.strip().splitlines()[-1:]}")
    return time.perf_counter() - start, result.stdout


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--json")
    args = parser.parse_args()
    seconds, out = timed([sys.executable, "-c", PEER, str(args.steps)])
    learn = float(out.strip().splitlines()[-1])
    report = {"steps": args.steps, "peer": {"what": "SB3 PPO on HalfCheetah-v5 alone", "seconds": seconds,
                                            "learn_seconds": learn, "sps": args.steps / learn}, "adversaries": []}
    print(f"peer: SB3 PPO alone {args.steps / learn:.0f} SPS", flush=True)
    for victim in VICTIMS:
        command = [sys.executable, "adversary.py", "--victim", os.path.join("results", "checkpoints", victim),
                   "--total-timesteps", str(args.steps), "--calibration-episodes", "0", "--checkpoint-every", "0",
                   "--output-dir", os.path.join("runs", "adversary_speed")]
        seconds, out = timed(command)
        sps = int(out.split(" SPS ")[1].split()[0])
        report["adversaries"].append({"victim": victim, "command": command[1:], "seconds": seconds, "sps": sps,
                                      "vs_peer": sps / report["peer"]["sps"], "projected_1M_minutes": 1e6 / sps / 60})
        print(f"sa-rl vs {victim}: {sps} SPS ({sps / report['peer']['sps']:.2f}x the peer), 1M steps in "
              f"{1e6 / sps / 60:.1f} min", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
