"""The episodes every evaluation runs: a checkpoint loaded once (any script's, or a released agent), a row's
Setting, episodes stepped side by side in fixed blocks, the detector's metrics, the calibrated threshold, and
--video's frames. eval.py is the command line over this; adversary.py and the experiments call it too.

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
an evaluation drives must have:
    obs_dim, act_dim, obs_var (the normalizer's running variance, (obs_dim,)), normalize(obs_raw) -> obs_norm,
    zero_state(n) -> state, step_lstm(obs_norm, state, episode_start) -> (features, state),
    get_value(features) -> (n,), action_dist(features) -> a torch Distribution whose .mean is the action,
and, if it has a detector, detect(prev_features, obs_norm) -> (obs_pred, residual, logit); --correct needs a
detector that predicts (a `predictor`: TRIDENT's g_phi), whose obs_pred it repairs a flagged step with.
A feed-forward agent gives a state it ignores. The checkpoint must record algo, env_id and args.
"""
import hashlib
import importlib
import io
import os
import time
from dataclasses import dataclass
from typing import Optional

import gymnasium as gym
import numpy as np
import torch

import plumbing
import released
from attacks import ITERATIVE, attack_observation, attack_scale

# algo recorded in a checkpoint -> the script that defines its Agent and load_agent (imported by name, on demand)
SCRIPTS = {name: name for name in ("trident_ppo_lstm", "ff_ablation", "nodetect_ablation", "sb3_baseline",
                                    "trident_mixture", "trident_atla", "released")}
fail = plumbing.fail  # one line naming the problem, exit status 2 (prefixed with the program run: eval.py, ...)


def first_line(error):
    return (str(error).splitlines() or [""])[0][:120]


def load(path):
    """(agent, checkpoint) for any checkpoint this project writes, or a released agent; one clear line on a bad file.
    The file is read once: checkpoint["sha256"] is its digest (what an adversary records of its victim)."""
    if not os.path.isfile(path):
        fail(f"{path}: no such file")
    with open(path, "rb") as f:
        data = f.read()
    try:
        checkpoint = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as e:
        if "Unsupported global" not in str(e):
            fail(f"{path}: not a readable torch checkpoint ({type(e).__name__}: {first_line(e)})")
        checkpoint = released.read(path, data)  # a pickle naming foreign classes: inert stand-ins, or refused
    if isinstance(checkpoint, dict) and "algo" not in checkpoint and "policy_model" in checkpoint:  # a released agent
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
        agent, checkpoint = module.load_agent(path, checkpoint.get("released", checkpoint))
    except Exception as e:
        fail(f"{path}: cannot rebuild the {algo} agent ({type(e).__name__}: {first_line(e)})")
    if not all(torch.isfinite(t).all() for t in agent.state_dict().values() if t.is_floating_point()):
        fail(f"{path}: the checkpoint holds non-finite (nan or inf) weights or statistics")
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
    return agent, {**checkpoint, "sha256": hashlib.sha256(data).hexdigest()}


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


def repair(correct, agent, obs_pred, obs_norm, radius):
    """The observation the agent acts on at a flagged step (normalized units): the prediction s_hat_t (predict),
    or s_hat_t clipped to the ball around what arrived, |s - s_seen|_i <= radius_i in raw units (project; radius
    from the repair eps, never the attacker's)."""
    if correct == "predict":
        return obs_pred
    ball = radius / torch.sqrt(agent.obs_var + 1e-8)  # the ball in normalized units
    return torch.max(torch.min(obs_pred, obs_norm + ball), obs_norm - ball)


@dataclass(kw_only=True)
class Setting:
    """What one row's episodes run under (everything but the agent and the episode indices); built by name."""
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
    adversary: Optional[object] = None  # attacks.LearnedAttack of an --adversary row


