"""The training scripts' plumbing, kept out of them so that each script reads as its algorithm.

Here: tyro's parse errors cut to one line, every flag's range, the env and rendering checks, the run folder with
tensorboard and Weights & Biases, and the checkpoints (written atomically, read as data only) with the state
--resume needs. Nothing here changes what a script computes; tests/test_plumbing.py checks it once for all.
"""
import contextlib
import io
import math
import os
import random
import sys
import warnings
from dataclasses import asdict

import gymnasium as gym
import numpy as np
import torch


def fail(message):
    """Bad input: one line naming the problem, exit status 2, no traceback."""
    print(f"{os.path.basename(sys.argv[0] or 'python')}: error: {message}", file=sys.stderr)
    sys.exit(2)


def parse_args(Args, argv=None):
    """tyro.cli(Args), with a parse error (a wrong type, an unknown flag) cut from tyro's box to its first line."""
    import tyro

    box = io.StringIO()
    try:
        with contextlib.redirect_stderr(box):
            return tyro.cli(Args, args=argv)
    except SystemExit as e:
        lines = [line.strip(" │╭╮╰╯─|") for line in box.getvalue().splitlines()]  # rich or ASCII box
        if e.code and any(lines[1:]):
            fail(next(line for line in lines[1:] if any(c.isalnum() for c in line)))
        sys.stderr.write(box.getvalue())
        raise


# Every flag a script may have, with its range; check_args checks those the script's Args has.
AT_LEAST_ONE = ("num_envs", "num_steps", "seq_len", "num_minibatches", "update_epochs", "hidden", "threads",
                "attack_steps", "rs_iterations", "agent_iterations", "adv_hidden", "adv_update_epochs",
                "adv_num_minibatches", "sa_steps", "adv_population")
POSITIVE = ("learning_rate", "max_grad_norm", "clip_coef", "adv_learning_rate", "adv_value_learning_rate",
            "adv_clip_coef")
NON_NEGATIVE = ("eps", "ent_coef", "vf_coef", "lambda_d", "pred_coef", "focal_gamma", "kappa", "noise_std", "rs_eps",
                "rs_lambda", "adversary_iterations", "adv_ent_coef", "sa_kappa", "adv_reset_every",
                "adv_final_iterations", "adv_lag")
UNIT_INTERVAL = ("p_attack", "noise_prob", "gamma", "gae_lambda", "focal_alpha", "adv_share", "eps_warmup",
                 "clean_share")


