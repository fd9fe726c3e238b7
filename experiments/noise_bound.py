"""How well can any per-step detector tell eval.py's `random` attack from its `gaussian` sensor noise?

    python experiments/noise_bound.py --json results/detector/noise_bound.json

random: delta uniform in the eps box; gaussian: delta ~ N(0, noise_std^2) per dim, clipped to the box. Give the
detector the perturbation itself (a perfect prediction of the next observation). Inside the box the likelihood
ratio of the two is exp(sum_i delta_i^2 / (2 noise_std^2)) times a constant, so the best test flags when the energy
sum_i (delta_i / eps)^2 is high (Neyman-Pearson; the clipped noise's atoms at the box's faces are set aside: any
prediction error blurs them). This prints that test's recall on `random` at each rate of flagged noise steps: an
upper bound for the residual detector, which sees the perturbation through its prediction error.
"""
import json
import os
from dataclasses import dataclass
from typing import Optional

import numpy as np

from sweep import parse_args


@dataclass
class Args:
    obs_dim: int = 17
    """observation dimensions (HalfCheetah-v5: 17)"""
    noise_ratio: float = 0.5
    """noise_std / eps (eval.py's default noise_std = eps / 2)"""
    samples: int = 400_000
    """Monte Carlo draws per distribution"""
    seed: int = 0
    """numpy seed"""
    json: Optional[str] = None
    """write the curve to this file"""


def main(args):
    rng = np.random.default_rng(args.seed)
    uniform = rng.uniform(-1, 1, (args.samples, args.obs_dim))  # in units of eps
    noise = np.clip(rng.normal(0, args.noise_ratio, (args.samples, args.obs_dim)), -1, 1)
    energy_attack, energy_noise = (uniform**2).sum(1), (noise**2).sum(1)
    rows = []
    for flagged_noise in (0.01, 0.05, 0.10, 0.20, 0.30, 0.50):
        threshold = np.quantile(energy_noise, 1 - flagged_noise)
        rows.append({"noise_flagged": flagged_noise, "random_recall": float((energy_attack > threshold).mean())})
        recall = 100 * rows[-1]["random_recall"]
        print(f"noise steps flagged {100 * flagged_noise:4.0f}%: best recall on random {recall:.1f}%")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "curve": rows}, f, indent=1)
    return rows


if __name__ == "__main__":
    main(parse_args(None, Args, "noise_bound.py"))
