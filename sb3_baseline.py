# The paper's PPO baseline (section 6.3): Stable-Baselines3 PPO with the RL Zoo's tuned HalfCheetah
# hyperparameters and VecNormalize, trained clean (no attack). eval.py attacks it with the same FGSM as TRIDENT,
# through its normalization and its own value network, via load_agent below.
# Hyperparameters: rl-baselines3-zoo hyperparams/ppo.yml, HalfCheetah-v4 entry (../shared/reference/anchors.md).
import math
import os
import time
from dataclasses import asdict, dataclass
from typing import Optional

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn

import plumbing

ALGO = "sb3_baseline"
# rl-baselines3-zoo, ppo.yml, HalfCheetah-v4: normalize true, n_envs 1, 1e6 steps
ZOO = dict(n_steps=512, batch_size=64, gamma=0.98, learning_rate=2.0633e-05, ent_coef=0.000401762, clip_range=0.1,
           n_epochs=20, gae_lambda=0.92, max_grad_norm=0.8, vf_coef=0.58096)
POLICY = dict(log_std_init=-2.0, ortho_init=False, net_arch=dict(pi=[256, 256], vf=[256, 256]))  # + ReLU


@dataclass
class Args:
    exp_name: str = ALGO
    """the name of this experiment (part of the run name)"""
    seed: int = 1
    """seed of the experiment"""
    env_id: str = "HalfCheetah-v5"
    """the id of the environment"""
    total_timesteps: int = 1_000_000
    """total environment steps of the experiment (the Zoo's 1e6)"""
    threads: int = 1
    """torch intra-op threads"""
    output_dir: str = "runs"
    """the run folder runs/<run_name> goes here: tensorboard events, model.zip, vecnormalize.pkl, sb3_baseline.pt"""
    checkpoint_every: int = 100_000
    """also write the checkpoints every N env steps (0: only at the end)"""
    progress: bool = True
    """show SB3's progress bar"""
    capture_video: bool = False
    """whether to capture videos of the agent's performances (into runs/<run_name>/videos; MUJOCO_GL=egl)"""
    track: bool = False
    """if toggled, track the run with Weights & Biases, as CleanRL's --track does (SB3's tensorboard events are
    always written under runs/<run_name>; WANDB_MODE=offline needs no server)"""
    wandb_project_name: str = "trident"
    """the W&B project of --track"""
    wandb_entity: Optional[str] = None
    """the W&B entity (team) of --track"""
    resume: Optional[str] = None
    """a sb3_baseline.pt to go on from (its run folder, flags, optimizer, normalizer and random states; the env's
    own state is not saved, so a resumed run starts a new episode); other flags are ignored"""


def check_args(args):
    plumbing.check_args(args)  # --threads, --checkpoint-every
    if args.total_timesteps < ZOO["n_steps"]:
        plumbing.fail(f"--total-timesteps {args.total_timesteps} is less than one rollout ({ZOO['n_steps']})")


class Agent(nn.Module):
    """SB3's trained policy behind the agent interface eval.py drives. It has no recurrence and no detector: the
    features are the normalized observation and the state passes through untouched."""

    def __init__(self, policy, obs_mean, obs_var, clip_obs, epsilon):
        super().__init__()
        self.policy, self.clip_obs, self.epsilon = policy, clip_obs, epsilon
        self.obs_dim, self.act_dim = obs_mean.shape[0], policy.action_space.shape[0]
        self.register_buffer("obs_mean", obs_mean)
        self.register_buffer("obs_var", obs_var)

    def normalize(self, obs_raw):  # VecNormalize's formula
        obs_norm = (obs_raw - self.obs_mean) / torch.sqrt(self.obs_var + self.epsilon)
        return torch.clamp(obs_norm, -self.clip_obs, self.clip_obs)

    def zero_state(self, batch):
        return torch.zeros(1, batch, 1), torch.zeros(1, batch, 1)

    def step_lstm(self, obs_norm, state, episode_start):
        return obs_norm, state

    def get_value(self, features):
        return self.policy.predict_values(features).squeeze(-1)

    def action_dist(self, features):
        return self.policy.get_distribution(features).distribution  # a torch Normal; .mean: SB3's deterministic action


def save_checkpoint(path, model, vec_normalize, args, global_step):
    """Atomic (temp file, then rename). Tensors and plain values only: torch.load(..., weights_only=True) reads it.
    Holds what --resume needs: the optimizer, both normalizers and the random states."""
    import stable_baselines3

    plumbing.atomic_save({
        "algo": ALGO,
        "args": asdict(args),
        "env_id": args.env_id,
        "zoo_hyperparameters": dict(ZOO),
        "policy_kwargs": {**POLICY, "activation_fn": "ReLU"},
        "state_dict": {k: v.detach().cpu() for k, v in model.policy.state_dict().items()},
        "obs_rms": {"mean": torch.as_tensor(vec_normalize.obs_rms.mean, dtype=torch.float32),
                    "var": torch.as_tensor(vec_normalize.obs_rms.var, dtype=torch.float32),
                    "count": float(vec_normalize.obs_rms.count)},
        "clip_obs": float(vec_normalize.clip_obs),
        "epsilon": float(vec_normalize.epsilon),
        "obs_dim": int(vec_normalize.observation_space.shape[0]),
        "act_dim": int(vec_normalize.action_space.shape[0]),
        "versions": plumbing.versions(stable_baselines3=str(stable_baselines3.__version__)),
        "global_step": int(global_step),
        "resume": {"optimizer": model.policy.optimizer.state_dict(),
                   "ret_rms": {k: float(getattr(vec_normalize.ret_rms, k)) for k in ("mean", "var", "count")},
                   **plumbing.rng_state()},
    }, path)


