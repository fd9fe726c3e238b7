"""How far each gradient attack lowers the critic's value on a trained agent's own states.

    python experiments/attack_strength.py results/checkpoints/trident_ppo_lstm_seed1_2M.pt \
        --json results/evaluations/strong_pgd/attack_strength_seed1.json

The states: every 5th step of clean episodes (eval.py's seeds 1,000,000 + k, the policy mean), with the LSTM
state the agent had there. At each state every attack perturbs the observation once (eps and attack space from
the checkpoint), and the drop V(s) - V(s_hat) is measured with the agent's own step. The attacks: eval.py's fgsm,
pgd (Madry: best iterate, steps of 2.5 eps/k) and critic (eps/k steps from a U(+-eps/10) start, last
iterate), and the former pgd (k steps of eps/k from a uniform start in the ball, last iterate; eval.py's
before commit 004144c, and still trident_mixture.py's training pgd), taken from trident_mixture.perturb.
"""
import argparse
import json
import os
import sys

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import attacks  # noqa: E402
import episodes  # noqa: E402
import trident_mixture  # noqa: E402


def states(agent, env_id, episodes, steps, every, seed):
    import gymnasium as gym

    obs_rows, h_rows, c_rows = [], [], []
    for k in range(episodes):
        env = gym.make(env_id)
        obs, _ = env.reset(seed=seed + k)
        state = agent.zero_state(1)
        with torch.no_grad():
            for t in range(steps):
                x = torch.as_tensor(obs, dtype=torch.float32)[None]
                if t % every == every - 1:
                    obs_rows.append(x)
                    h_rows.append(state[0])
                    c_rows.append(state[1])
                features, state = agent.step_lstm(agent.normalize(x), state, torch.full((1,), float(t == 0)))
                obs, *_ = env.step(agent.action_dist(features).mean[0].numpy())
        env.close()
    return torch.cat(obs_rows), (torch.cat(h_rows, 1), torch.cat(c_rows, 1))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=250, help="steps of each episode (every 5th is a state)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    if args.episodes < 1 or args.steps < 5:
        sys.exit("attack_strength.py: error: --episodes must be >= 1 and --steps >= 5")
    torch.set_num_threads(1)
    agent, checkpoint = episodes.load(args.checkpoint)
    train = checkpoint["args"]
    obs, state = states(agent, checkpoint["env_id"], args.episodes, args.steps, 5, 1_000_000)
    start = torch.zeros(obs.shape[0])
    radius = attacks.attack_scale(agent, train.get("eps", 0.15), None, train.get("attack_space", "raw"))[0]

    def value(x):
        with torch.no_grad():
            return agent.get_value(agent.step_lstm(agent.normalize(x), state, start)[0])

    clean = value(obs)
    seen = {kind: attacks.attack_observation(kind, agent, obs, state, start, radius) for kind in
            ("fgsm", "pgd", "critic")}
    if hasattr(agent, "lstm") and hasattr(trident_mixture.Agent, "step_lstm_cell"):
        agent.step_lstm_cell = trident_mixture.Agent.step_lstm_cell.__get__(agent)  # the cell perturb steps with
        seen["former pgd"] = trident_mixture.perturb(agent, obs, state, start, radius.expand_as(obs),
                                                     ["pgd"] * obs.shape[0], 10, np.random.default_rng(0))
    report = {"checkpoint": args.checkpoint, "states": int(obs.shape[0]), "eps": train.get("eps", 0.15),
              "attack_space": train.get("attack_space", "raw"), "mean_value_drop": {}, "at_the_box_edge": {}}
    for kind, x in seen.items():
        drop = (clean - value(x)).mean().item()
        edge = ((x - obs).abs() >= radius - 1e-6).float().mean().item()
        report["mean_value_drop"][kind], report["at_the_box_edge"][kind] = drop, edge
        print(f"{kind:>10}: V lowered by {drop:.4f} on average over {obs.shape[0]} states; "
              f"{100 * edge:.1f}% of the coordinates at the box's edge")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
