"""Evaluate checkpoints clean and under a suite of observation attacks, with full detection metrics.

    python eval.py runs/<run>/trident.pt                       # the paper's Table 1 (FGSM, clean), 200 episodes
    python eval.py a.pt b.pt --attack fgsm pgd mad random gaussian adaptive none --json results/table.json
    python eval.py a.pt --eps 0.05 0.1 0.15 0.2                # one row per eps: return and detection against eps
    python eval.py a.pt --attack fgsm pgd none --correct project    # act on a repaired observation where flagged

Protocol (paper 5.4, 6.3): deterministic action (the policy mean), LSTM state reset at each episode
start, eps / p_attack / attack space from the checkpoint's training args unless given. Detection is
logged, never used to change actions (unless --correct). Episode k is reset with seed --seed + k and draws its
attack mask and noise from generators seeded with the same number, and the agent steps each episode alone (a batch
of one: batched matmuls round differently with the batch size), so an episode's numbers depend on
nothing but its index: not on --num-envs, nor on which episode ends first. The episode set is always
indices 0..N-1. The detector's threshold: logit 0 (P = 0.5, the paper's) for accuracy, precision, recall;
`calibrated` is the threshold that flags --calibration-fpr of the steps of clean episodes (with sensor noise
under --calibration-noise) from a separate seed range (--calibration-seed), deployable because it never sees
the test episodes; `oracle_*` are TPR at 1%/5% FPR with the threshold picked on the test episodes themselves
(an upper bound).

Each checkpoint is rebuilt by its own script's `load_agent` (dispatch on the recorded algo). The agent
eval drives must have:
    obs_dim, act_dim, obs_var (the normalizer's running variance, (obs_dim,)), normalize(obs_raw) -> obs_norm,
    zero_state(n) -> state, step_lstm(obs_norm, state, episode_start) -> (features, state),
    get_value(features) -> (n,), action_dist(features) -> a torch Distribution whose .mean is the action,
and, if it has a detector, detect(prev_features, obs_norm) -> (obs_pred, residual, logit); --correct needs a
detector that predicts (a `predictor`: TRIDENT's g_phi), whose obs_pred it repairs a flagged step with.
A feed-forward agent gives a state it ignores. The checkpoint must record algo, env_id and args.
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
SCRIPTS = {name: name for name in ("trident_ppo_lstm", "ff_ablation", "nodetect_ablation", "sb3_baseline",
                                    "trident_mixture")}
ATTACKS = ("fgsm", "pgd", "mad", "random", "gaussian", "adaptive", "none")


@dataclass
class Args:
    checkpoints: tyro.conf.Positional[List[str]] = field(default_factory=list)
    """checkpoint files"""
    attack: List[Literal["fgsm", "pgd", "mad", "random", "gaussian", "adaptive", "none"]] = field(
        default_factory=lambda: ["fgsm", "none"])
    """attacks, one row each (fgsm: the training attack; adaptive: PGD that also keeps the detector quiet; none)"""
    episodes: int = 200
    """episodes per (checkpoint, attack, eps): the paper's 200"""
    eps: Optional[List[float]] = None
    """attack bound(s), one row each (default: the checkpoint's training eps)"""
    p_attack: Optional[float] = None
    """probability that a step is attacked (default: the checkpoint's training p_attack)"""
    attack_space: Optional[Literal["raw", "normalized"]] = None
    """units of eps and --noise-std (default: the checkpoint's training attack space)"""
    attack_steps: int = 10
    """k, the number of steps of pgd, mad and adaptive (step size eps/k)"""
    kappa: float = 1.0
    """adaptive: weight of the detector penalty, maximise -V - kappa * max(0, logit - calibrated threshold)"""
    correct: Literal["none", "predict", "project"] = "none"
    """repair a step the detector flags (logit above the calibrated threshold, else 0) before the agent acts on it
    (paper 8.1): predict: act on the detector's prediction s_hat_t instead; project: on s_hat_t moved into the eps
    ball around what arrived (the true observation lies in that ball); none: act on what arrived (the paper)"""
    noise_std: Optional[float] = None
    """gaussian sensor noise std, in the units of eps (--attack-space; default eps/2), clipped to the eps ball,
    at every step, labelled clean"""
    calibration_episodes: int = 20
    """clean episodes (seeds --calibration-seed + k) that set the calibrated threshold; 0: no calibration"""
    calibration_fpr: float = 0.01
    """false-positive rate the calibrated threshold gives on the calibration episodes"""
    calibration_noise: bool = False
    """calibrate on clean episodes with gaussian sensor noise (--noise-std) at every step, the threshold a
    deployment with noisy sensors would set (one --eps: the noise is clipped to its ball)"""
    num_envs: int = 8
    """episodes stepped side by side (each is computed alone, so no number depends on this)"""
    seed: int = 1_000_000
    """episode k is seeded with seed + k (training seeds are small integers)"""
    calibration_seed: int = 2_000_000
    """calibration episode k is seeded with calibration_seed + k"""
    threads: int = 1
    """torch intra-op threads"""
    json: Optional[str] = None
    """write every number, per-episode returns included, to this file"""
    progress: bool = True
    """show a progress bar"""


