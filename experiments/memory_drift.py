"""Does a perturbation reach the agent through its memory? The LSTM's drift under an attack, and the attack's damage
split between the current input and the memory, on eval.py's episodes.

    python experiments/memory_drift.py CHECKPOINT --adversary ADVERSARY.pt --json out.json

Three runs of the same episodes (eval.py's seeds, blocks and deterministic actions), each attacked by the same
attack in the same ball (eps normalized, every step, as in --protocol robust-rl):

- attacked: the agent as eval.py runs it; its returns are eval.py's, to the bit.
- current input only: the agent acts on LSTM(perturbed s_t, clean memory), and its memory is carried forward from
  the clean observations, so no perturbation ever enters it.
- memory only: the agent acts on LSTM(clean s_t, memory), and its memory is carried forward from the perturbed
  observations, so the perturbation reaches it through nothing else.

Along the attacked run it also records how far the memory (h and c) drifts from the memory the same trajectory's
clean observations build, against how far one step's perturbation alone moves it (that step's perturbed input on the
clean memory), and the same for the action. A feed-forward agent has no memory: its drift is its one-step
effect, its "memory only" run is its clean run.
"""
import json
import os
import sys
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import adversary as adversary_py  # noqa: E402
import attacks  # noqa: E402
import episodes  # noqa: E402

MODES = ("attacked", "current input only", "memory only")
PROFILE_STEPS = (0, 1, 2, 5, 10, 20, 50, 100, 200, 500, 999)


@dataclass
class Args:
    checkpoint: tyro.conf.Positional[str]
    """a checkpoint eval.py reads (the victim)"""
    adversary: Optional[str] = None
    """an adversary.py checkpoint; without it, --attack"""
    attack: str = "random"
    """eval.py's attack when no --adversary is given"""
    eps: float = 0.15
    """the ball, in the agent's normalized units"""
    episodes: int = 50
    """episodes per run (eval.py's first N)"""
    seed: int = 1_000_000
    """eval.py's --seed: episode k is seeded seed + k"""
    block_size: int = 25
    """eval.py's --block-size"""
    max_steps: Optional[int] = None
    """cut episodes short (tests)"""
    json: Optional[str] = None
    """write the summary here"""


def action(agent, features):
    """The deterministic action the env receives (the policy mean, clipped to the Box)."""
    return agent.action_dist(features).mean.clamp(-1, 1)


def run_block(agent, env_id, attack, learned, radius, mode, block, block_size, episodes, seed, max_steps):
    """One block of episodes under `mode` (MODES). Returns (returns per live lane, per-step drift records)."""
    import gymnasium as gym

    lanes = [block * block_size + lane for lane in range(block_size)]
    live = [k < episodes for k in lanes]
    envs = [gym.make(env_id, **({"max_episode_steps": max_steps} if max_steps else {})) if alive else None
            for alive in live]
    low, high = next(e for e in envs if e).action_space.low, next(e for e in envs if e).action_space.high
    obs = torch.zeros(block_size, agent.obs_dim)
    for lane, k in enumerate(lanes):
        if live[lane]:
            obs[lane] = torch.as_tensor(envs[lane].reset(seed=seed + k)[0], dtype=torch.float32)
    generators = [torch.Generator().manual_seed(seed + k) for k in lanes]
    mask_rngs = [np.random.default_rng(seed + k) for k in lanes]  # eval.py draws p_attack (1 here) from these
    running, returns, drift = list(live), [0.0] * block_size, []
    memory, clean_memory = agent.zero_state(block_size), agent.zero_state(block_size)
    start = torch.ones(block_size)
    with torch.no_grad():
        while any(running):
            attacked = torch.tensor([run and mask_rngs[lane].random() < 1.0 for lane, run in enumerate(running)])
            state = clean_memory if mode == "current input only" else memory
            seen = attacks.attack_observation(attack, agent, obs, state, start, radius, attacked, generators,
                                              adversary=learned)
            seen_norm, clean_norm = agent.normalize(seen), agent.normalize(obs)
            h_seen, next_memory = agent.step_lstm(seen_norm, memory, start)  # the perturbation, into the memory
            h_clean, next_clean = agent.step_lstm(clean_norm, clean_memory, start)  # the clean trajectory's memory
            h_one, one_memory = agent.step_lstm(seen_norm, clean_memory, start)  # this step's perturbation alone
            if mode == "attacked":
                features, memory = h_seen, next_memory
                drift.append(dict(
                    alive=torch.tensor(running),
                    h=(h_seen - h_clean).norm(dim=1), h_one=(h_one - h_clean).norm(dim=1),
                    c=(next_memory[1][0] - next_clean[1][0]).norm(dim=1),
                    c_one=(one_memory[1][0] - next_clean[1][0]).norm(dim=1),
                    a=(action(agent, h_seen) - action(agent, h_clean)).norm(dim=1),
                    a_one=(action(agent, h_one) - action(agent, h_clean)).norm(dim=1), h_scale=h_clean.norm(dim=1)))
            elif mode == "current input only":
                features = h_one
            else:
                features, memory = agent.step_lstm(clean_norm, memory, start)[0], next_memory
            clean_memory = next_clean
            actions = agent.action_dist(features).mean.numpy()
            for lane in range(block_size):
                if running[lane]:
                    next_obs, reward, terminated, truncated, _ = envs[lane].step(np.clip(actions[lane], low, high))
                    obs[lane] = torch.as_tensor(next_obs, dtype=torch.float32)
                    returns[lane] += float(reward)
                    if terminated or truncated:
                        running[lane] = False
                        envs[lane].close()
            start = torch.zeros(block_size)
    return [r for r, alive in zip(returns, live) if alive], drift


