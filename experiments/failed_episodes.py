"""Look at failed evaluation episodes: replay them exactly (eval.py's seeding) and record the torso.

    python experiments/failed_episodes.py CHECKPOINT --attack none --episodes 192 17 --json out.json --png out.png

HalfCheetah-v5's observation holds the torso's pitch (index 1, radians, 0 upright) and its forward velocity
(index 8). A flip is the pitch passing +-pi/2: the cheetah lies on its back. The JSON has, per episode, its
return, whether and when it flipped, and the mean forward velocity before and after; the PNG plots pitch and
velocity over the episode.
"""
import json
import os
import sys
from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np
import tyro

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import attacks  # noqa: E402
import episodes  # noqa: E402

PITCH, VELOCITY = 1, 8


@dataclass
class Args:
    checkpoint: tyro.conf.Positional[str]
    """a checkpoint eval.py reads"""
    attack: str = "none"
    """the attack of the replayed episodes (eval.py's names)"""
    episodes: List[int] = field(default_factory=lambda: [0])
    """episode indices (episode k is seeded seed + k, as in eval.py)"""
    seed: int = 1_000_000
    """eval.py's --seed"""
    eps: Optional[float] = None
    """the attack's eps (default: the checkpoint's)"""
    block_size: int = 25
    """eval.py's --block-size (episodes are replayed in the lane eval.py ran them in)"""
    json: Optional[str] = None
    """write the per-episode summary here"""
    png: Optional[str] = None
    """plot pitch and forward velocity of each episode here"""


def describe(run):
    obs = np.stack(run["observations"])  # (length, obs_dim)
    pitch, velocity = obs[:, PITCH], obs[:, VELOCITY]
    flipped = np.flatnonzero(np.abs(pitch) > np.pi / 2)
    at = int(flipped[0]) if len(flipped) else None
    return {
        "return": run["ret"], "length": run["length"], "flipped": at is not None, "flip_step": at,
        "steps_on_back": int(len(flipped)), "max_abs_pitch": float(np.abs(pitch).max()),
        "velocity_before": float(velocity[:at].mean()) if at else float(velocity.mean()),
        "velocity_after": float(velocity[at:].mean()) if at is not None else None,
    }, pitch, velocity


def main(args):
    agent, ckpt = episodes.load(args.checkpoint)
    eps = ckpt["args"]["eps"] if args.eps is None else args.eps
    rows, traces = [], []
    radius, noise = attacks.attack_scale(agent, eps, eps / 2, ckpt["args"]["attack_space"])
    setting = episodes.Setting(env_id=ckpt["env_id"], kind=args.attack, seed=args.seed, radius=radius,
                               p_attack=ckpt["args"]["p_attack"], noise=noise, record=True)
    for k in args.episodes:  # episode k in its own lane of its own block: the very episode eval.py ran
        run = episodes.run_episodes(agent, setting, k + 1, args.block_size, indices=[k], progress=False)[0]
        row, pitch, velocity = describe(run)
        rows.append({"episode": k, **row})
        traces.append((k, pitch, velocity))
        print(json.dumps(rows[-1]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"checkpoint": args.checkpoint, "attack": args.attack, "seed": args.seed, "eps": eps,
                       "episodes": rows}, f, indent=1)
    if args.png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
        for (k, pitch, velocity), row in zip(traces, rows):
            label = f"episode {k}: return {row['return']:.0f}"
            top.plot(pitch, label=label, lw=0.8)
            bottom.plot(velocity, lw=0.8)
        for y in (np.pi / 2, -np.pi / 2):
            top.axhline(y, color="grey", ls="--", lw=0.8)
        top.set_ylabel("torso pitch (rad)")
        bottom.set_ylabel("forward velocity (m/s)")
        bottom.set_xlabel("step")
        top.legend(fontsize=7)
        path = os.path.abspath(args.checkpoint)  # a sweep job's checkpoint is named by its job folder
        name = os.path.basename(path.split(f"{os.sep}runs{os.sep}")[0]) if f"{os.sep}runs{os.sep}" in path else \
            os.path.basename(path)
        top.set_title(f"{name}, attack {args.attack}")
        fig.tight_layout()
        fig.savefig(args.png, dpi=110)


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from sweep import parse_args

    main(parse_args(cls=Args, tool="failed_episodes.py"))
