"""Micro-benchmarks behind the speed choices in the README (one rollout step, the env stack).

    python benchmarks/step_micro.py [--threads 2] [--json results/step_micro.json]

Times, on 8 HalfCheetah-v5 envs: the autograd FGSM reference against the written-out fast path (and a
plain nn.LSTM step) and against the C rollout kernel (statistics, fast path, actor mean and the draw in
one call, beside the same in PyTorch); one update minibatch (16 sequences x 32 steps) with nn.LSTM and
with LSTMSequence, the LSTM's forward and backward alone (both ways) and one head-sized matmul
(512 x 256 x 256); one vector-env step with per-env Python wrappers, with the batched vector wrappers
TRIDENT uses, bare, and asynchronous.
"""
import argparse
import json
import os
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from trident_ppo_lstm import Agent, LSTMSequence, RolloutKernel, attack_and_step, evaluate_sequences, fgsm_attack, load_kernels, make_envs  # noqa: E402

NUM_ENVS = 8


def per_call_us(fn, n):
    for _ in range(max(n // 20, 5)):
        fn()
    start = time.perf_counter()
    for _ in range(n):
        fn()
    return 1e6 * (time.perf_counter() - start) / n


def per_env_wrappers():
    env = gym.wrappers.RecordEpisodeStatistics(gym.make("HalfCheetah-v5"))
    env = gym.wrappers.NormalizeReward(env, gamma=0.99)
    return gym.wrappers.TransformReward(env, lambda r: np.clip(r, -10, 10))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.distributions.Distribution.set_default_validate_args(False)
    agent = Agent(17, 6, 256)
    agent.update_obs_rms(torch.randn(1000, 17) * 3)
    obs, state = torch.randn(NUM_ENVS, 17) * 3, (torch.randn(1, NUM_ENVS, 256), torch.randn(1, NUM_ENVS, 256))
    start, mask = torch.zeros(NUM_ENVS), torch.tensor([1, 0, 0, 1, 0, 1, 0, 0], dtype=torch.bool)
    results = {}

    def autograd_step():
        attacked = fgsm_attack(agent, obs, state, start, 0.15, mask)
        with torch.no_grad():
            agent.step_lstm(agent.normalize(attacked), state, start)

    with torch.no_grad():
        results["fgsm_autograd_us"] = per_call_us(lambda: fgsm_attack(agent, obs, state, start, 0.15, mask), 2000)
        results["nn_lstm_one_step_us"] = per_call_us(lambda: agent.step_lstm(agent.normalize(obs), state, start), 2000)
        results["fgsm_autograd_plus_lstm_step_us"] = per_call_us(autograd_step, 2000)
        results["attack_and_step_us"] = per_call_us(lambda: attack_and_step(agent, obs, state, start, 0.15, mask), 2000)
        results["attack_and_step_plus_actor_mean_us"] = per_call_us(lambda: agent.actor_mean(attack_and_step(agent, obs, state, start, 0.15, mask)[3]), 2000)
        std = agent.actor_logstd.exp().expand(NUM_ENVS, 6)

        def pytorch_rollout_step():  # what the C kernel replaces: statistics, fast path, actor mean, the draw
            agent.update_obs_rms(obs)
            return torch.normal(agent.actor_mean(attack_and_step(agent, obs, state, start, 0.15, mask)[3]), std)

        results["pytorch_rollout_step_us"] = per_call_us(pytorch_rollout_step, 2000)
        try:
            kernels = load_kernels()
        except (OSError, subprocess.CalledProcessError) as e:
            kernels = None
            print(f"step_micro.py: the C kernels cannot be built ({type(e).__name__}); their timings are left out", file=sys.stderr)
        else:
            kernel = RolloutKernel(kernels, agent, NUM_ENVS, 0.15, "raw")  # the same, in one C call
            kernel.prepare()
            results["rollout_kernel_c_us"] = per_call_us(lambda: kernel.step(obs, state, start, mask, torch.randn(NUM_ENVS, 6)), 2000)

    seq_obs, seq_starts, seq_actions = torch.randn(32, 16, 17), torch.zeros(32, 16), torch.randn(32, 16, 6)
    optimizer = torch.optim.Adam(agent.parameters(), lr=1e-5, eps=1e-5, fused=True)

    def minibatch():
        features, logprob, entropy, value = evaluate_sequences(agent, seq_obs, seq_starts, seq_actions)
        _, _, logits = agent.detect(features[:-1].detach(), seq_obs[1:])
        loss = logprob.mean() + value.mean() + logits.mean() + entropy.mean()
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(agent.parameters(), 0.5, foreach=True)
        optimizer.step()

    results["update_minibatch_us"] = per_call_us(minibatch, 50)
    if kernels is not None:  # the same minibatch with the LSTM through LSTMSequence (--update-kernel c)
        agent.lstm_kernels = kernels
        results["update_minibatch_c_lstm_us"] = per_call_us(minibatch, 50)
        agent.lstm_kernels = None

    lstm_init = (torch.randn(1, 16, 256), torch.randn(1, 16, 256))

    def lstm_forward_backward():  # the minibatch's nn.LSTM alone (oneDNN), forward and backward
        agent.lstm(seq_obs, lstm_init)[0].sum().backward()

    results["update_lstm_fwd_bwd_us"] = per_call_us(lstm_forward_backward, 50)
    if kernels is not None:
        lstm = agent.lstm

        def lstm_sequence_forward_backward():  # the same through LSTMSequence
            LSTMSequence.apply(kernels, seq_obs, *lstm_init, lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0).sum().backward()

        results["update_lstm_sequence_c_fwd_bwd_us"] = per_call_us(lstm_sequence_forward_backward, 50)
    a, b = torch.randn(512, 256), torch.randn(256, 256)
    results["matmul_512x256x256_us"] = per_call_us(lambda: a @ b, 500)  # one head layer over the minibatch

    rng = np.random.default_rng(0)
    actions = [rng.uniform(-1, 1, (NUM_ENVS, 6)).astype(np.float32) for _ in range(2000)]
    same_step = gym.vector.AutoresetMode.SAME_STEP
    stacks = {
        "env_bare_sync_us": lambda: gym.vector.SyncVectorEnv([lambda: gym.make("HalfCheetah-v5") for _ in range(NUM_ENVS)], autoreset_mode=same_step),
        "env_per_env_wrappers_us": lambda: gym.vector.SyncVectorEnv([per_env_wrappers for _ in range(NUM_ENVS)], autoreset_mode=same_step),
        "env_make_envs_vector_wrappers_us": lambda: make_envs("HalfCheetah-v5", NUM_ENVS, 0.99),
        "env_bare_async_us": lambda: gym.vector.AsyncVectorEnv([lambda: gym.make("HalfCheetah-v5") for _ in range(NUM_ENVS)], autoreset_mode=same_step),
    }
    for name, build in stacks.items():
        envs = build()
        envs.reset(seed=0)
        it = iter(actions * 2)
        results[name] = per_call_us(lambda: envs.step(next(it)), 1500)
        envs.close()

    for name, us in results.items():
        print(f"{name:36s} {us:9.1f} us")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump({"threads": args.threads, "num_envs": NUM_ENVS, "us": results}, f, indent=1)


if __name__ == "__main__":
    main()
