"""How well can a per-step detector tell eval.py's `random` attack from its `gaussian` sensor noise?

    python experiments/noise_bound.py --json results/evaluations/noise_bound.json

random: delta uniform in the eps box; gaussian: delta ~ N(0, noise_std^2) per dim, clipped to the box. Give the
detector the perturbation itself (a perfect prediction of the next observation), one step at a time. The
clipped noise puts mass on the box's faces (a coordinate exactly at +-eps: at noise_std = eps/2 about 55% of its
vectors have one), where the uniform attack has none: such a step is surely noise. Everywhere else the
likelihood ratio of the two is exp(sum_i delta_i^2 / (2 noise_std^2)) times a constant. So the Neyman-Pearson
test, the best there is for one step's perturbation, never flags a vector with a coordinate on a face and flags
the others when their energy sum_i (delta_i / eps)^2 is high. This prints its recall on `random` at each rate of
flagged noise steps, and beside it the energy test that ignores the faces (what a detector gets once any
prediction error blurs them). Both are bounds only for a memoryless test of the current step: a recurrent
detector that sees noise at every step and an attack at 30% of them could also tell noisy episodes from
attacked ones.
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
    on_a_face = (np.abs(noise) == 1.0).any(1)  # the clipped noise's atoms; the uniform attack never lands there
    score_noise = np.where(on_a_face, -np.inf, energy_noise)  # Neyman-Pearson: a face means noise
    rows = []
    print(f"noise vectors with a coordinate on the box's face: {100 * on_a_face.mean():.1f}%")
    for flagged_noise in (0.01, 0.05, 0.10, 0.20, 0.30, 0.50):
        best = np.quantile(score_noise, 1 - flagged_noise, method="higher")
        energy_only = np.quantile(energy_noise, 1 - flagged_noise)
        rows.append({"noise_flagged": flagged_noise, "random_recall": float((energy_attack > best).mean()),
                     "random_recall_energy_only": float((energy_attack > energy_only).mean())})
        print(f"noise steps flagged {100 * flagged_noise:4.0f}%: best recall on random "
              f"{100 * rows[-1]['random_recall']:.1f}% (the energy alone: "
              f"{100 * rows[-1]['random_recall_energy_only']:.1f}%)")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "noise_on_a_face": float(on_a_face.mean()), "curve": rows}, f, indent=1)
    return rows


if __name__ == "__main__":
    main(parse_args(None, Args, "noise_bound.py"))
