"""Evaluate checkpoints clean and under a suite of observation attacks, with full detection metrics.

    python eval.py runs/<run>/trident.pt                       # the paper's Table 1 (FGSM, clean), 200 episodes
    python eval.py a.pt b.pt --attack fgsm pgd critic mad random gaussian adaptive adaptive-mad none --json t.json
    python eval.py a.pt --eps 0.05 0.1 0.15 0.2                # one row per eps: return and detection against eps
    python eval.py a.pt --attack fgsm pgd none --correct project    # act on a repaired observation where flagged

Protocol (paper 5.4, 6.3): deterministic action (the policy mean), LSTM state reset at each episode
start, eps / p_attack / attack space from the checkpoint's training args unless given. Detection is
logged, never used to change actions (unless --correct). Episode k is reset with seed --seed + k and draws its
attack mask and noise from generators seeded with the same number. Episodes run side by side in fixed blocks of
--block-size lanes: episode k is always lane k % block_size of block k // block_size, and the agent steps every
lane of a block at every step (ended episodes and missing ones are padding), so each matmul has the block's shape
and a lane's numbers depend on nothing but its episode: not on --workers (processes that take whole blocks, each
on one thread), nor on which episode ends first. The episode set is always indices 0..N-1. The detector's
threshold: logit 0 (P = 0.5, the paper's) for accuracy, precision, recall; `calibrated` is the threshold that
flags --calibration-fpr of the steps of clean episodes (with sensor noise under --calibration-noise) from a
separate seed range (--calibration-seed), deployable because it never sees the test episodes; `oracle_*` are TPR
at 1%/5% FPR with the threshold picked on the test episodes themselves (an upper bound).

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

import plumbing

# algo recorded in a checkpoint -> the script that defines its Agent and load_agent
SCRIPTS = {name: name for name in ("trident_ppo_lstm", "ff_ablation", "nodetect_ablation", "sb3_baseline",
                                    "trident_mixture", "trident_atla", "released")}
ATTACKS = ("fgsm", "pgd", "critic", "mad", "random", "gaussian", "adaptive", "adaptive-mad", "adversary", "none")
ROBUST_RL = dict(eps=[0.15], p_attack=1.0, attack_space="normalized", episodes=50,  # the robust-RL protocol
                 attack=["none", "random", "critic", "pgd", "mad"])
ITERATIVE = ("pgd", "critic", "mad", "adaptive", "adaptive-mad")


@dataclass
class Args:
    checkpoints: tyro.conf.Positional[List[str]] = field(default_factory=list)
    """checkpoint files"""
    attack: List[Literal["fgsm", "pgd", "critic", "mad", "random", "gaussian", "adaptive", "adaptive-mad", "adversary",
                         "none"]] = field(default_factory=lambda: ["fgsm", "none"])
    """attacks, one row each (fgsm: the training attack; pgd: Madry's, best iterate; critic: the robust-RL suite's
    PGD on V; adaptive, adaptive-mad: pgd and mad that also keep the detector quiet; adversary: one row per
    --adversary; none)"""
    adversary: List[str] = field(default_factory=list)
    """learned attacks (adversary.py's checkpoints: sa-rl, pa-ad, rs), one row each under --attack adversary"""
    protocol: Optional[Literal["robust-rl"]] = None
    """robust-rl: the field's protocol, which sets --eps, --p-attack, --attack-space, --episodes and --attack: eps
    0.15 normalized, every step, 50 episodes, attacks none, random, critic, pgd, mad and each --adversary; reports
    the worst case over the attacks (and, for a detector, recall at the calibrated threshold per attack)"""
    episodes: int = 200
    """episodes per (checkpoint, attack, eps): the paper's 200"""
    eps: Optional[List[float]] = None
    """attack bound(s), one row each (default: the checkpoint's training eps)"""
    p_attack: Optional[float] = None
    """probability that a step is attacked (default: the checkpoint's training p_attack)"""
    attack_space: Optional[Literal["raw", "normalized"]] = None
    """units of eps and --noise-std (default: the checkpoint's training attack space)"""
    attack_steps: int = 10
    """k, the gradient steps of pgd, critic, mad and the adaptive attacks"""
    step_scale: float = 2.5
    """step size of pgd, mad and the adaptive attacks, in units of eps / k (critic: 1, as published)"""
    restarts: int = 1
    """pgd and adaptive: restarts (the first from s, the others from uniform starts in the ball); best of all kept"""
    kappa: float = 1.0
    """adaptive attacks: weight of the detector penalty, maximise objective - kappa * max(0, logit - calibrated
    threshold)"""
    correct: Literal["none", "predict", "project"] = "none"
    """repair a step the detector flags (logit above the calibrated threshold, else 0) before the agent acts on it
    (paper 8.1): predict: act on the detector's prediction s_hat_t instead; project: on s_hat_t moved into the
    --repair-eps ball around what arrived; none: act on what arrived (the paper)"""
    repair_eps: Optional[float] = None
    """radius of --correct project's ball, in the checkpoint's training attack space (default: its training eps;
    never the attacker's, which a defender does not know)"""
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
    seed: int = 1_000_000
    """episode k is seeded with seed + k (training seeds are small integers)"""
    calibration_seed: int = 2_000_000
    """calibration episode k is seeded with calibration_seed + k"""
    block_size: int = 25
    """lanes the agent steps side by side: episode k is lane k % block_size of block k // block_size. Part of the
    protocol (batched matmuls round by their shape), so recorded; no number depends on --workers"""
    workers: int = 2
    """worker processes that take blocks (1: all in this process); each computes on one thread"""
    max_steps: Optional[int] = None
    """cut every episode at this many steps (default: the env's own limit; for quick checks)"""
    video: Optional[str] = None
    """render --video-episodes under the first --attack (and the first eps) into this file (.mp4 or .gif), each frame
    marked with whether the step was attacked and the detector's logit and flag (MUJOCO_GL=egl when headless)"""
    video_episodes: List[int] = field(default_factory=lambda: [0])
    """episode indices --video renders (the same episodes, and so the same numbers, as the evaluation's)"""
    video_stride: int = 1
    """--video keeps every N-th step (a smaller file)"""
    json: Optional[str] = None
    """write every number, per-episode returns included, to this file"""
    progress: bool = True
    """show a progress bar"""


fail = plumbing.fail  # one line naming the problem, exit status 2 (prefixed with the program run: eval.py, ...)


def first_line(error):
    return (str(error).splitlines() or [""])[0][:120]


def load(path):
    """(agent, checkpoint) for any checkpoint this project writes; one clear line on a bad file."""
    if not os.path.isfile(path):
        fail(f"{path}: no such file")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        if "Unsupported global" not in str(e):
            fail(f"{path}: not a readable torch checkpoint ({type(e).__name__}: {first_line(e)})")
        import released  # a pickle that names foreign classes: a released agent, read with inert stand-ins, or refused

        checkpoint = released.read(path)
    if isinstance(checkpoint, dict) and "algo" not in checkpoint and "policy_model" in checkpoint:  # a released agent
        import released

        checkpoint = {"algo": released.ALGO, "env_id": released.ENV_ID, "args": {}, "released": checkpoint}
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
        agent, checkpoint = module.load_agent(path, checkpoint["released"]) if "released" in checkpoint else \
            module.load_agent(path)
    except Exception as e:
        fail(f"{path}: cannot rebuild the {algo} agent ({type(e).__name__}: {first_line(e)})")
    if not all(torch.isfinite(t).all() for t in agent.state_dict().values() if t.is_floating_point()):
        fail(f"{path}: the checkpoint holds non-finite (nan or inf) weights or statistics")
    import gymnasium as gym

    try:
        env = gym.make(checkpoint["env_id"])
    except Exception as e:
        fail(f"{path}: env {checkpoint['env_id']!r} cannot be made ({type(e).__name__}: {first_line(e)})")
    obs_shape, act_shape = env.observation_space.shape, getattr(env.action_space, "shape", None)
    env.close()
    if obs_shape != (agent.obs_dim,):
        fail(f"{path}: the agent takes {agent.obs_dim} observation dims, {checkpoint['env_id']} gives {obs_shape}")
    if act_shape != (agent.act_dim,):
        fail(f"{path}: the agent gives {agent.act_dim} action dims, {checkpoint['env_id']} takes {act_shape}")
    return agent, checkpoint


# ---- attacks on a block of lanes: each returns obs_raw + delta with |delta_i| <= radius_i where attacked ----
# radius is eps per dimension (raw space) or eps * sqrt(Var[s]) (normalized space). obs_raw (B, obs_dim); the
# LSTM state is read, never advanced. Every lane is computed, attacked or not, so the matmuls always have the
# block's shape; a lane's random draws come from its own episode's generator, only where it is attacked.


def _features(agent, obs_raw, state, start):
    return agent.step_lstm(agent.normalize(obs_raw), state, start)[0]


def _cell_features_fn(agent, state, start):
    """Phi_t of step_lstm as a function of the observation alone, written out as the LSTM cell's equations on the
    agent's own nn.LSTM weights, for the inner steps of the gradient attacks: the state's part of the gates
    (W_hh h + b_hh, the largest matmul) is the same for every iterate and computed once, and the one-step backward
    is a few matmuls, several times cheaper than nn.LSTM's. None for an agent without a one-layer nn.LSTM
    (feed-forward, SB3)."""
    lstm = getattr(agent, "lstm", None)
    if not isinstance(lstm, torch.nn.LSTM) or lstm.num_layers != 1 or lstm.proj_size or lstm.bidirectional or \
            not lstm.bias or lstm.batch_first:
        return None
    keep = (1.0 - start).view(-1, 1)
    h, c = state[0][0] * keep, state[1][0] * keep
    with torch.no_grad():
        from_state = torch.nn.functional.linear(h, lstm.weight_hh_l0, lstm.bias_hh_l0)

    def features_of(obs_raw):
        gates = torch.nn.functional.linear(agent.normalize(obs_raw), lstm.weight_ih_l0, lstm.bias_ih_l0) + from_state
        i, f, g, o = gates.chunk(4, dim=1)  # PyTorch's gate order
        return torch.sigmoid(o) * torch.tanh(torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g))

    return features_of