def fail(message):
    print(f"eval.py: error: {message}", file=sys.stderr)
    sys.exit(2)


def first_line(error):
    return (str(error).splitlines() or [""])[0][:120]


def load(path):
    """(agent, checkpoint) for any checkpoint this project writes; one clear line on a bad file."""
    if not os.path.isfile(path):
        fail(f"{path}: no such file")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        fail(f"{path}: not a readable torch checkpoint ({type(e).__name__}: {first_line(e)})")
    if not isinstance(checkpoint, dict) or "algo" not in checkpoint:
        fail(f"{path}: not a checkpoint of this project (no 'algo' recorded)")
    algo = checkpoint["algo"]
    if algo not in SCRIPTS:
        fail(f"{path}: unknown algo {algo!r} (known: {', '.join(SCRIPTS)})")
    for key in ("env_id", "args"):
        if key not in checkpoint:
            fail(f"{path}: the checkpoint records no {key!r}")
    try:
        module = importlib.import_module(SCRIPTS[algo])
    except ModuleNotFoundError:
        fail(f"{path}: algo {algo!r} needs {SCRIPTS[algo]}.py, which is not in this project")
    try:
        agent, checkpoint = module.load_agent(path)
    except Exception as e:
        fail(f"{path}: cannot rebuild the {algo} agent ({type(e).__name__}: {first_line(e)})")
    if not all(torch.isfinite(t).all() for t in agent.state_dict().values() if t.is_floating_point()):
        fail(f"{path}: the checkpoint holds non-finite (nan or inf) weights or statistics")
    import gymnasium as gym

    try:
        env = gym.make(checkpoint["env_id"])
    except Exception as e:
        fail(f"{path}: env {checkpoint['env_id']!r} cannot be made ({type(e).__name__})")
    obs_shape, act_shape = env.observation_space.shape, getattr(env.action_space, "shape", None)
    env.close()
    if obs_shape != (agent.obs_dim,):
        fail(f"{path}: the agent takes {agent.obs_dim} observation dims, {checkpoint['env_id']} gives {obs_shape}")
    if act_shape != (agent.act_dim,):
        fail(f"{path}: the agent gives {agent.act_dim} action dims, {checkpoint['env_id']} takes {act_shape}")
    return agent, checkpoint


# ---- attacks: each returns obs_raw + delta with |delta_i| <= radius_i, for one env (a batch of one) ----
# radius is eps per dimension (raw space) or eps * sqrt(Var[s]) (normalized space). The LSTM state is
# read, never advanced.


def _features(agent, obs_raw, state, start):
    return agent.step_lstm(agent.normalize(obs_raw), state, start)[0]


