"""Evaluate checkpoints clean and under a suite of observation attacks, with full detection metrics.

    python eval.py runs/<run>/trident.pt                       # the paper's Table 1 (FGSM and clean)
    python eval.py a.pt b.pt --attack fgsm pgd mad random gaussian none --json results/table.json

Protocol (paper 5.4, 6.3): deterministic action (the policy mean), LSTM state reset at each episode
start, eps / p_attack / attack space from the checkpoint's training args unless given, fixed evaluation
seeds distinct from training seeds. Detection is logged, never used to change actions.

Each checkpoint is rebuilt by its own script's `load_agent` (dispatch on the recorded algo). The agent
eval drives has: normalize(obs_raw), zero_state(n), step_lstm(obs_norm, state, episode_start) ->
(features, state), get_value(features), action_dist(features), and, if it has a detector,
detect(prev_features, obs_norm) -> (obs_pred, residual, logit).
"""
import importlib
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from typing import List, Literal, Optional

import numpy as np
import torch
import tyro

# algo recorded in a checkpoint -> the script that defines its Agent and load_agent
SCRIPTS = {"trident_ppo_lstm": "trident_ppo_lstm", "ff_ablation": "ff_ablation", "nodetect_ablation": "nodetect_ablation"}
ATTACKS = ("fgsm", "pgd", "mad", "random", "gaussian", "none")


@dataclass
class Args:
    checkpoints: tyro.conf.Positional[List[str]] = field(default_factory=list)
    """checkpoint files"""
    attack: List[Literal["fgsm", "pgd", "mad", "random", "gaussian", "none"]] = field(default_factory=lambda: ["fgsm", "none"])
    """attacks to evaluate, one row each (fgsm: the training attack; none: clean)"""
    episodes: int = 100
    """episodes per (checkpoint, attack)"""
    eps: Optional[float] = None
    """attack bound (default: the checkpoint's training eps)"""
    p_attack: Optional[float] = None
    """probability that a step is attacked (default: the checkpoint's training p_attack)"""
    attack_space: Optional[Literal["raw", "normalized"]] = None
    """units of eps (default: the checkpoint's training attack space)"""
    attack_steps: int = 10
    """k, the number of steps of pgd and mad (step size eps/k)"""
    noise_std: Optional[float] = None
    """std of the gaussian sensor noise (default eps/2; clipped to the eps ball; applied at every step, labelled clean)"""
    num_envs: int = 20
    """episodes run side by side in one vector env"""
    seed: int = 1_000_000
    """evaluation seed; env i is reset with seed + i (training seeds are small integers)"""
    threads: int = 1
    """torch intra-op threads"""
    json: Optional[str] = None
    """write every number, per-episode returns included, to this file"""
    progress: bool = True
    """show a progress bar"""


def fail(message):
    print(f"eval.py: error: {message}", file=sys.stderr)
    sys.exit(2)


def load(path):
    """(agent, checkpoint) for any checkpoint this project writes; one clear line on a bad file."""
    if not os.path.isfile(path):
        fail(f"{path}: no such file")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        fail(f"{path}: not a readable torch checkpoint ({type(e).__name__}: {str(e).splitlines()[0][:120]})")
    if not isinstance(checkpoint, dict) or "algo" not in checkpoint:
        fail(f"{path}: not a checkpoint of this project (no 'algo' recorded)")
    algo = checkpoint["algo"]
    if algo not in SCRIPTS:
        fail(f"{path}: unknown algo {algo!r} (known: {', '.join(SCRIPTS)})")
    try:
        module = importlib.import_module(SCRIPTS[algo])
    except ModuleNotFoundError:
        fail(f"{path}: algo {algo!r} needs {SCRIPTS[algo]}.py, which is not in this project")
    try:
        agent, checkpoint = module.load_agent(path)
    except Exception as e:
        fail(f"{path}: cannot rebuild the {algo} agent ({type(e).__name__}: {str(e).splitlines()[0][:120]})")
    return agent, checkpoint


# ---- attacks: each returns obs_raw + delta with |delta_i| <= radius_i, on the envs in mask only ----
# radius is eps per dimension (raw space) or eps * sqrt(Var[s]) (normalized space). The LSTM state is
# read, never advanced.


