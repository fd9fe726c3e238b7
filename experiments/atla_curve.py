"""trident_atla.py's training curve: the return of the episodes its co-trained adversary attacks at every step, and
of the clean episodes, per iteration (the last 10 episodes of each kind), from the adversary.pt a run writes.

    python experiments/atla_curve.py runs/<run>/adversary.pt --png docs/trident_atla_curve.png
"""
import argparse
import os
import sys

import numpy as np
import torch

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("adversary", help="the adversary.pt beside a trident_atla run's trident.pt")
    parser.add_argument("--png", required=True)
    args = parser.parse_args()
    try:
        checkpoint = torch.load(args.adversary, map_location="cpu", weights_only=True)
        curve = checkpoint["curve"]
        steps, attacked, clean = (np.asarray(curve[k], dtype=float) for k in
                                  ("step", "return_under_adversary", "clean_return"))
    except Exception as e:
        sys.exit(f"atla_curve.py: error: {args.adversary}: not a trident_atla adversary.pt ({type(e).__name__})")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(steps / 1e6, clean, label="clean episodes", color="tab:green")
    ax.plot(steps / 1e6, attacked, label="under the co-trained adversary (every step)", color="tab:red")
    ax.set_xlabel("env steps (millions, both phases)")
    ax.set_ylabel("episode return (last 10)")
    ax.set_title(f"trident_atla.py, seed {checkpoint['args'].get('seed')}: {checkpoint['global_step']:,} steps",
                 fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(args.png)), exist_ok=True)
    fig.savefig(args.png, dpi=110)
    print(f"wrote {args.png}")