def _cell_features(agent, obs_raw, state, start):
    """Phi_t of step_lstm written out as the LSTM cell's equations on the agent's own nn.LSTM weights, for the
    inner steps of pgd, mad and adaptive: its one-step backward is a few matmuls, several times cheaper than
    nn.LSTM's. None for an agent without a one-layer nn.LSTM (feed-forward, SB3)."""
    lstm = getattr(agent, "lstm", None)
    if not isinstance(lstm, torch.nn.LSTM) or lstm.num_layers != 1 or lstm.proj_size or lstm.bidirectional or \
            not lstm.bias or lstm.batch_first:
        return None
    keep = (1.0 - start).view(-1, 1)
    h, c = state[0][0] * keep, state[1][0] * keep
    gates = torch.nn.functional.linear(agent.normalize(obs_raw), lstm.weight_ih_l0, lstm.bias_ih_l0) + \
        torch.nn.functional.linear(h, lstm.weight_hh_l0, lstm.bias_hh_l0)
    i, f, g, o = gates.chunk(4, dim=1)  # PyTorch's gate order
    return torch.sigmoid(o) * torch.tanh(torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g))


def _inner_step_features(agent, obs_raw, state, start, clean_features):
    """The features function of an iterative attack: the cell equations where they give what the agent's own
    step_lstm gives on this very step (checked on the clean observation, so an edited Agent is never attacked
    through equations it no longer has), else step_lstm itself."""
    cell = _cell_features(agent, obs_raw, state, start)
    if cell is not None and cell.shape == clean_features.shape and torch.allclose(cell, clean_features, atol=1e-5):
        return _cell_features
    return _features


def _grad(objective, obs):
    return torch.autograd.grad(objective.sum(), obs)[0]


def attack_observation(kind, agent, obs_raw, state, start, radius, steps=10, noise_std=None, generator=None,
                       prev_features=None, threshold=0.0, kappa=1.0):
    """Alg. 1 l.7-8 (fgsm) and eval's other attacks on obs_raw (1, obs_dim). noise_std is in raw units (per
    dimension). adaptive needs prev_features (Phi_{t-1}, None at an episode's first step) and the logit
    threshold it must stay under."""
    if kind == "none":
        return obs_raw
    if kind == "random":
        return obs_raw + (torch.rand(obs_raw.shape, generator=generator) * 2 - 1) * radius
    if kind == "gaussian":
        noise = torch.randn(obs_raw.shape, generator=generator) * noise_std
        return obs_raw + torch.max(torch.min(noise, radius), -radius)
    if kind == "fgsm":
        with torch.enable_grad():
            x = obs_raw.clone().requires_grad_(True)
            return obs_raw + radius * _grad(-agent.get_value(_features(agent, x, state, start)), x).sign()
    if kind not in ("pgd", "mad", "adaptive"):
        raise ValueError(f"unknown attack {kind!r}")
    with torch.no_grad():
        clean_features = _features(agent, obs_raw, state, start)
        clean_dist = agent.action_dist(clean_features)
        features_of = _inner_step_features(agent, obs_raw, state, start, clean_features)
    delta = (torch.rand(obs_raw.shape, generator=generator) * 2 - 1) * radius  # random start in the ball
    watch_detector = kind == "adaptive" and prev_features is not None and hasattr(agent, "detect")
    best, best_value = None, math.inf
    for _ in range(steps):
        with torch.enable_grad():
            x = (obs_raw + delta).requires_grad_(True)
            features = features_of(agent, x, state, start)
            if kind == "mad":  # push the action distribution away from the clean one
                objective = torch.distributions.kl_divergence(clean_dist, agent.action_dist(features)).sum(-1)
            else:  # lower V; adaptive: only while the detector's logit stays under its threshold
                objective = -agent.get_value(features)
                if watch_detector:
                    logit = agent.detect(prev_features, agent.normalize(x))[2]
                    objective = objective - kappa * torch.relu(logit - threshold)
            grad = _grad(objective, x)
        delta = torch.max(torch.min(delta + radius / steps * grad.sign(), radius), -radius)  # project back
        if watch_detector:  # keep the iterate with the lowest V among those the detector does not flag
            with torch.no_grad():
                x = obs_raw + delta
                value = agent.get_value(features_of(agent, x, state, start)).item()
                quiet = agent.detect(prev_features, agent.normalize(x))[2].item() <= threshold
            if quiet and value < best_value:
                best, best_value = delta, value
    return obs_raw + (best if best is not None else delta)