def _inner_step_features(agent, obs_raw, state, start, clean_features):
    """The features function (of the observation) of a gradient attack: the cell equations where they give what the
    agent's own step_lstm gives on this very step (checked on the clean observation, so an edited Agent is never
    attacked through equations it no longer has), else step_lstm itself."""
    cell = _cell_features_fn(agent, state, start)
    if cell is not None:
        with torch.no_grad():
            features = cell(obs_raw)
        if features.shape == clean_features.shape and torch.allclose(features, clean_features, atol=1e-5):
            return cell
    return lambda x: _features(agent, x, state, start)


def _grad(objective, obs):
    return torch.autograd.grad(objective.sum(), obs)[0]


def _draw(draw, shape, attacked, generators):
    """(B, obs_dim): lane l's draw(shape (1, obs_dim), its generator) where attacked, 0 elsewhere."""
    rows = [draw((1, shape[1]), generator=generators[lane]) if attacked[lane] else torch.zeros(1, shape[1])
            for lane in range(shape[0])]
    return torch.cat(rows)


def _uniform(shape, attacked, generators):
    """(B, obs_dim): U(-1, 1) per coordinate from each attacked lane's own generator, 0 elsewhere."""
    return _draw(lambda size, generator: torch.rand(size, generator=generator) * 2 - 1, shape, attacked, generators)