def _value(agent, obs_raw, state, start):
    return agent.get_value(agent.step_lstm(agent.normalize(obs_raw), state, start)[0])


def _grad(objective, obs):
    return torch.autograd.grad(objective.sum(), obs)[0]


def attack_observation(kind, agent, obs_raw, state, start, radius, mask, steps=10, noise_std=None, generator=None):
    """Alg. 1 l.7-8 (fgsm) and the extra attacks of eval. obs_raw (B, obs_dim), mask (B,) bool."""
    if kind == "none" or not mask.any():
        return obs_raw
    idx = mask.nonzero().squeeze(1)
    obs, st, sta = obs_raw[idx], (state[0][:, idx], state[1][:, idx]), start[idx]
    if kind == "random":
        delta = (torch.rand(obs.shape, generator=generator) * 2 - 1) * radius
    elif kind == "gaussian":
        delta = torch.clamp(torch.randn(obs.shape, generator=generator) * noise_std, -radius, radius)
    elif kind == "fgsm":
        with torch.enable_grad():
            x = obs.clone().requires_grad_(True)
            delta = radius * _grad(-_value(agent, x, st, sta), x).sign()
    elif kind in ("pgd", "mad"):
        with torch.no_grad():
            clean_dist = agent.action_dist(agent.step_lstm(agent.normalize(obs), st, sta)[0])
        delta = (torch.rand(obs.shape, generator=generator) * 2 - 1) * radius  # random start in the ball
        for _ in range(steps):
            with torch.enable_grad():
                x = (obs + delta).requires_grad_(True)
                if kind == "pgd":  # lower V
                    objective = -_value(agent, x, st, sta)
                else:  # mad: push the action distribution away from the clean one
                    adv_dist = agent.action_dist(agent.step_lstm(agent.normalize(x), st, sta)[0])
                    objective = torch.distributions.kl_divergence(clean_dist, adv_dist).sum(-1)
                grad = _grad(objective, x)
            delta = torch.max(torch.min(delta + radius / steps * grad.sign(), radius), -radius)  # project back
    else:
        raise ValueError(f"unknown attack {kind!r}")
    attacked = obs_raw.clone()
    attacked[idx] = obs + delta
    return attacked


# ---- detection metrics ----


def _ratio(num, den):
    return num / den if den > 0 else None  # None: undefined (JSON null), never 0


def detection_metrics(labels, scores, episode_starts=None, threshold=0.5):
    """labels (n,) in {0, 1}, scores (n,) = P(attacked), over the steps where the detector is defined.
    episode_starts (n,) marks each episode's first scored step (for the delay). Undefined -> None."""
    from sklearn.metrics import roc_auc_score, roc_curve

    labels, scores = np.asarray(labels, dtype=np.int64), np.asarray(scores, dtype=np.float64)
    flags = scores > threshold
    tp, fp = int(np.sum(flags & (labels == 1))), int(np.sum(flags & (labels == 0)))
    tn, fn = int(np.sum(~flags & (labels == 0))), int(np.sum(~flags & (labels == 1)))
    precision, recall = _ratio(tp, tp + fp), _ratio(tp, tp + fn)
    f1 = None if precision is None or recall is None else (0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall))
    both = tp + fn > 0 and fp + tn > 0
    auc = float(roc_auc_score(labels, scores)) if both else None
    tpr_at = {}
    if both:
        fpr_curve, tpr_curve, _ = roc_curve(labels, scores)
        for target in (0.01, 0.05):
            tpr_at[target] = float(tpr_curve[fpr_curve <= target].max())
    # detection delay: for each run of consecutive attacked steps, steps from its first to its first flag
    delays, missed = [], 0
    starts = np.zeros(len(labels), bool) if episode_starts is None else np.asarray(episode_starts, bool)
    t = 0
    while t < len(labels):
        if labels[t] == 1:
            end = t + 1
            while end < len(labels) and labels[end] == 1 and not starts[end]:
                end += 1
            hits = np.nonzero(flags[t:end])[0]
            if len(hits):
                delays.append(int(hits[0]))
            else:
                missed += 1
            t = end
        else:
            t += 1
    return {
        "steps": int(len(labels)), "attacked_steps": tp + fn, "tp": tp, "fp": fp, "tn": tn, "fn": fn,
        "accuracy": _ratio(tp + tn, len(labels)), "precision": precision, "recall": recall, "f1": f1,
        "false_positive_rate": _ratio(fp, fp + tn), "roc_auc": auc,
        "tpr_at_1pct_fpr": tpr_at.get(0.01), "tpr_at_5pct_fpr": tpr_at.get(0.05),
        "attack_runs": len(delays) + missed, "mean_detection_delay": float(np.mean(delays)) if delays else None,
        "missed_attack_runs": missed,
    }