def stacked(blocks, key):
    """(T, episodes): one record per step of every block, side by side; a block that ended early is padded."""
    steps = max(len(b) for b in blocks)
    pad = lambda b: [d[key] for d in b] + [torch.zeros_like(b[0][key])] * (steps - len(b))  # noqa: E731
    return torch.cat([torch.stack(pad(b)) for b in blocks], dim=1)


def summarize(blocks):
    """Means over live steps of every episode: the memory's drift and one step's effect, and their ratio."""
    alive = stacked(blocks, "alive")  # (T, episodes)
    out = {}
    for key in ("h", "h_one", "c", "c_one", "a", "a_one", "h_scale"):
        values = stacked(blocks, key)  # (T, episodes)
        out[key] = float(values[alive].mean())
        out[f"{key}_profile"] = {t: float(values[t][alive[t]].mean()) for t in PROFILE_STEPS if t < len(values)}
    for key in ("h", "c", "a"):
        out[f"{key}_ratio"] = out[key] / max(out[f"{key}_one"], 1e-12)
    return out


def main(args):
    for name, value in (("--episodes", args.episodes), ("--block-size", args.block_size)):
        if value < 1:
            episodes.fail(f"{name} must be >= 1, got {value}")
    if not 0 <= args.eps < float("inf"):
        episodes.fail(f"--eps must be a finite number >= 0, got {args.eps}")
    torch.set_num_threads(1)
    agent, checkpoint = episodes.load(args.checkpoint)
    learned = adversary_py.load_adversary(args.adversary, [(checkpoint["env_id"], agent.obs_dim, agent.act_dim)])[0] \
        if args.adversary else None
    attack = "adversary" if learned else args.attack
    radius, _ = attacks.attack_scale(agent, args.eps, None, "normalized")
    blocks = range((args.episodes + args.block_size - 1) // args.block_size)
    report = dict(checkpoint=args.checkpoint, algo=checkpoint["algo"], adversary=args.adversary, attack=attack,
                  eps=args.eps, episodes=args.episodes, seed=args.seed, block_size=args.block_size, runs={})
    drift = []
    for mode in MODES:
        returns = []
        for block in blocks:
            got, block_drift = run_block(agent, checkpoint["env_id"], attack, learned, radius, mode, block,
                                         args.block_size, args.episodes, args.seed, args.max_steps)
            returns += got
            drift += [block_drift] if mode == "attacked" else []
        report["runs"][mode] = dict(mean=float(np.mean(returns)), std=float(np.std(returns)), returns=returns)
        print(f"{mode}: return {np.mean(returns):.1f} ± {np.std(returns):.1f}", flush=True)
    report["drift"] = summarize(drift)
    d = report["drift"]
    print(f"memory drift |h - h_clean| {d['h']:.3f} vs one step's {d['h_one']:.3f} ({d['h_ratio']:.1f}x); "
          f"c {d['c_ratio']:.1f}x; action {d['a']:.3f} vs {d['a_one']:.3f} ({d['a_ratio']:.1f}x); "
          f"|h| {d['h_scale']:.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
    return report


if __name__ == "__main__":
    from sweep import parse_args  # a bad flag: one line, as every tool here gives

    main(parse_args(cls=Args, tool="memory_drift.py"))