# ---- detection metrics ----


def _ratio(num, den):
    return num / den if den > 0 else None  # None: undefined (JSON null), never 0


def detection_metrics(labels, logits, episode_starts=None, threshold=0.0, calibrated_threshold=None):
    """labels (n,) in {0, 1}, logits (n,) of P(attacked), over the steps where the detector is defined.
    episode_starts (n,) marks each episode's first scored step (for the delay). Undefined -> None.
    Logits, not probabilities, are ranked: float32 sigmoid is exactly 1 above a logit of ~17."""
    from sklearn.metrics import roc_auc_score, roc_curve

    labels, logits = np.asarray(labels, dtype=np.int64), np.asarray(logits, dtype=np.float64)
    flags = logits > threshold
    tp, fp = int(np.sum(flags & (labels == 1))), int(np.sum(flags & (labels == 0)))
    tn, fn = int(np.sum(~flags & (labels == 0))), int(np.sum(~flags & (labels == 1)))
    both = tp + fn > 0 and fp + tn > 0
    oracle = {}
    if both:
        fpr_curve, tpr_curve, _ = roc_curve(labels, logits)
        for target in (0.01, 0.05):
            oracle[target] = float(tpr_curve[fpr_curve <= target].max())
    calibrated = None
    if calibrated_threshold is not None:
        cal_flags = logits > calibrated_threshold
        cal_tp, cal_fp = int(np.sum(cal_flags & (labels == 1))), int(np.sum(cal_flags & (labels == 0)))
        calibrated = {"threshold": float(calibrated_threshold), "recall": _ratio(cal_tp, tp + fn),
                      "false_positive_rate": _ratio(cal_fp, fp + tn), "precision": _ratio(cal_tp, cal_tp + cal_fp)}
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
        "steps": int(len(labels)), "attacked_steps": tp + fn, "threshold": float(threshold),
        "tp": tp, "fp": fp, "tn": tn, "fn": fn,
        "accuracy": _ratio(tp + tn, len(labels)), "precision": _ratio(tp, tp + fp), "recall": _ratio(tp, tp + fn),
        "f1": _ratio(2 * tp, 2 * tp + fp + fn), "false_positive_rate": _ratio(fp, fp + tn),
        "roc_auc": float(roc_auc_score(labels, logits)) if both else None,
        "oracle_tpr_at_1pct_fpr": oracle.get(0.01), "oracle_tpr_at_5pct_fpr": oracle.get(0.05),
        "calibrated": calibrated,
        "attack_runs": len(delays) + missed, "mean_detection_delay": float(np.mean(delays)) if delays else None,
        "missed_attack_runs": missed,
    }


# ---- episodes ----


def attack_scale(agent, eps, noise_std, attack_space):
    """The eps ball's radius and the gaussian noise's std per raw dimension: eps and noise_std are both in the
    units of the attack space (raw, or running-normalized: times sqrt(Var[s]))."""
    unit = torch.sqrt(agent.obs_var + 1e-8) if attack_space == "normalized" else torch.ones(agent.obs_dim)
    return eps * unit, None if noise_std is None else noise_std * unit


def repair(correct, agent, obs_pred, obs_norm, radius):
    """The observation the agent acts on at a flagged step (normalized units): the prediction s_hat_t (predict),
    or s_hat_t clipped to the eps ball around what arrived, |s - s_seen|_i <= radius_i in raw units (project)."""
    if correct == "predict":
        return obs_pred
    ball = radius / torch.sqrt(agent.obs_var + 1e-8)  # the ball in normalized units
    return torch.max(torch.min(obs_pred, obs_norm + ball), obs_norm - ball)