def run_block(agent, setting, block, block_size, indices):
    """The episodes of one block, stepped side by side: lane l holds episode block * block_size + l if it is in
    indices, else padding. The agent runs on all block_size lanes at every step (a lane whose episode has ended,
    or a padding lane, repeats its last observation and is never scored), so every matmul has the block's shape
    and a lane's numbers depend on nothing but its episode. Returns {episode index: its record}."""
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
            obs_seen = attack_observation(s.kind, agent, obs, state, start, s.radius, attacked, generators,
                                          steps=s.steps, step_scale=s.step_scale, restarts=s.restarts,
                                          noise_std=s.noise, prev_features=prev, has_prev=has_prev,
                                          threshold=s.threshold, kappa=s.kappa, adversary=s.adversary)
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


def calibrate(agent, env_id, episodes, seed, fpr, *, noise=None, block_size=25, pool=None, progress=True,
              max_steps=None):
    """The logit threshold that flags a fraction fpr of the clean steps of episodes seed + 0..episodes-1;
    noise = (eps, noise_std, attack_space): every step carries eval's gaussian sensor noise (labelled clean)."""
    kind, eps, noise_std, space = ("none", 0.0, None, "raw") if noise is None else ("gaussian", *noise)
    radius, noise_raw = attack_scale(agent, eps, noise_std, space)
    setting = Setting(env_id=env_id, kind=kind, seed=seed, radius=radius, p_attack=0.0, noise=noise_raw,
                      max_steps=max_steps)
    runs = run_episodes(agent, setting, episodes, block_size, indices=None, progress=progress, pool=pool)
    clean_logits = np.concatenate([r["logits"] for r in runs])
    return float(np.quantile(clean_logits, 1.0 - fpr, method="higher"))


def row_setting(agent, env_id, kind, eps, p_attack, attack_space, *, steps=10, noise_std=None, seed=1_000_000,
                calibrated_threshold=None, kappa=1.0, correct="none", repair_eps=None, repair_space=None,
                step_scale=2.5, restarts=1, max_steps=None, frames=False, adversary=None):
    """The Setting of one (attack, eps) row: the eps ball and the noise in raw units, the threshold the detector
    (and the adaptive attacks) work at (the calibrated one, else logit 0), and the repair ball."""
    threshold = 0.0 if calibrated_threshold is None else calibrated_threshold
    radius, noise = attack_scale(agent, eps, noise_std, attack_space)
    if correct == "project" and repair_eps is None:
        raise ValueError("--correct project needs the repair ball's eps (the training eps, never the attacker's)")
    repair_radius = attack_scale(agent, repair_eps or 0.0, None, repair_space or attack_space)[0]
    return Setting(env_id=env_id, kind=kind, seed=seed, radius=radius, p_attack=p_attack, steps=steps,
                   step_scale=step_scale, restarts=restarts, noise=noise, threshold=threshold, kappa=kappa,
                   correct=correct, repair_radius=repair_radius, max_steps=max_steps, frames=frames,
                   adversary=adversary)


def evaluate(agent, env_id, kind, episodes, eps, p_attack, attack_space, *, steps=10, noise_std=None, seed=1_000_000,
             calibrated_threshold=None, kappa=1.0, correct="none", repair_eps=None, repair_space=None, step_scale=2.5,
             restarts=1, block_size=25, pool=None, progress=True, max_steps=None, indices=None, adversary=None):
    """One (checkpoint, attack, eps) row: returns and detection metrics. noise_std in the units of eps; the repair
    ball of --correct project is repair_eps in repair_space units (default: the attack space). adversary: (path,
    LearnedAttack, its checkpoint) of an --adversary row."""
    started = time.time()
    setting = row_setting(agent, env_id, kind, eps, p_attack, attack_space, steps=steps, noise_std=noise_std,
                          seed=seed, calibrated_threshold=calibrated_threshold, kappa=kappa, correct=correct,
                          repair_eps=repair_eps, repair_space=repair_space, step_scale=step_scale, restarts=restarts,
                          max_steps=max_steps, adversary=adversary and adversary[1])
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