def restore(checkpoint, model, vec_normalize):
    """The policy, its optimizer, both normalizers, the step count and the random states of a checkpoint."""
    state = checkpoint["resume"]
    model.policy.load_state_dict(checkpoint["state_dict"])
    model.policy.optimizer.load_state_dict(state["optimizer"])
    rms = checkpoint["obs_rms"]
    vec_normalize.obs_rms.mean, vec_normalize.obs_rms.var = rms["mean"].double().numpy(), rms["var"].double().numpy()
    vec_normalize.obs_rms.count = rms["count"]
    for key in ("mean", "var", "count"):
        setattr(vec_normalize.ret_rms, key, state["ret_rms"][key])
    model.num_timesteps = checkpoint["global_step"]
    plumbing.restore_rng(state)


def load_agent(path, checkpoint=None):
    """Rebuild SB3's policy from a checkpoint (data only: weights_only=True). Returns (agent, checkpoint). checkpoint:
    the file's dict if it is read already."""
    from stable_baselines3.common.policies import ActorCriticPolicy

    checkpoint = plumbing.load_checkpoint(path, ALGO, checkpoint)
    env = gym.make(checkpoint["env_id"])
    policy_kwargs = {k: v for k, v in checkpoint["policy_kwargs"].items() if k != "activation_fn"}
    policy = ActorCriticPolicy(env.observation_space, env.action_space, lambda _: 0.0, activation_fn=nn.ReLU,
                               **policy_kwargs)
    env.close()
    policy.load_state_dict(checkpoint["state_dict"])
    rms = checkpoint["obs_rms"]
    agent = Agent(policy.eval(), rms["mean"], rms["var"], checkpoint["clip_obs"], checkpoint["epsilon"])
    return agent.eval(), checkpoint


if __name__ == "__main__":
    args, resumed = plumbing.setup(Args, ALGO, check=check_args)  # one line and exit 2 if bad; --resume: its flags
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import VecNormalize

    run_name = f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir, checkpoint_path = plumbing.start_run(args, run_name, resumed, f"{ALGO}.pt", args.output_dir)  # W&B too
    torch.set_num_threads(args.threads)

    # env setup: one env, VecNormalize on observations and rewards (the Zoo's normalize: true, its gamma)
    video = dict(env_kwargs={"render_mode": "rgb_array"},  # --capture-video: gymnasium's episode schedule
                 wrapper_class=lambda env: gym.wrappers.RecordVideo(env, os.path.join(run_dir, "videos")))
    envs = VecNormalize(make_vec_env(args.env_id, n_envs=1, seed=args.seed, **(video if args.capture_video else {})),
                        gamma=ZOO["gamma"])
    model = PPO("MlpPolicy", envs, policy_kwargs={**POLICY, "activation_fn": nn.ReLU}, seed=args.seed, device="cpu",
                verbose=0, **ZOO)
    if resumed:
        try:
            restore(resumed, model, envs)
        except (KeyError, ValueError, TypeError, RuntimeError) as e:
            plumbing.fail(f"--resume {args.resume}: does not fit this model ({type(e).__name__})")
        from torch.utils.tensorboard import SummaryWriter

        SummaryWriter(run_dir, purge_step=model.num_timesteps + 1).close()  # drop events logged after the checkpoint
    model.set_logger(configure(run_dir, ["tensorboard"]))  # runs/<run_name>/events.out.tfevents.*

    class SaveEvery(BaseCallback):
        """Write the checkpoints every --checkpoint-every env steps, so a crash leaves the last good ones."""

        def _on_step(self):
            if args.checkpoint_every and self.num_timesteps % args.checkpoint_every < envs.num_envs:
                save_checkpoint(checkpoint_path, model, envs, args, self.num_timesteps)
            return True

    start_time, start_step = time.time(), model.num_timesteps
    model.learn(total_timesteps=args.total_timesteps - start_step, callback=SaveEvery(), progress_bar=args.progress,
                reset_num_timesteps=not resumed)
    seconds = time.time() - start_time
    model.save(os.path.join(run_dir, "model.zip"))  # SB3's own files, for SB3 users
    envs.save(os.path.join(run_dir, "vecnormalize.pkl"))
    save_checkpoint(checkpoint_path, model, envs, args, model.num_timesteps)
    returns = [info["r"] for info in model.ep_info_buffer]
    recent = np.mean(returns[-10:]) if returns else math.nan
    sps = int((model.num_timesteps - start_step) / seconds)
    print(f"step {model.num_timesteps} return {recent:.1f} SPS {sps} seconds {seconds:.2f}")
    print(f"model saved to {checkpoint_path}")
    plumbing.finish_run(args, envs)