def run_episodes(agent, env_id, kind, episodes, seed, eps, p_attack, attack_space, steps=10, noise_std=None,
                 num_envs=8, threshold=0.0, kappa=1.0, progress=True, record=False, correct="none"):
    """Episodes 0..episodes-1, episode k seeded with seed + k. Returns per episode (in index order) its return,
    length and, where the agent has a detector, the per-step labels, logits and starts and how many steps were
    repaired (correct; a step is repaired where its logit is above threshold); with record, also the true
    observation of each step (before any attack) as a list of arrays."""
    import gymnasium as gym
    from tqdm import tqdm

    radius, noise = attack_scale(agent, eps, noise_std, attack_space)
    p = 1.0 if kind == "gaussian" else p_attack  # sensor noise is always there, and it is not an attack
    has_detector = hasattr(agent, "detect")
    envs = [gym.make(env_id) for _ in range(min(num_envs, episodes))]
    low, high = envs[0].action_space.low, envs[0].action_space.high
    results, slots, next_episode = [None] * episodes, [None] * len(envs), 0
    bar = tqdm(total=episodes, desc=f"{kind:>8} eps {eps:g}", disable=not progress, leave=False)

    def begin(e):
        nonlocal next_episode
        if next_episode >= episodes:
            slots[e] = None
            return
        k, next_episode = next_episode, next_episode + 1
        obs, _ = envs[e].reset(seed=seed + k)
        slots[e] = dict(k=k, obs=torch.as_tensor(obs, dtype=torch.float32)[None], state=agent.zero_state(1),
                        start=torch.ones(1), prev=None, mask_rng=np.random.default_rng(seed + k),
                        generator=torch.Generator().manual_seed(seed + k), ret=0.0, length=0,
                        labels=[], logits=[], starts=[], observations=[], corrected=0)

    for e in range(len(envs)):
        begin(e)
    with torch.no_grad():
        while any(slots):
            for e, s in enumerate(slots):
                if s is None:
                    continue
                attacked = kind != "none" and s["mask_rng"].random() < p
                if record:
                    s["observations"].append(s["obs"][0].numpy().copy())
                obs_seen = s["obs"]
                if attacked:
                    obs_seen = attack_observation(kind, agent, s["obs"], s["state"], s["start"], radius, steps, noise,
                                                  s["generator"], s["prev"], threshold, kappa)
                obs_norm = agent.normalize(obs_seen)
                if has_detector and s["prev"] is not None:  # no Phi_{t-1} at an episode's first step
                    s["starts"].append(len(s["labels"]) == 0)
                    s["labels"].append(int(attacked and kind != "gaussian"))
                    obs_pred, _, logit = agent.detect(s["prev"], obs_norm)
                    s["logits"].append(float(logit))
                    if correct != "none" and logit.item() > threshold:  # paper 8.1: act on a repaired observation
                        obs_norm = repair(correct, agent, obs_pred, obs_norm, radius)
                        s["corrected"] += 1
                features, s["state"] = agent.step_lstm(obs_norm, s["state"], s["start"])
                action = agent.action_dist(features).mean  # deterministic: the policy mean
                s["prev"], s["start"] = features, torch.zeros(1)
                obs, reward, terminated, truncated, _ = envs[e].step(np.clip(action[0].numpy(), low, high))
                s["obs"], s["ret"], s["length"] = torch.as_tensor(obs, dtype=torch.float32)[None], s["ret"] + reward, \
                    s["length"] + 1
                if terminated or truncated:
                    results[s["k"]] = {key: s[key] for key in ("ret", "length", "labels", "logits", "starts",
                                                               "observations", "corrected")}
                    bar.update(1)
                    begin(e)
    bar.close()
    for env in envs:
        env.close()
    return results


def calibrate(agent, env_id, episodes, seed, fpr, num_envs, progress=True, noise=None):
    """The logit threshold that flags a fraction fpr of the clean steps of episodes seed + 0..episodes-1;
    noise = (eps, noise_std, attack_space): every step carries eval's gaussian sensor noise (labelled clean)."""
    kind, eps, noise_std, space = ("none", 0.0, None, "raw") if noise is None else ("gaussian", *noise)
    runs = run_episodes(agent, env_id, kind, episodes, seed, eps, 0.0, space, noise_std=noise_std, num_envs=num_envs,
                        progress=progress)
    clean_logits = np.concatenate([r["logits"] for r in runs])
    return float(np.quantile(clean_logits, 1.0 - fpr, method="higher"))