def check_args(args):
    """One line and exit 2 for the first flag out of its range, or for flags that do not fit together."""
    has = vars(args)
    for name in AT_LEAST_ONE:
        if name in has and has[name] < 1:
            fail(f"--{name.replace('_', '-')} must be >= 1, got {has[name]}")
    for name in POSITIVE + NON_NEGATIVE:
        value, positive = has.get(name, 1.0), name in POSITIVE
        if not (math.isfinite(value) and (value > 0 if positive else value >= 0)):  # also refuses nan and inf
            fail(f"--{name.replace('_', '-')} must be a finite number {'> 0' if positive else '>= 0'}, got {value}")
    for name in UNIT_INTERVAL:
        if name in has and not 0.0 <= has[name] <= 1.0:
            fail(f"--{name.replace('_', '-')} must be in [0, 1], got {has[name]}")
    for name in ("log_std_init", "adv_log_std_init"):
        if not math.isfinite(has.get(name, 0.0)):
            fail(f"--{name.replace('_', '-')} must be finite, got {has[name]}")
    if has.get("target_kl") is not None and not 0 < has["target_kl"] < math.inf:
        fail(f"--target-kl must be a finite number > 0, got {has['target_kl']}")
    if has.get("checkpoint_every", 0) < 0:
        fail(f"--checkpoint-every must be >= 0, got {has['checkpoint_every']}")
    if "eps_range" in has and has["eps_range"] is not None:
        low, high = has["eps_range"]
        if not (math.isfinite(low) and math.isfinite(high) and 0 <= low <= high):
            fail(f"--eps-range must be two finite numbers 0 <= low <= high, got {has['eps_range']}")
    if has.get("adv_final_reset") and not has.get("adv_final_iterations"):
        fail("--adv-final-reset needs --adv-final-iterations > 0 (it resets the adversaries at that phase's start)")
    if "attacks" in has and not has["attacks"]:
        fail("--attacks needs at least one attack")
    if "num_steps" not in has:
        return
    batch = args.num_envs * args.num_steps
    if "seq_len" in has:  # minibatches of whole TBPTT sequences
        if args.num_steps % args.seq_len != 0:
            fail(f"--seq-len {args.seq_len} must divide --num-steps {args.num_steps}")
        if (batch // args.seq_len) % args.num_minibatches != 0:
            fail(f"--num-minibatches {args.num_minibatches} must divide the {batch // args.seq_len} sequences "
                 "(num_envs * num_steps / seq_len)")
    elif batch % args.num_minibatches != 0:  # minibatches of single steps
        fail(f"--num-minibatches {args.num_minibatches} must divide the batch of {batch} steps (num_envs * num_steps)")
    if "adv_num_minibatches" in has and batch % args.adv_num_minibatches != 0:  # the adversary's: single steps
        fail(f"--adv-num-minibatches {args.adv_num_minibatches} must divide the batch of {batch} steps")
    if args.total_timesteps < batch:
        fail(f"--total-timesteps {args.total_timesteps} is less than one rollout ({batch})")


def check_env(env_id):
    """One line on an unknown env id, or on spaces these scripts cannot handle (continuous control, flat obs)."""
    try:
        with warnings.catch_warnings():  # a deprecation warning would make the one line two
            warnings.simplefilter("ignore")
            env = gym.make(env_id)
    except Exception as e:  # gymnasium raises several error types for a bad id
        fail(f"--env-id {env_id!r} cannot be made: {e}")
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    if not isinstance(act_space, gym.spaces.Box):
        fail(f"--env-id {env_id}: action space {act_space} is not a Box (these scripts are for continuous control)")
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        fail(f"--env-id {env_id}: observation space {obs_space} is not a flat Box")


def check_render(env_id, flag="--capture-video", **make):
    """One line, not a traceback, where MuJoCo cannot render here (headless: MUJOCO_GL=egl). make: gym.make's
    rendering kwargs (default: render_mode rgb_array)."""
    try:
        with warnings.catch_warnings():  # GLFW's warning would make the one line two
            warnings.simplefilter("ignore")
            env = gym.make(env_id, **(make or dict(render_mode="rgb_array")))
            env.reset(seed=0)
            env.render()
            env.close()
    except Exception as e:
        print(f"{os.path.basename(sys.argv[0] or 'python')}: error: {flag}: {env_id} cannot render here "
              f"({type(e).__name__}: {(str(e).splitlines() or [''])[0][:120]}); for headless rendering set "
              "MUJOCO_GL=egl", file=sys.stderr, flush=True)
        os._exit(2)  # not sys.exit: a half-made GL context's finalizers would print tracebacks on the way out


def setup(Args, algo, argv=None, check=check_args):
    """The start of every script: parse the flags; with --resume, go on with the checkpoint's own flags; check them,
    the env, and rendering where --capture-video asks for it. Returns (args, the resumed checkpoint or None)."""
    args = parse_args(Args, argv)
    resumed = load_resume(args.resume, algo, Args) if args.resume else None
    if resumed:
        args = Args(**{**resumed["args"], "resume": args.resume})
    check(args)
    if args.capture_video and "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"  # headless rendering; MuJoCo reads it when check_env first imports it
    check_env(args.env_id)
    if args.capture_video:
        check_render(args.env_id)
    return args, resumed


def start_run(args, run_name, resumed, checkpoint_name, output_dir="runs"):
    """The run folder (a resumed run keeps its own), the checkpoint's path in it, and W&B with --track (it mirrors
    the tensorboard events written there, as in CleanRL). Returns (run_dir, checkpoint_path)."""
    run_dir = os.path.dirname(os.path.abspath(args.resume)) if resumed else os.path.join(output_dir, run_name)
    os.makedirs(run_dir, exist_ok=True)
    if args.track:
        import wandb

        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True,
                   config=vars(args), name=os.path.basename(run_dir), dir=run_dir, save_code=True)
    return run_dir, args.resume if resumed else os.path.join(run_dir, checkpoint_name)