def _detector_excess(agent, x, prev_features, has_prev, threshold):
    """max(0, logit - threshold) of each lane's detector on x, 0 at an episode's first step (no Phi_{t-1})."""
    logit = agent.detect(prev_features, agent.normalize(x))[2]
    return torch.relu(logit - threshold) * has_prev


def iterative_attack(kind, agent, obs_raw, state, start, radius, attacked, generators, steps=10, step_scale=2.5,
                     restarts=1, prev_features=None, has_prev=None, threshold=0.0, kappa=1.0):
    """Signed-gradient ascent in the eps box, projected after every step, on an objective per lane:
    pgd (Madry et al. 2018): -V, steps of step_scale * eps / steps, the first restart from s itself and any further
    ones from a uniform start, the best iterate of all kept; critic (the robust-RL suite's, as published): -V,
    `steps` steps of eps / steps from a U(+-eps/10) start, the last iterate; mad (SA-PPO's): KL(pi(s) || pi(s_hat))
    from s +- (eps/10) sign(noise), best iterate; adaptive and adaptive-mad: pgd's and mad's objective minus
    kappa * max(0, logit - threshold), keeping the best iterate the detector does not flag (the best by the
    penalized objective where none is quiet)."""
    mad, detector_aware = kind in ("mad", "adaptive-mad"), kind in ("adaptive", "adaptive-mad")
    with torch.no_grad():
        clean_features = _features(agent, obs_raw, state, start)
        clean_dist = agent.action_dist(clean_features)
        features_of = _inner_step_features(agent, obs_raw, state, start, clean_features)
    watch = detector_aware and prev_features is not None and hasattr(agent, "detect")
    if watch:
        has_prev = torch.ones(obs_raw.shape[0]) if has_prev is None else has_prev

    def objective(x):  # (B,): what the attack raises; and, for the detector-aware ones, whether x goes unflagged
        features = features_of(x)
        if mad:
            gain = torch.distributions.kl_divergence(clean_dist, agent.action_dist(features)).sum(-1)
        else:
            gain = -agent.get_value(features)
        if not watch:
            return gain, None
        excess = _detector_excess(agent, x, prev_features, has_prev, threshold)
        return gain - kappa * excess, gain.detach().where(excess.detach() == 0, -math.inf)

    step = radius / steps if kind == "critic" else step_scale * radius / steps
    best = torch.zeros_like(obs_raw)
    best_score = torch.full((obs_raw.shape[0],), -math.inf)
    best_quiet, best_quiet_score = torch.zeros_like(obs_raw), torch.full((obs_raw.shape[0],), -math.inf)
    for restart in range(1 if kind == "critic" else restarts):
        if kind == "critic":
            delta = _uniform(obs_raw.shape, attacked, generators) * radius / 10
        elif mad:
            delta = (radius / 10) * torch.sign(_uniform(obs_raw.shape, attacked, generators))
        elif restart == 0:
            delta = torch.zeros_like(obs_raw)
        else:
            delta = _uniform(obs_raw.shape, attacked, generators) * radius
        for i in range(steps + 1):  # the objective of iterate i; its gradient gives iterate i + 1
            with torch.enable_grad():
                x = (obs_raw + delta).requires_grad_(True)
                score, quiet_score = objective(x)
                grad = _grad(score, x) if i < steps else None
            with torch.no_grad():
                better = score.detach() > best_score
                best, best_score = torch.where(better[:, None], delta, best), torch.where(better, score.detach(),
                                                                                          best_score)
                if quiet_score is not None:
                    better = quiet_score > best_quiet_score
                    best_quiet = torch.where(better[:, None], delta, best_quiet)
                    best_quiet_score = torch.where(better, quiet_score, best_quiet_score)
                if grad is not None:
                    delta = torch.max(torch.min(delta + step * grad.sign(), radius), -radius)  # project back
    if kind == "critic":
        return delta
    if watch:
        return torch.where((best_quiet_score > -math.inf)[:, None], best_quiet, best)
    return best