def evaluate(agent, env_id, kind, episodes, eps, p_attack, attack_space, steps=10, noise_std=None, num_envs=8,
             seed=1_000_000, calibrated_threshold=None, kappa=1.0, progress=True, correct="none"):
    """One (checkpoint, attack, eps) row: returns and detection metrics. noise_std in the units of eps."""
    started = time.time()
    threshold = 0.0 if calibrated_threshold is None else calibrated_threshold  # the one adaptive must stay under
    runs = run_episodes(agent, env_id, kind, episodes, seed, eps, p_attack, attack_space, steps, noise_std, num_envs,
                        threshold, kappa, progress, correct=correct)
    returns = np.array([r["ret"] for r in runs])
    result = {
        "attack": kind, "eps": eps, "p_attack": 1.0 if kind == "gaussian" else p_attack, "attack_space": attack_space,
        "attack_steps": steps if kind in ("pgd", "mad", "adaptive") else None,
        "noise_std": noise_std if kind == "gaussian" else None, "kappa": kappa if kind == "adaptive" else None,
        "correct": correct, "corrected_steps": sum(r["corrected"] for r in runs),
        "episodes": episodes, "seed": seed, "seconds": time.time() - started,
        "mean": float(returns.mean()), "std": float(returns.std()),
        "best": float(returns.max()), "worst": float(returns.min()),
        "returns": [float(r) for r in returns], "lengths": [r["length"] for r in runs], "detection": None,
    }
    if hasattr(agent, "detect"):
        cat = lambda key: np.concatenate([np.asarray(r[key], dtype=float) for r in runs])  # noqa: E731
        result["detection"] = detection_metrics(cat("labels"), cat("logits"), cat("starts"),
                                                calibrated_threshold=calibrated_threshold)
    return result


def fmt(x, pct=False):
    if x is None:
        return "undef"
    return f"{100 * x:.2f}%" if pct else f"{x:.2f}"


