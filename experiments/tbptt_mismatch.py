"""How far is the TBPTT recompute from the policy that acted? (the --tbptt-init choice)

    python experiments/tbptt_mismatch.py runs/<run>/trident.pt [--steps 512] \
        [--json results/evaluations/tbptt_mismatch.json]

Rolls a trained agent out as training does (8 envs, FGSM at its training eps and p_attack, sampled
actions, full-history LSTM state), then recomputes the action distribution over the same
observations cut into sequences of T_seq steps, each started from a zero state (Alg. 1 l.19 read
literally) or from the rollout's stored state. Prints the mean squared z-score of the sampled actions
under each recompute: 1 means the recompute is the acting policy; more means the PPO ratio compares
against a different policy.
"""
import argparse
import json
import os
import sys

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from trident_ppo_lstm import fgsm_attack, load_agent  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--steps", type=int, default=512, help="rollout length per env (a multiple of 256)")
    parser.add_argument("--seq-lens", type=int, nargs="+", default=[8, 32, 64, 256])
    parser.add_argument("--json")
    args = parser.parse_args()
    if args.steps < 256 or args.steps % 256 or any(args.steps % L for L in args.seq_lens):
        parser.error("--steps must be a multiple of 256 and of every --seq-lens value")
    torch.set_num_threads(1)
    agent, checkpoint = load_agent(args.checkpoint)
    train = checkpoint["args"]
    num_envs = 8
    envs = gym.vector.SyncVectorEnv([lambda: gym.make(checkpoint["env_id"]) for _ in range(num_envs)],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    obs_np, _ = envs.reset(seed=12345)
    obs, start, state = torch.as_tensor(obs_np, dtype=torch.float32), torch.ones(num_envs), agent.zero_state(num_envs)
    rng = np.random.default_rng(0)
    seen, actions, starts, states = [], [], [], []
    for _ in range(args.steps):
        mask = torch.from_numpy(rng.random(num_envs) < train["p_attack"])
        attacked = fgsm_attack(agent, obs, state, start, train["eps"], mask, train["attack_space"])
        states.append(state)
        with torch.no_grad():
            obs_norm = agent.normalize(attacked)
            features, state = agent.step_lstm(obs_norm, state, start)
            action = agent.action_dist(features).sample()
        seen.append(obs_norm), actions.append(action), starts.append(start)
        obs_np, _, term, trunc, _ = envs.step(np.clip(action.numpy(), -1, 1))
        obs, start = torch.as_tensor(obs_np, dtype=torch.float32), torch.as_tensor(term | trunc, dtype=torch.float32)
    seen, actions, starts = torch.stack(seen), torch.stack(actions), torch.stack(starts)  # (steps, num_envs, ...)

    report = {"checkpoint": args.checkpoint, "global_step": checkpoint["global_step"], "steps": args.steps,
              "seq_len": {}}
    print(f"{args.checkpoint} (trained {checkpoint['global_step']} steps): mean z^2 of the sampled actions")
    for L in [*args.seq_lens, args.steps]:
        def seq(x):  # (steps, num_envs, ...) -> (L, num_sequences, ...)
            return x.reshape(args.steps // L, L, num_envs, *x.shape[2:]).transpose(0, 1).reshape(L, -1, *x.shape[2:])
        chunk_starts = [k * L for k in range(args.steps // L)]
        # (h, c) at each chunk's start
        stored = tuple(torch.cat([states[s][i] for s in chunk_starts], 1) for i in (0, 1))
        row = {}
        with torch.no_grad():
            for init_name, init in (("zero", agent.zero_state(stored[0].shape[1])), ("stored", stored)):
                dist = agent.action_dist(agent.unroll(seq(seen), seq(starts), init))
                row[init_name] = float((((seq(actions) - dist.mean) / dist.stddev) ** 2).mean())
        report["seq_len"][L] = row
        label = f"T_seq {L}" + (" (one unroll of the whole rollout)" if L == args.steps else "")
        print(f"  {label:42s} zero-state {row['zero']:.3f}   stored-state {row['stored']:.3f}")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