def tensorboard(run_dir, args, resumed):
    """The run's SummaryWriter, with the flags as a table; a resumed run drops the events after its checkpoint."""
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(run_dir, purge_step=resumed["global_step"] + 1 if resumed else None)
    table = "\n".join(f"|{key}|{value}|" for key, value in vars(args).items())
    writer.add_text("hyperparameters", f"|param|value|\n|-|-|\n{table}")
    return writer


def finish_run(args, envs, writer=None):
    envs.close()  # also closes --capture-video's renderer, which would otherwise print a traceback at exit
    if writer is not None:
        writer.close()
    if args.track:
        import wandb

        wandb.finish()


def accelerate(args, agent, unroll, rollout_step=None):
    """--accel auto: accel/'s fused unroll (and its C rollout step, for FGSM-only scripts that pass theirs) where
    they give this script's numbers on this agent: accel checks that now, on the live agent, and prints one line
    where it steps aside. Otherwise, or with --accel off, the script's own functions. Returns (step, unroll)."""
    if args.accel == "off":
        return rollout_step, unroll
    try:  # optional, beside the scripts
        import accel
    except ImportError:
        print("accelerator absent (no accel/ beside the script): running the readable PyTorch path", file=sys.stderr)
        return rollout_step, unroll
    if rollout_step is None:
        return None, accel.attach_unroll(agent, unroll)
    return accel.attach(agent, rollout_step, unroll, args.num_envs, args.eps, args.attack_space)


def stop_if_not_finite(loss, iteration, **parts):
    """A non-finite loss stops the run (exit 1) before the step that would spread it, keeping the last good
    checkpoint; the message names each part of the loss."""
    if not torch.isfinite(loss):
        values = ", ".join(f"{name} {part.item()}" for name, part in parts.items())
        print(f"error: non-finite loss at iteration {iteration} ({values}); stopping, the last good checkpoint is kept",
              file=sys.stderr)
        sys.exit(1)


def source_version(path):
    """What made a file of numbers: the sha256 of the script at path and the repository's commit (None outside a git
    checkout)."""
    import hashlib
    import subprocess

    with open(os.path.abspath(path), "rb") as f:
        sha256 = hashlib.sha256(f.read()).hexdigest()
    try:
        out = subprocess.run(["git", "-C", os.path.dirname(os.path.abspath(path)), "rev-parse", "HEAD"],
                             capture_output=True, text=True, timeout=10)
        commit = out.stdout.strip() if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {"sha256": sha256, "commit": commit}


# ---- checkpoints: tensors and plain values only, so torch.load(..., weights_only=True) reads them ----
def versions(**more):
    import mujoco

    return {"torch": str(torch.__version__), "gymnasium": str(gym.__version__), "mujoco": str(mujoco.__version__),
            "numpy": str(np.__version__), "python": sys.version.split()[0], **more}


def atomic_save(checkpoint, path):
    """Write a temp file, then rename: a crash leaves the last good checkpoint."""
    tmp = f"{path}.tmp"
    torch.save(checkpoint, tmp)
    os.replace(tmp, path)


def save_checkpoint(path, algo, agent, args, global_step, iteration, resume=None):
    """A TRIDENT-family agent's checkpoint. resume: what --resume needs besides the agent (resume_state)."""
    atomic_save({
        "algo": algo,
        "args": asdict(args),
        "state_dict": {k: v.cpu() for k, v in agent.state_dict().items()},
        "obs_rms": {"mean": agent.obs_mean.cpu(), "var": agent.obs_var.cpu(), "count": agent.obs_count.cpu()},
        "env_id": args.env_id,
        "obs_dim": agent.obs_dim,
        "act_dim": agent.act_dim,
        "hidden": agent.hidden,
        "clip_obs": agent.clip_obs,
        "versions": versions(),
        "global_step": global_step,
        "iteration": iteration,
        "resume": resume,
    }, path)