def print_tables(report):
    rows = [(c["path"], r) for c in report["checkpoints"] for r in c["results"]]
    print("\n| checkpoint | setting | eps | mean ± std | best | worst | detection acc. |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for path, r in rows:
        setting = "Clean" if r["attack"] == "none" else f"Attacked ({r['attack']})"
        acc = fmt(r["detection"]["accuracy"], True) if r["detection"] else "-"
        print(f"| {path} | {setting} | {r['eps']:g} | {r['mean']:.2f} ± {r['std']:.2f} | {r['best']:.2f} | "
              f"{r['worst']:.2f} | {acc} |")
    if any(r["detection"] for _, r in rows):
        print("\n| checkpoint | attack | eps | precision | recall | F1 | FPR | ROC-AUC | calibrated recall "
              "| calibrated FPR | oracle TPR@1%FPR | oracle TPR@5%FPR | delay (steps) | missed runs |")
        print("| --- |" + " --- |" * 13)
        for path, r in rows:
            d = r["detection"]
            if d:
                cal = d["calibrated"] or {}
                print(f"| {path} | {r['attack']} | {r['eps']:g} | {fmt(d['precision'], True)} | "
                      f"{fmt(d['recall'], True)} | "
                      f"{fmt(d['f1'], True)} | {fmt(d['false_positive_rate'], True)} | {fmt(d['roc_auc'])} | "
                      f"{fmt(cal.get('recall'), True)} | {fmt(cal.get('false_positive_rate'), True)} | "
                      f"{fmt(d['oracle_tpr_at_1pct_fpr'], True)} | {fmt(d['oracle_tpr_at_5pct_fpr'], True)} | "
                      f"{fmt(d['mean_detection_delay'])} | {d['missed_attack_runs']}/{d['attack_runs']} |")


def main(args):
    if not args.checkpoints:
        fail("give at least one checkpoint file")
    if min(args.episodes, args.num_envs, args.attack_steps, args.threads) < 1 or args.calibration_episodes < 0:
        fail("--episodes, --num-envs, --attack-steps and --threads must be >= 1, --calibration-episodes >= 0")
    for eps in args.eps or []:
        if not (math.isfinite(eps) and eps >= 0):
            fail(f"--eps must be finite numbers >= 0, got {eps}")
    if args.p_attack is not None and not 0 <= args.p_attack <= 1:
        fail(f"--p-attack must be in [0, 1], got {args.p_attack}")
    if args.noise_std is not None and not (math.isfinite(args.noise_std) and args.noise_std >= 0):
        fail(f"--noise-std must be a finite number >= 0, got {args.noise_std}")
    if not (math.isfinite(args.kappa) and args.kappa >= 0) or not 0 < args.calibration_fpr < 1:
        fail("--kappa must be a finite number >= 0 and --calibration-fpr in (0, 1)")
    if args.calibration_noise and (args.eps is not None and len(args.eps) != 1 or args.calibration_episodes == 0):
        fail("--calibration-noise calibrates on one noise level: give one --eps and --calibration-episodes >= 1")
    torch.set_num_threads(args.threads)
    torch.distributions.Distribution.set_default_validate_args(False)
    loaded = [(path, *load(path)) for path in args.checkpoints]  # every file checked before any episode runs
    for path, agent, _ in loaded:
        if args.correct != "none" and not (hasattr(agent, "detect") and hasattr(agent, "predictor")):
            fail(f"--correct {args.correct}: {path} has no detector that predicts the observation to repair with")
    report = {"eval_args": asdict(args), "checkpoints": []}
    noise_std_at = lambda eps: args.noise_std if args.noise_std is not None else eps / 2  # noqa: E731
    for path, agent, checkpoint in loaded:
        train = checkpoint["args"]
        p_attack = args.p_attack if args.p_attack is not None else train.get("p_attack", 0.3)
        space = args.attack_space or train.get("attack_space", "raw")
        threshold, noise = None, None
        if hasattr(agent, "detect") and args.calibration_episodes > 0:
            if args.calibration_noise:
                eps = (args.eps or [train.get("eps", 0.15)])[0]
                noise = (eps, noise_std_at(eps), space)
            threshold = calibrate(agent, checkpoint["env_id"], args.calibration_episodes, args.calibration_seed,
                                  args.calibration_fpr, args.num_envs, args.progress, noise)
            noisy = f" with gaussian noise std {noise[1]:g} ({space})" if noise else ""
            print(f"{path}: calibrated threshold logit {threshold:.3f} ({100 * args.calibration_fpr:g}% FPR on "
                  f"{args.calibration_episodes} clean episodes{noisy}, seeds {args.calibration_seed}+)", flush=True)
        entry = {"path": path, "algo": checkpoint["algo"], "env_id": checkpoint["env_id"],
                 "global_step": checkpoint.get("global_step"), "train_seed": train.get("seed"),
                 "calibrated_threshold": threshold, "calibration_noise_std": noise and noise[1], "results": []}
        for eps in args.eps or [train.get("eps", 0.15)]:
            noise_std = noise_std_at(eps)
            for kind in args.attack:
                r = evaluate(agent, checkpoint["env_id"], kind, args.episodes, eps, p_attack, space, args.attack_steps,
                             noise_std, args.num_envs, args.seed, threshold, args.kappa, args.progress, args.correct)
                entry["results"].append(r)
                acc = fmt(r["detection"]["accuracy"], True) if r["detection"] else "- (no detector)"
                repaired = f", {r['corrected_steps']} steps repaired ({args.correct})" if args.correct != "none" else ""
                print(f"{path} {kind} eps {eps:g}: return {r['mean']:.1f} ± {r['std']:.1f}, detection acc. {acc}"
                      f"{repaired}, {r['episodes']} episodes in {r['seconds']:.0f} s", flush=True)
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
