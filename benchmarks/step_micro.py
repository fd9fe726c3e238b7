"""Micro-timings behind accel/'s two pieces: one rollout step and one update minibatch, readable against accel.

    python benchmarks/step_micro.py [--threads 2] [--json results/speed/step_micro.json]

The rollout step: the script's rollout_step (statistics, autograd FGSM, LSTM step, Normal draw) against
accel.RolloutStep (one C call), 8 envs, hidden 256, 3 of 8 envs attacked. The minibatch: the forward and
backward of 16 sequences of 32 steps through the script's Agent.unroll (a step loop) against
accel.fused_unroll (one nn.LSTM call), with two episode starts inside. Per-call microseconds, after warm-up.
"""
import argparse
import json
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import accel  # noqa: E402
from trident_ppo_lstm import Agent, evaluate_sequences, rollout_step  # noqa: E402

NUM_ENVS, OBS_DIM, ACT_DIM, HIDDEN = 8, 17, 6, 256


def per_call_us(fn, n):
    for _ in range(max(n // 20, 5)):
        fn()
    start = time.perf_counter()
    for _ in range(n):
        fn()
    return 1e6 * (time.perf_counter() - start) / n


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.distributions.Distribution.set_default_validate_args(False)
    agent = Agent(OBS_DIM, ACT_DIM, HIDDEN)
    agent.update_obs_rms(torch.randn(1000, OBS_DIM) * 3)
    obs, state = torch.randn(NUM_ENVS, OBS_DIM) * 3, agent.zero_state(NUM_ENVS)
    start, mask = torch.zeros(NUM_ENVS), torch.tensor([1, 0, 0, 1, 0, 1, 0, 0], dtype=torch.bool)
    results = {"threads": args.threads}
    results["rollout_step_readable_us"] = per_call_us(
        lambda: rollout_step(agent, obs, state, start, mask, 0.15, "raw"), 2000)
    c_step = accel.RolloutStep(accel.load_library(), agent, NUM_ENVS, 0.15, "raw")
    results["rollout_step_c_us"] = per_call_us(lambda: c_step(agent, obs, state, start, mask, 0.15, "raw"), 2000)

    T, B = 32, 16
    seq_obs, seq_starts, seq_actions = torch.randn(T, B, OBS_DIM), torch.zeros(T, B), torch.randn(T, B, ACT_DIM)
    seq_starts[10, 3] = seq_starts[20, 9] = 1
    init = agent.zero_state(B)
    for name, unroll in (("readable", Agent.unroll), ("fused", accel.fused_unroll)):
        def minibatch():
            sequences = (seq_obs, seq_starts, seq_actions, init)
            features, logprob, entropy, value = evaluate_sequences(agent, unroll, *sequences)
            agent.zero_grad()
            (logprob.mean() + value.pow(2).mean() + entropy.mean()).backward()

        results[f"minibatch_{name}_unroll_us"] = per_call_us(minibatch, 100)
    for key, value in results.items():
        print(f"{key:32s} {value:10.1f}")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