# ---- one (checkpoint, attack) evaluation ----


def evaluate(agent, env_id, kind, episodes, eps, p_attack, attack_space, steps, noise_std, num_envs, seed, progress=True):
    import gymnasium as gym
    from tqdm import tqdm

    num_envs = min(num_envs, episodes)
    envs = gym.vector.SyncVectorEnv(
        [lambda: gym.wrappers.RecordEpisodeStatistics(gym.make(env_id)) for _ in range(num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    low, high = envs.single_action_space.low, envs.single_action_space.high
    has_detector = hasattr(agent, "detect")
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)
    if attack_space == "normalized":
        radius = eps * torch.sqrt(agent.obs_var + 1e-8)
    else:
        radius = torch.full((agent.obs_dim,), float(eps))
    p = 1.0 if kind == "gaussian" else p_attack  # sensor noise is always there, and it is not an attack

    obs_np, _ = envs.reset(seed=[seed + i for i in range(num_envs)])
    obs = torch.as_tensor(obs_np, dtype=torch.float32)
    start = torch.ones(num_envs)
    state = agent.zero_state(num_envs)
    prev_features = None
    returns, lengths = [], []
    per_env = [dict(labels=[], scores=[], starts=[]) for _ in range(num_envs)]
    episode_logs = []
    bar = tqdm(total=episodes, desc=f"{kind:>8}", disable=not progress, leave=False)
    started = time.time()
    with torch.no_grad():
        while len(returns) < episodes:
            mask = torch.from_numpy(rng.random(num_envs) < p) if kind != "none" else torch.zeros(num_envs, dtype=torch.bool)
            obs_seen = attack_observation(kind, agent, obs, state, start, radius, mask, steps, noise_std, generator)
            obs_norm = agent.normalize(obs_seen)
            if has_detector and prev_features is not None:
                _, _, logit = agent.detect(prev_features, obs_norm)
                score = torch.sigmoid(logit)
                label = mask & (kind != "gaussian")
                for e in range(num_envs):
                    if not start[e]:  # no Phi_{t-1} at an episode's first step
                        log = per_env[e]
                        log["starts"].append(len(log["labels"]) == 0)
                        log["labels"].append(int(label[e]))
                        log["scores"].append(float(score[e]))
            features, state = agent.step_lstm(obs_norm, state, start)
            action = agent.action_dist(features).mean  # deterministic: the policy mean
            prev_features = features
            obs_np, _, terminations, truncations, infos = envs.step(np.clip(action.numpy(), low, high))
            obs = torch.as_tensor(obs_np, dtype=torch.float32)
            done = np.logical_or(terminations, truncations)
            start = torch.as_tensor(done, dtype=torch.float32)
            for e in np.nonzero(done)[0]:
                if len(returns) < episodes:
                    returns.append(float(infos["final_info"]["episode"]["r"][e]))
                    lengths.append(int(infos["final_info"]["episode"]["l"][e]))
                    episode_logs.append(per_env[e])
                    bar.update(1)
                per_env[e] = dict(labels=[], scores=[], starts=[])
    bar.close()
    envs.close()
    seconds = time.time() - started
    returns_np = np.array(returns)
    result = {
        "attack": kind, "eps": eps, "p_attack": p, "attack_space": attack_space,
        "attack_steps": steps if kind in ("pgd", "mad") else None, "noise_std": noise_std if kind == "gaussian" else None,
        "episodes": episodes, "seed": seed, "seconds": seconds,
        "mean": float(returns_np.mean()), "std": float(returns_np.std()),
        "best": float(returns_np.max()), "worst": float(returns_np.min()),
        "returns": returns, "lengths": lengths, "detection": None,
    }
    if has_detector:
        cat = lambda key: np.concatenate([np.asarray(log[key]) for log in episode_logs]) if episode_logs else np.zeros(0)
        result["detection"] = detection_metrics(cat("labels"), cat("scores"), cat("starts"))
    return result


def fmt(x, pct=False):
    if x is None:
        return "undef"
    return f"{100 * x:.2f}%" if pct else f"{x:.2f}"


def print_tables(report):
    rows = [(c["path"], r) for c in report["checkpoints"] for r in c["results"]]
    print("\n| checkpoint | setting | mean ± std | best | worst | detection acc. |")
    print("| --- | --- | --- | --- | --- | --- |")
    for path, r in rows:
        setting = "Clean" if r["attack"] == "none" else f"Attacked ({r['attack']})"
        acc = fmt(r["detection"]["accuracy"], True) if r["detection"] else "-"
        print(f"| {path} | {setting} | {r['mean']:.2f} ± {r['std']:.2f} | {r['best']:.2f} | {r['worst']:.2f} | {acc} |")
    if any(r["detection"] for _, r in rows):
        print("\n| checkpoint | setting | precision | recall | F1 | FPR | ROC-AUC | TPR@1%FPR | TPR@5%FPR | delay (steps) | missed runs |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for path, r in rows:
            d = r["detection"]
            if d:
                print(f"| {path} | {r['attack']} | {fmt(d['precision'], True)} | {fmt(d['recall'], True)} | {fmt(d['f1'], True)} | "
                      f"{fmt(d['false_positive_rate'], True)} | {fmt(d['roc_auc'])} | {fmt(d['tpr_at_1pct_fpr'], True)} | "
                      f"{fmt(d['tpr_at_5pct_fpr'], True)} | {fmt(d['mean_detection_delay'])} | {d['missed_attack_runs']}/{d['attack_runs']} |")


def main(args):
    if not args.checkpoints:
        fail("give at least one checkpoint file")
    if args.episodes < 1 or args.num_envs < 1 or args.attack_steps < 1 or args.threads < 1:
        fail("--episodes, --num-envs, --attack-steps and --threads must be >= 1")
    if args.eps is not None and not (math.isfinite(args.eps) and args.eps >= 0):
        fail(f"--eps must be a finite number >= 0, got {args.eps}")
    if args.p_attack is not None and not 0 <= args.p_attack <= 1:
        fail(f"--p-attack must be in [0, 1], got {args.p_attack}")
    if args.noise_std is not None and not (math.isfinite(args.noise_std) and args.noise_std >= 0):
        fail(f"--noise-std must be >= 0, got {args.noise_std}")
    torch.set_num_threads(args.threads)
    torch.distributions.Distribution.set_default_validate_args(False)
    loaded = [(path, *load(path)) for path in args.checkpoints]  # every file checked before any episode runs
    report = {"eval_args": asdict(args), "checkpoints": []}
    for path, agent, checkpoint in loaded:
        train = checkpoint.get("args", {})
        eps = args.eps if args.eps is not None else train.get("eps", 0.15)
        p_attack = args.p_attack if args.p_attack is not None else train.get("p_attack", 0.3)
        space = args.attack_space or train.get("attack_space", "raw")
        noise_std = args.noise_std if args.noise_std is not None else eps / 2
        entry = {"path": path, "algo": checkpoint["algo"], "env_id": checkpoint["env_id"],
                 "global_step": checkpoint.get("global_step"), "train_seed": train.get("seed"), "results": []}
        for kind in args.attack:
            r = evaluate(agent, checkpoint["env_id"], kind, args.episodes, eps, p_attack, space, args.attack_steps,
                         noise_std, args.num_envs, args.seed, args.progress)
            entry["results"].append(r)
            acc = r["detection"]["accuracy"] if r["detection"] else None
            print(f"{path} {kind}: return {r['mean']:.1f} ± {r['std']:.1f}, detection acc. {fmt(acc, True)}, "
                  f"{r['episodes']} episodes in {r['seconds']:.0f} s", flush=True)
        report["checkpoints"].append(entry)
    print_tables(report)
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        tmp = f"{args.json}.tmp"
        with open(tmp, "w") as f:
            json.dump(report, f, indent=1)
        os.replace(tmp, args.json)
        print(f"\nwrote {args.json}")
    return report


if __name__ == "__main__":
    main(tyro.cli(Args))
