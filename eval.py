"""Evaluate checkpoints clean and under a suite of observation attacks, with full detection metrics.

    python eval.py runs/<run>/trident.pt                       # the paper's Table 1 (FGSM, clean), 200 episodes
    python eval.py a.pt b.pt --attack fgsm pgd critic mad random gaussian adaptive adaptive-mad none --json t.json
    python eval.py a.pt --eps 0.05 0.1 0.15 0.2                # one row per eps: return and detection against eps
    python eval.py a.pt --attack fgsm pgd none --correct project    # act on a repaired observation where flagged

What every row runs under (the protocol, the blocks, the detector's thresholds) is in episodes.py; the attacks are in
attacks.py.
"""
import json
import math
import os
import sys
from dataclasses import asdict, dataclass, field, replace
from typing import List, Literal, Optional

import torch
import tyro

import attacks
import episodes
import plumbing
from episodes import VIDEO_ENV, calibrate, evaluate, load, make_pool, row_setting, run_episodes, write_video

ROBUST_RL = dict(eps=[0.15], p_attack=1.0, attack_space="normalized", episodes=50,  # the robust-RL protocol
                 attack=["none", "random", "critic", "pgd", "mad"])


@dataclass
class Args:
    checkpoints: tyro.conf.Positional[List[str]] = field(default_factory=list)
    """checkpoint files"""
    attack: List[attacks.Attack] = field(default_factory=lambda: ["fgsm", "none"])
    """attacks, one row each (attacks.SPECS says what each is; fgsm: the training attack; pgd: Madry's, best iterate;
    critic: the robust-RL suite's PGD on V; adaptive, adaptive-mad: pgd and mad that also keep the detector quiet;
    adversary: one row per --adversary; none)"""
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


fail = plumbing.fail  # one line naming the problem, exit status 2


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
    means = {label: r["mean"] for label, r in rows.items() if label != "none"}
    worst = min(means, key=means.get) if means else None
    recall = {label: ((r["detection"] or {}).get("calibrated") or {}).get("recall") for label, r in rows.items()
              if label != "none"}
    return {"natural": natural and natural["mean"], "attacks": means, "worst_case": worst and means[worst],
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
        attack = ROBUST_RL["attack"] + (["adversary"] if args.adversary else [])
        args = replace(args, **{**ROBUST_RL, "attack": attack})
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
        victims = [(checkpoint["env_id"], agent.obs_dim, agent.act_dim) for _, agent, checkpoint in loaded]
        adversaries = [(p, *attacks.load_adversary(p, victims)) for p in args.adversary]  # each fits every victim
        for path, _, adversary_checkpoint in adversaries:
            check_adversary_setting(args, path, adversary_checkpoint)
    if args.video:
        plumbing.check_render(loaded[0][2]["env_id"], "--video", **VIDEO_ENV)
    for path, agent, _ in loaded:
        if args.correct != "none" and not (hasattr(agent, "detect") and hasattr(agent, "predictor")):
            fail(f"--correct {args.correct}: {path} has no detector that predicts the observation to repair with")
    report = {"eval_args": asdict(args), "eval_py": plumbing.source_version(__file__),  # and the code of every row:
              "episodes_py": plumbing.source_version(episodes.__file__),
              "attacks_py": plumbing.source_version(attacks.__file__), "checkpoints": []}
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
                              args.calibration_fpr, noise=noise, **blocks)
        noisy = f" with gaussian noise std {noise[1]:g} ({space})" if noise else ""
        print(f"{path}: calibrated threshold logit {threshold:.3f} ({100 * args.calibration_fpr:g}% FPR on "
              f"{args.calibration_episodes} clean episodes{noisy}, seeds {args.calibration_seed}+)", flush=True)
    entry = {"path": path, "algo": checkpoint["algo"], "env_id": checkpoint["env_id"],
             "global_step": checkpoint.get("global_step"), "train_seed": train.get("seed"),
             "calibrated_threshold": threshold, "calibration_noise_std": noise and noise[1], "results": []}
    common = dict(steps=args.attack_steps, seed=args.seed, calibrated_threshold=threshold, kappa=args.kappa,
                  correct=args.correct, repair_eps=repair_eps, repair_space=repair_space, step_scale=args.step_scale,
                  restarts=args.restarts, **blocks)  # every row's, by name
    rows = [(kind, eps, p_attack, space, None) for eps in args.eps or [train.get("eps", 0.15)]
            for kind in args.attack if kind != "adversary"]
    if "adversary" in args.attack:  # each at its own eps, units and attack rate (checked in main)
        for adv in adversaries:
            adv_eps, adv_space, adv_p_attack = adversary_setting(adv[2])
            rows.append(("adversary", adv_eps, adv_p_attack, adv_space, adv))
    for kind, eps, row_p_attack, row_space, adv in rows:
        r = evaluate(agent, checkpoint["env_id"], kind, args.episodes, eps, row_p_attack, row_space, **common,
                     noise_std=noise_std_at(eps), adversary=adv)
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
        setting = row_setting(agent, checkpoint["env_id"], args.attack[0], eps, p_attack, space,
                              **{k: v for k, v in common.items() if k not in blocks}, max_steps=args.max_steps,
                              noise_std=noise_std_at(eps), frames=True,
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