def attack_observation(kind, agent, obs_raw, state, start, radius, attacked=None, generators=None, steps=10,
                       step_scale=2.5, restarts=1, noise_std=None, prev_features=None, has_prev=None, threshold=0.0,
                       kappa=1.0, adversary=None):
    """Alg. 1 l.7-8 (fgsm) and eval's other attacks on a block obs_raw (B, obs_dim), perturbed where attacked (B,)
    bool (default: every lane). generators: one torch.Generator per lane. noise_std is in raw units (per dimension).
    The detector-aware attacks need prev_features (Phi_{t-1}, (B, d_h)), has_prev (B,) (0 at an episode's first
    step) and the logit threshold they must stay under."""
    lanes = obs_raw.shape[0]
    attacked = torch.ones(lanes, dtype=torch.bool) if attacked is None else torch.as_tensor(attacked, dtype=torch.bool)
    if kind == "none" or not attacked.any():
        return obs_raw
    generators = generators or [torch.Generator().manual_seed(lane) for lane in range(lanes)]
    if kind == "random":
        delta = _uniform(obs_raw.shape, attacked, generators) * radius
    elif kind == "gaussian":
        noise = _draw(torch.randn, obs_raw.shape, attacked, generators) * noise_std
        delta = torch.max(torch.min(noise, radius), -radius)
    elif kind == "fgsm":  # Alg. 1 l.7-8
        with torch.no_grad():
            features_of = _inner_step_features(agent, obs_raw, state, start, _features(agent, obs_raw, state, start))
        with torch.enable_grad():
            x = obs_raw.clone().requires_grad_(True)
            delta = radius * _grad(-agent.get_value(features_of(x)), x).sign()
    elif kind == "adversary":  # adversary.py's learned attacks; the random starts from each lane's generator
        delta = adversary.delta(agent, obs_raw, state, start, radius, _uniform(obs_raw.shape, attacked, generators),
                                steps)
    elif kind in ITERATIVE:
        delta = iterative_attack(kind, agent, obs_raw, state, start, radius, attacked, generators, steps, step_scale,
                                 restarts, prev_features, has_prev, threshold, kappa)
    else:
        raise ValueError(f"unknown attack {kind!r}")
    return torch.where(attacked[:, None], obs_raw + delta, obs_raw)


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
    or s_hat_t clipped to the ball around what arrived, |s - s_seen|_i <= radius_i in raw units (project; radius
    from the repair eps, never the attacker's)."""
    if correct == "predict":
        return obs_pred
    ball = radius / torch.sqrt(agent.obs_var + 1e-8)  # the ball in normalized units
    return torch.max(torch.min(obs_pred, obs_norm + ball), obs_norm - ball)


@dataclass
class Setting:
    """What one row's episodes run under (everything but the agent and the episode indices)."""
    env_id: str
    kind: str
    seed: int
    radius: torch.Tensor  # the eps ball, raw units per dimension
    p_attack: float
    steps: int = 10
    step_scale: float = 2.5
    restarts: int = 1
    noise: Optional[torch.Tensor] = None  # gaussian std, raw units per dimension
    threshold: float = 0.0
    kappa: float = 1.0
    correct: str = "none"
    repair_radius: Optional[torch.Tensor] = None
    record: bool = False
    max_steps: Optional[int] = None
    frames: bool = False  # render every step (VIDEO_ENV) with what the detector said, for --video
    adversary: Optional[object] = None  # adversary.LearnedAttack of an --adversary row


def run_block(agent, setting, block, block_size, indices):
    """The episodes of one block, stepped side by side: lane l holds episode block * block_size + l if it is in
    indices, else padding. The agent runs on all block_size lanes at every step (a lane whose episode has ended,
    or a padding lane, repeats its last observation and is never scored), so every matmul has the block's shape
    and a lane's numbers depend on nothing but its episode. Returns {episode index: its record}."""
    import gymnasium as gym

    s = setting
    torch.set_num_threads(1)  # a block is computed alike in every worker and in the main process
    episodes = [block * block_size + lane for lane in range(block_size)]
    live = [k in indices for k in episodes]
    make = dict(max_episode_steps=s.max_steps) if s.max_steps else {}
    if s.frames:
        make.update(VIDEO_ENV)
    envs = [gym.make(s.env_id, **make) if alive else None for alive in live]
    env = next(e for e in envs if e is not None)
    low, high = env.action_space.low, env.action_space.high
    obs = torch.zeros(block_size, agent.obs_dim)
    for lane, k in enumerate(episodes):
        if live[lane]:
            obs[lane] = torch.as_tensor(envs[lane].reset(seed=s.seed + k)[0], dtype=torch.float32)
    mask_rngs = [np.random.default_rng(s.seed + k) for k in episodes]
    generators = [torch.Generator().manual_seed(s.seed + k) for k in episodes]
    running = list(live)
    state, start = agent.zero_state(block_size), torch.ones(block_size)
    prev, has_prev = None, torch.zeros(block_size)
    p = 1.0 if s.kind == "gaussian" else s.p_attack  # sensor noise is always there, and it is not an attack
    has_detector = hasattr(agent, "detect")
    records = {k: dict(ret=0.0, length=0, labels=[], logits=[], starts=[], observations=[], corrected=0, frames=[])
               for k, alive in zip(episodes, live) if alive}
    with torch.no_grad():
        while any(running):
            attacked = torch.tensor([run and s.kind != "none" and mask_rngs[lane].random() < p
                                     for lane, run in enumerate(running)])
            obs_seen = attack_observation(s.kind, agent, obs, state, start, s.radius, attacked, generators, s.steps,
                                          s.step_scale, s.restarts, s.noise, prev, has_prev, s.threshold, s.kappa,
                                          s.adversary)
            obs_norm = agent.normalize(obs_seen)
            if has_detector and prev is not None:
                obs_pred, _, logit = agent.detect(prev, obs_norm)
                flag = (logit > s.threshold) & has_prev.bool()
                if s.correct != "none" and flag.any():  # paper 8.1: act on a repaired observation
                    obs_norm = torch.where(flag[:, None], repair(s.correct, agent, obs_pred, obs_norm,
                                                                 s.repair_radius), obs_norm)
                logits, flags = logit.tolist(), flag.tolist()
            features, state = agent.step_lstm(obs_norm, state, start)
            actions = agent.action_dist(features).mean.numpy()  # deterministic: the policy mean
            for lane, k in enumerate(episodes):
                if not running[lane]:
                    continue
                r = records[k]
                label = bool(attacked[lane]) and s.kind != "gaussian"  # sensor noise is labelled clean
                scored = has_detector and bool(has_prev[lane])  # no Phi_{t-1} at an episode's first step
                if scored:
                    r["starts"].append(len(r["labels"]) == 0)
                    r["labels"].append(int(label))
                    r["logits"].append(logits[lane])
                    r["corrected"] += int(s.correct != "none" and flags[lane])
                if s.record:
                    r["observations"].append(obs[lane].numpy().copy())
                if s.frames:  # the scene the agent is about to act in, and what the detector made of its input
                    r["frames"].append((envs[lane].render(), label, logits[lane] if scored else None,
                                        scored and flags[lane]))
                next_obs, reward, terminated, truncated, _ = envs[lane].step(np.clip(actions[lane], low, high))
                obs[lane] = torch.as_tensor(next_obs, dtype=torch.float32)
                r["ret"], r["length"] = r["ret"] + float(reward), r["length"] + 1
                if terminated or truncated:
                    running[lane] = False
                    envs[lane].close()
            prev, start, has_prev = features, torch.zeros(block_size), torch.ones(block_size)
    return records


VIDEO_ENV = dict(render_mode="rgb_array", width=480, height=320,  # gym.make kwargs of --video's envs
                 camera_name="track")  # the MuJoCo locomotion models' camera that follows the body


def overlay(frame, attacked, logit, flagged, threshold, step):
    """One video frame: the render with a bar across the top naming the step, whether the observation was
    attacked, and the detector's logit and verdict at its threshold (red border while it flags the step)."""
    from PIL import Image, ImageDraw

    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    width, height = image.size
    draw.rectangle([0, 0, width, 22], fill=(0, 0, 0))
    said = "no previous step" if logit is None else f"logit {logit:+.2f} vs {threshold:+.2f}"
    draw.text((6, 5), f"t {step:4d}  {'ATTACKED' if attacked else 'clean   '}  {said}", fill=(255, 255, 255))
    verdict = "FLAGGED" if flagged else "quiet"
    draw.text((width - 60, 5), verdict, fill=(255, 60, 60) if flagged else (120, 220, 120))
    if attacked:  # an orange square: the agent saw a perturbed observation at this step
        draw.rectangle([width - 84, 6, width - 72, 16], fill=(255, 160, 0))
    if flagged:
        draw.rectangle([0, 0, width - 1, height - 1], outline=(255, 40, 40), width=4)
    return np.asarray(image)


def write_video(path, runs, threshold, stride=1, fps=20):
    """The rendered episodes one after another into path (.gif, or any format imageio's ffmpeg writes: .mp4), every
    stride-th step, played at fps / stride (fps: the env's steps per second, HalfCheetah's 20)."""
    import imageio.v2 as imageio

    frames = [overlay(frame, attacked, logit, flagged, threshold, t) for run in runs
              for t, (frame, attacked, logit, flagged) in enumerate(run["frames"]) if t % stride == 0]
    fps = fps / stride
    os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
    if path.endswith(".gif"):
        imageio.mimsave(path, frames, duration=1000 / fps, loop=0)
    else:
        imageio.mimsave(path, frames, fps=fps)
    return len(frames)


def check_rendering(env_id):
    """One line naming MUJOCO_GL=egl, not a traceback, where the env cannot render here."""
    import warnings

    import gymnasium as gym

    try:
        with warnings.catch_warnings():  # GLFW's warning would make the one line two
            warnings.simplefilter("ignore")
            env = gym.make(env_id, **VIDEO_ENV)
            env.reset(seed=0)
            env.render()
            env.close()
    except Exception as e:
        print(f"eval.py: error: --video: {env_id} cannot render here ({type(e).__name__}: {first_line(e)}); for "
              "headless rendering set MUJOCO_GL=egl", file=sys.stderr, flush=True)
        os._exit(2)  # not sys.exit: the half-made GL context's finalizers would print tracebacks on the way out


def _worker_init():
    torch.distributions.Distribution.set_default_validate_args(False)


def _run_block_task(task):  # a top-level function: a pool pickles it
    return run_block(*task)


def run_episodes(agent, setting, episodes, block_size=25, indices=None, progress=True, pool=None):
    """Episodes 0..episodes-1 (or only those in indices), episode k seeded with setting.seed + k, in blocks of
    block_size lanes: episode k is always lane k % block_size of block k // block_size. Blocks run in this process
    (pool None) or on a pool of worker processes; no number depends on which, nor on the order blocks finish.
    Returns per episode (in index order) its return, length and, where the agent has a detector, the per-step
    labels, logits and starts and how many steps were repaired; with setting.record, also the true observation
    of each step (before any attack)."""
    from tqdm import tqdm

    indices = sorted(set(range(episodes) if indices is None else indices))
    blocks = sorted({k // block_size for k in indices})
    tasks = [(agent, setting, b, block_size, [k for k in indices if k // block_size == b]) for b in blocks]
    bar = tqdm(total=len(indices), desc=f"{setting.kind:>8}", disable=not progress, leave=False)
    records = {}
    threads = torch.get_num_threads()
    try:
        if pool is None:
            done = map(_run_block_task, tasks)
        else:
            done = pool.imap_unordered(_run_block_task, tasks)
        for block_records in done:
            records.update(block_records)
            bar.update(len(block_records))
    finally:
        torch.set_num_threads(threads)
        bar.close()
    return [records[k] for k in indices]


def make_pool(workers):
    """A pool of worker processes (spawned: no inherited thread state), or None for one worker."""
    if workers <= 1:
        return None
    import multiprocessing

    return multiprocessing.get_context("spawn").Pool(workers, initializer=_worker_init)


def calibrate(agent, env_id, episodes, seed, fpr, noise=None, block_size=25, pool=None, progress=True, max_steps=None):
    """The logit threshold that flags a fraction fpr of the clean steps of episodes seed + 0..episodes-1;
    noise = (eps, noise_std, attack_space): every step carries eval's gaussian sensor noise (labelled clean)."""
    kind, eps, noise_std, space = ("none", 0.0, None, "raw") if noise is None else ("gaussian", *noise)
    radius, noise_raw = attack_scale(agent, eps, noise_std, space)
    setting = Setting(env_id, kind, seed, radius, 0.0, noise=noise_raw, max_steps=max_steps)
    runs = run_episodes(agent, setting, episodes, block_size, indices=None, progress=progress, pool=pool)
    clean_logits = np.concatenate([r["logits"] for r in runs])
    return float(np.quantile(clean_logits, 1.0 - fpr, method="higher"))


def row_setting(agent, env_id, kind, eps, p_attack, attack_space, steps, noise_std, seed, calibrated_threshold, kappa,
                correct, repair_eps, repair_space, step_scale, restarts, max_steps, frames=False, adversary=None):
    """The Setting of one (attack, eps) row: the eps ball and the noise in raw units, the threshold the detector
    (and the adaptive attacks) work at (the calibrated one, else logit 0), and the repair ball."""
    threshold = 0.0 if calibrated_threshold is None else calibrated_threshold
    radius, noise = attack_scale(agent, eps, noise_std, attack_space)
    if correct == "project" and repair_eps is None:
        raise ValueError("--correct project needs the repair ball's eps (the training eps, never the attacker's)")
    repair_radius = attack_scale(agent, repair_eps or 0.0, None, repair_space or attack_space)[0]
    return Setting(env_id, kind, seed, radius, p_attack, steps, step_scale, restarts, noise, threshold, kappa, correct,
                   repair_radius, max_steps=max_steps, frames=frames, adversary=adversary)


def evaluate(agent, env_id, kind, episodes, eps, p_attack, attack_space, steps=10, noise_std=None, seed=1_000_000,
             calibrated_threshold=None, kappa=1.0, correct="none", repair_eps=None, repair_space=None, step_scale=2.5,
             restarts=1, block_size=25, pool=None, progress=True, max_steps=None, indices=None, adversary=None):
    """One (checkpoint, attack, eps) row: returns and detection metrics. noise_std in the units of eps; the repair
    ball of --correct project is repair_eps in repair_space units (default: the attack space). adversary: (path,
    LearnedAttack, its checkpoint) of an --adversary row."""
    started = time.time()
    setting = row_setting(agent, env_id, kind, eps, p_attack, attack_space, steps, noise_std, seed,
                          calibrated_threshold, kappa, correct, repair_eps, repair_space, step_scale, restarts,
                          max_steps, adversary=adversary and adversary[1])
    runs = run_episodes(agent, setting, episodes, block_size, indices=indices, progress=progress, pool=pool)
    returns = np.array([r["ret"] for r in runs])
    iterative = kind in ITERATIVE
    result = {
        "attack": kind, "eps": eps, "p_attack": 1.0 if kind == "gaussian" else p_attack, "attack_space": attack_space,
        "attack_steps": steps if iterative else None,
        "step_scale": (1.0 if kind == "critic" else step_scale) if iterative else None,
        "restarts": restarts if kind in ("pgd", "adaptive") else None,
        "noise_std": noise_std if kind == "gaussian" else None,
        "kappa": kappa if kind in ("adaptive", "adaptive-mad") else None,
        "correct": correct, "repair_eps": repair_eps if correct == "project" else None,
        "corrected_steps": sum(r["corrected"] for r in runs),
        "episodes": len(runs), "seed": seed, "block_size": block_size, "max_steps": max_steps,
        "seconds": time.time() - started,
        "mean": float(returns.mean()), "std": float(returns.std()),
        "best": float(returns.max()), "worst": float(returns.min()),
        "returns": [float(r) for r in returns], "lengths": [r["length"] for r in runs], "detection": None,
        "adversary": adversary and adversary_record(*adversary),
    }
    if hasattr(agent, "detect"):
        cat = lambda key: np.concatenate([np.asarray(r[key], dtype=float) for r in runs])  # noqa: E731
        result["detection"] = detection_metrics(cat("labels"), cat("logits"), cat("starts"),
                                                calibrated_threshold=calibrated_threshold)
    return result


def adversary_record(path, attack, checkpoint):
    """What a row records of its --adversary: which file, which kind, trained how long against which victim."""
    return {"path": path, "kind": attack.kind, "kappa": checkpoint.get("kappa"), "eps": checkpoint.get("eps"),
            "global_step": checkpoint.get("global_step"), "victim": checkpoint.get("victim", {}).get("path"),
            "victim_sha256": checkpoint.get("victim", {}).get("sha256")}


def row_label(r):
    """A row's attack as the tables name it: the attack, or an adversary's kind and file."""
    if r["attack"] != "adversary":
        return r["attack"]
    return f"{r['adversary']['kind']}:{os.path.basename(r['adversary']['path'])}"


def worst_case(entry):
    """The robust-RL summary of one checkpoint: natural return, each attack's mean return and, with a detector,
    recall at the calibrated threshold; the worst case is the attack with the lowest mean return."""
    rows = {row_label(r): r for r in entry["results"]}
    natural = rows.get("none")
    attacks = {label: r["mean"] for label, r in rows.items() if label != "none"}
    worst = min(attacks, key=attacks.get) if attacks else None
    recall = {label: ((r["detection"] or {}).get("calibrated") or {}).get("recall") for label, r in rows.items()
              if label != "none"}
    return {"natural": natural and natural["mean"], "attacks": attacks, "worst_case": worst and attacks[worst],
            "worst_attack": worst, "calibrated_recall": recall if entry["calibrated_threshold"] is not None else None}


def fmt(x, pct=False):
    if x is None:
        return "undef"
    return f"{100 * x:.2f}%" if pct else f"{x:.2f}"


def print_tables(report):
    rows = [(c["path"], r) for c in report["checkpoints"] for r in c["results"]]
    print("\n| checkpoint | setting | eps | mean ± std | best | worst | detection acc. |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for path, r in rows:
        setting = "Clean" if r["attack"] == "none" else f"Attacked ({row_label(r)})"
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
                print(f"| {path} | {row_label(r)} | {r['eps']:g} | {fmt(d['precision'], True)} | "
                      f"{fmt(d['recall'], True)} | "
                      f"{fmt(d['f1'], True)} | {fmt(d['false_positive_rate'], True)} | {fmt(d['roc_auc'])} | "
                      f"{fmt(cal.get('recall'), True)} | {fmt(cal.get('false_positive_rate'), True)} | "
                      f"{fmt(d['oracle_tpr_at_1pct_fpr'], True)} | {fmt(d['oracle_tpr_at_5pct_fpr'], True)} | "
                      f"{fmt(d['mean_detection_delay'])} | {d['missed_attack_runs']}/{d['attack_runs']} |")


def check(args):
    """Bad flags: one line and exit 2, before any checkpoint is read."""
    if not args.checkpoints:
        fail("give at least one checkpoint file")
    for name in ("episodes", "attack_steps", "restarts", "block_size", "workers", "video_stride"):
        if getattr(args, name) < 1:
            fail(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.calibration_episodes < 0 or (args.max_steps is not None and args.max_steps < 1):
        fail("--calibration-episodes must be >= 0 and --max-steps >= 1")
    for eps in args.eps or []:
        if not (math.isfinite(eps) and eps >= 0):
            fail(f"--eps must be finite numbers >= 0, got {eps}")
    if args.p_attack is not None and not 0 <= args.p_attack <= 1:
        fail(f"--p-attack must be in [0, 1], got {args.p_attack}")
    for name in ("noise_std", "repair_eps"):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value >= 0):
            fail(f"--{name.replace('_', '-')} must be a finite number >= 0, got {value}")
    if not (math.isfinite(args.step_scale) and args.step_scale > 0):
        fail(f"--step-scale must be a finite number > 0, got {args.step_scale}")
    if not (math.isfinite(args.kappa) and args.kappa >= 0) or not 0 < args.calibration_fpr < 1:
        fail("--kappa must be a finite number >= 0 and --calibration-fpr in (0, 1)")
    if args.video is not None and (not args.video_episodes or min(args.video_episodes) < 0):
        fail("--video-episodes must be episode indices >= 0")
    if "adversary" in args.attack and not args.adversary:
        fail("--attack adversary needs --adversary PATH (an adversary.py checkpoint)")
    if args.adversary and "adversary" not in args.attack:
        fail("--adversary is evaluated under --attack adversary (or --protocol robust-rl)")
    if args.calibration_noise and (args.eps is not None and len(args.eps) != 1 or args.calibration_episodes == 0):
        fail("--calibration-noise calibrates on one noise level: give one --eps and --calibration-episodes >= 1")


def adversary_setting(checkpoint):
    """(eps, attack space, p_attack) an adversary was trained under, and so is evaluated under: its own eps and
    units, every step attacked."""
    return checkpoint["eps"], checkpoint.get("attack_space", "normalized"), 1.0


def check_adversary_setting(args, path, checkpoint):
    """An --adversary row runs at the adversary's own eps, units and attack rate; a flag that says otherwise is
    refused in one line (a victim's training eps and units are not the adversary's)."""
    eps, space, p_attack = adversary_setting(checkpoint)
    if args.eps is not None and [float(e) for e in args.eps] != [eps]:
        fail(f"--adversary {path}: trained at eps {eps:g}, not --eps {' '.join(f'{e:g}' for e in args.eps)} (leave "
             "--eps out: its rows run at its own)")
    if args.attack_space is not None and args.attack_space != space:
        fail(f"--adversary {path}: trained in {space} units, not --attack-space {args.attack_space}")
    if args.p_attack is not None and args.p_attack != p_attack:
        fail(f"--adversary {path}: trained with every step attacked, not --p-attack {args.p_attack:g}")


def main(args):
    if args.protocol == "robust-rl":
        import dataclasses

        attack = ROBUST_RL["attack"] + (["adversary"] if args.adversary else [])
        args = dataclasses.replace(args, **{**ROBUST_RL, "attack": attack})
        print(f"protocol robust-rl: eps 0.15 normalized, every step, {args.episodes} episodes, deterministic; "
              f"attacks {' '.join(attack)}", flush=True)
    check(args)
    if args.video and "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"  # headless: MuJoCo reads it when it is first imported, in load() below
    if args.video and os.environ.get("MUJOCO_GL") not in (None, "egl", "glfw", "osmesa"):
        fail(f"--video: MUJOCO_GL={os.environ['MUJOCO_GL']} is not a MuJoCo backend; for headless rendering set "
             "MUJOCO_GL=egl")
    torch.distributions.Distribution.set_default_validate_args(False)
    loaded = [(path, *load(path)) for path in args.checkpoints]  # every file checked before any episode runs
    adversaries = []
    if args.adversary and "adversary" in args.attack:
        import adversary

        victims = [(checkpoint["env_id"], agent.obs_dim, agent.act_dim) for _, agent, checkpoint in loaded]
        adversaries = [(p, *adversary.load_adversary(p, victims)) for p in args.adversary]  # each fits every victim
        for path, _, adversary_checkpoint in adversaries:
            check_adversary_setting(args, path, adversary_checkpoint)
    if args.video:
        check_rendering(loaded[0][2]["env_id"])
    for path, agent, _ in loaded:
        if args.correct != "none" and not (hasattr(agent, "detect") and hasattr(agent, "predictor")):
            fail(f"--correct {args.correct}: {path} has no detector that predicts the observation to repair with")
    report = {"eval_args": asdict(args), "eval_py": plumbing.source_version(__file__), "checkpoints": []}
    noise_std_at = lambda eps: args.noise_std if args.noise_std is not None else eps / 2  # noqa: E731
    most_blocks = math.ceil(max(args.episodes, args.calibration_episodes) / args.block_size)
    pool = make_pool(min(args.workers, most_blocks))  # no idle processes to start for a few episodes
    try:
        for n, (path, agent, checkpoint) in enumerate(loaded):  # --video: of the first checkpoint
            report["checkpoints"].append(evaluate_checkpoint(args, path, agent, checkpoint, noise_std_at, pool,
                                                             video=bool(args.video) and n == 0,
                                                             adversaries=adversaries))
    finally:
        if pool is not None:
            pool.terminate()
    print_tables(report)
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        tmp = f"{args.json}.tmp"
        with open(tmp, "w") as f:
            json.dump(report, f, indent=1)
        os.replace(tmp, args.json)
        print(f"\nwrote {args.json}")
    return report


def render_video(path, agent, setting, episodes, block_size, out, stride):
    """--video: the chosen episodes under one row's setting (frames on), the very episodes that row evaluated."""
    import gymnasium as gym

    runs = run_episodes(agent, setting, max(episodes) + 1, block_size, indices=episodes, progress=False)
    fps = gym.make(setting.env_id).metadata.get("render_fps", 30)  # real time
    count = write_video(out, runs, setting.threshold, stride, fps)
    print(f"{path}: wrote {out} ({count} frames: episodes {episodes}, {setting.kind})")


def evaluate_checkpoint(args, path, agent, checkpoint, noise_std_at, pool, video=False, adversaries=()):
    """Every row of one checkpoint: calibration first (for a detector), then each eps and attack; with video, then
    --video of the first attack and eps."""
    train = checkpoint["args"]
    p_attack = args.p_attack if args.p_attack is not None else train.get("p_attack", 0.3)
    space = args.attack_space or train.get("attack_space", "raw")
    repair_eps = args.repair_eps if args.repair_eps is not None else train.get("eps", 0.15)
    repair_space = train.get("attack_space", "raw")
    blocks = dict(block_size=args.block_size, pool=pool, progress=args.progress, max_steps=args.max_steps)
    threshold, noise = None, None
    if hasattr(agent, "detect") and args.calibration_episodes > 0:
        if args.calibration_noise:
            eps = (args.eps or [train.get("eps", 0.15)])[0]
            noise = (eps, noise_std_at(eps), space)
        threshold = calibrate(agent, checkpoint["env_id"], args.calibration_episodes, args.calibration_seed,
                              args.calibration_fpr, noise, **blocks)
        noisy = f" with gaussian noise std {noise[1]:g} ({space})" if noise else ""
        print(f"{path}: calibrated threshold logit {threshold:.3f} ({100 * args.calibration_fpr:g}% FPR on "
              f"{args.calibration_episodes} clean episodes{noisy}, seeds {args.calibration_seed}+)", flush=True)
    entry = {"path": path, "algo": checkpoint["algo"], "env_id": checkpoint["env_id"],
             "global_step": checkpoint.get("global_step"), "train_seed": train.get("seed"),
             "calibrated_threshold": threshold, "calibration_noise_std": noise and noise[1], "results": []}
    rows = [(kind, eps, p_attack, space, None) for eps in args.eps or [train.get("eps", 0.15)]
            for kind in args.attack if kind != "adversary"]
    if "adversary" in args.attack:  # each at its own eps, units and attack rate (checked in main)
        for adv in adversaries:
            adv_eps, adv_space, adv_p_attack = adversary_setting(adv[2])
            rows.append(("adversary", adv_eps, adv_p_attack, adv_space, adv))
    for kind, eps, row_p_attack, row_space, adv in rows:
        r = evaluate(agent, checkpoint["env_id"], kind, args.episodes, eps, row_p_attack, row_space,
                     args.attack_steps, noise_std_at(eps), args.seed, threshold, args.kappa, args.correct,
                     repair_eps, repair_space, args.step_scale, args.restarts, **blocks, adversary=adv)
        entry["results"].append(r)
        kind = row_label(r)
        acc = fmt(r["detection"]["accuracy"], True) if r["detection"] else "- (no detector)"
        repaired = f", {r['corrected_steps']} steps repaired ({args.correct})" if args.correct != "none" else ""
        print(f"{path} {kind} eps {eps:g}: return {r['mean']:.1f} ± {r['std']:.1f}, detection acc. {acc}"
              f"{repaired}, {r['episodes']} episodes in {r['seconds']:.0f} s", flush=True)
    if args.protocol:
        entry["robust_rl"] = summary = worst_case(entry)
        print(f"{path}: natural {summary['natural']:.1f}, worst case {summary['worst_case']:.1f} "
              f"({summary['worst_attack']})", flush=True)
    if video:
        eps = (args.eps or [train.get("eps", 0.15)])[0]
        if args.attack[0] == "adversary" and adversaries:  # the adversary's own setting, as its row
            eps, space, p_attack = adversary_setting(adversaries[0][2])
        setting = row_setting(agent, checkpoint["env_id"], args.attack[0], eps, p_attack, space, args.attack_steps,
                              noise_std_at(eps), args.seed, threshold, args.kappa, args.correct, repair_eps,
                              repair_space, args.step_scale, args.restarts, args.max_steps, frames=True,
                              adversary=adversaries[0][1] if args.attack[0] == "adversary" and adversaries else None)
        render_video(path, agent, setting, args.video_episodes, args.block_size, args.video, args.video_stride)
    return entry


def parse_args(argv=None):
    """tyro.cli(Args), a parse error cut to one line (plumbing.parse_args); the flags that are gone say what
    replaced them."""
    argv = sys.argv[1:] if argv is None else argv
    for gone in ("--num-envs", "--threads"):
        if any(a == gone or a.startswith(f"{gone}=") for a in argv):
            fail(f"{gone} is gone: episodes run in blocks of --block-size lanes, on --workers processes of one "
                 "thread each")
    args = plumbing.parse_args(Args, argv)
    replaced = [f for f in ("--eps", "--p-attack", "--attack-space", "--episodes", "--attack")
                if any(a == f or a.startswith(f"{f}=") for a in argv)]
    if args.protocol and replaced:
        fail(f"--protocol {args.protocol} sets {', '.join(replaced)} itself: leave "
             f"{'it' if len(replaced) == 1 else 'them'} out")
    return args


if __name__ == "__main__":
    main(parse_args())