def rng_state():
    numpy_state = np.random.get_state()
    return {"torch_rng": torch.get_rng_state(), "python_rng": list(random.getstate()[1]),
            "numpy_rng": {"keys": torch.from_numpy(numpy_state[1].astype(np.int64)), "pos": int(numpy_state[2])}}


def restore_rng(state):
    torch.set_rng_state(state["torch_rng"])
    random.setstate((3, tuple(state["python_rng"]), None))
    np.random.set_state(("MT19937", state["numpy_rng"]["keys"].numpy().astype(np.uint32), state["numpy_rng"]["pos"]))


def resume_state(optimizer, envs, attack_rng):
    """What --resume restores besides the agent: the optimizer, the reward scaling's running variance (envs is
    ClipReward(NormalizeReward(...))), the global random states and the attack generator's."""
    reward_rms = envs.env.return_rms
    return {"optimizer": optimizer.state_dict(),
            "reward_rms": {key: float(getattr(reward_rms, key)) for key in ("mean", "var", "count")},
            **rng_state(), "attack_rng": attack_rng.bit_generator.state}


def restore_state(state, optimizer, envs, attack_rng):
    optimizer.load_state_dict(state["optimizer"])
    reward_rms = envs.env.return_rms
    reward_rms.mean, reward_rms.var, reward_rms.count = (state["reward_rms"][k] for k in ("mean", "var", "count"))
    restore_rng(state)
    attack_rng.bit_generator.state = state["attack_rng"]


def load_checkpoint(path, algo, checkpoint=None):
    """A checkpoint of algo, read as data only (weights_only=True) unless given already read; ValueError if it is
    another script's."""
    checkpoint = torch.load(path, map_location="cpu", weights_only=True) if checkpoint is None else checkpoint
    if not isinstance(checkpoint, dict) or checkpoint.get("algo") != algo:
        raise ValueError(f"{path} is not a {algo} checkpoint")
    return checkpoint


def load_agent(path, algo, Agent, checkpoint=None):
    """Rebuild a TRIDENT-family Agent from its checkpoint (the file's dict, if read already). Returns (agent in eval
    mode, checkpoint)."""
    checkpoint = load_checkpoint(path, algo, checkpoint)
    clip_obs = checkpoint.get("clip_obs", 10.0)  # checkpoints from before clip_obs was saved used 10
    log_std_init = checkpoint["args"]["log_std_init"]
    agent = Agent(checkpoint["obs_dim"], checkpoint["act_dim"], checkpoint["hidden"], log_std_init, clip_obs)
    agent.load_state_dict(checkpoint["state_dict"])
    return agent.eval(), checkpoint


def are_flags_of(saved_args, Args):
    """Whether a checkpoint's saved args are flags of this Args (a flag added since may be missing: it takes its
    default), so that Args(**saved_args) rebuilds them."""
    return isinstance(saved_args, dict) and set(saved_args) <= set(Args.__dataclass_fields__)


def load_resume(path, algo, Args):
    """The checkpoint --resume names, or one line and exit 2 if this script cannot go on from it."""
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # missing, truncated, corrupt, foreign
        fail(f"--resume {path}: not a readable checkpoint ({type(e).__name__})")
    if not isinstance(checkpoint, dict) or checkpoint.get("algo") != algo or not checkpoint.get("resume"):
        fail(f"--resume {path}: not a resumable {algo} checkpoint")
    if not are_flags_of(checkpoint.get("args"), Args):
        fail(f"--resume {path}: its args are not this script's flags")
    return checkpoint


def restore_training(path, resumed, agent, optimizer, envs, attack_rng):
    """Put the agent, optimizer, normalizers and random states where the checkpoint left them, or one line and exit
    2 where it does not fit. Returns the global step and the iteration to go on from."""
    try:
        agent.load_state_dict(resumed["state_dict"])
        restore_state(resumed["resume"], optimizer, envs, attack_rng)
    except (KeyError, ValueError, TypeError, RuntimeError) as e:
        fail(f"--resume {path}: does not fit this agent ({type(e).__name__})")
    return resumed["global_step"], resumed["iteration"] + 1
