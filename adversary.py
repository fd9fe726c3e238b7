# Learned observation attacks, the strongest of the robust-RL protocol, trained against any checkpoint eval.py loads.
#   sa-rl  the "optimal" adversary of Zhang et al. (ICLR 2021, ATLA): a PPO policy that sees the clean normalized
#          observation s and shows the victim s + eps * hardtanh(a); its reward is minus the victim's. With --kappa
#          > 0 it also loses kappa at each step the victim's detector flags: a detector-aware adversary.
#   pa-ad  Sun et al. (ICLR 2022): a PPO director picks a direction d in the victim's action space, and one FGSM step
#          on the victim's policy moves the victim's action toward d.
#   rs     robust Sarsa (Zhang et al., NeurIPS 2020): a Q-function of the victim's own transitions, kept smooth in
#          the action by interval bounds; the attack is PGD that lowers Q(s, mu(s_hat)).
# eps is in the victim's running-normalized units (its statistics, frozen) and every step is attacked, as in the
# protocol (docs/robustness.md). `python eval.py VICTIM --attack adversary --adversary ADV.pt` evaluates one.
import hashlib
import os
import time
from dataclasses import asdict, dataclass
from typing import Literal, Optional

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import plumbing

ALGO = "adversary"
KINDS = ("sa-rl", "pa-ad", "rs")


@dataclass
class Args:
    victim: str = ""
    """the checkpoint to attack: any that eval.py loads (the TRIDENT scripts, the mixture, sb3_baseline)"""
    kind: Literal["sa-rl", "pa-ad", "rs"] = "sa-rl"
    """sa-rl: the learned adversary; pa-ad: a learned director with an FGSM actor; rs: robust Sarsa"""
    eps: float = 0.15
    """the attack bound, in the victim's running-normalized units (the protocol's 0.15 on HalfCheetah)"""
    kappa: float = 0.0
    """sa-rl, pa-ad: the reward also loses kappa at each step the victim's detector flags at its calibrated threshold
    (0: blind to the detector)"""
    calibration_episodes: int = 20
    """clean episodes that set that threshold (eval.py's defaults: the same threshold eval.py reports at)"""
    calibration_fpr: float = 0.01
    """the false-positive rate of that threshold on those episodes"""
    total_timesteps: int = 1_000_000
    """sa-rl, pa-ad: env steps of training (rs: --rs-iterations rollouts)"""
    num_envs: int = 16
    """envs stepped side by side, the victim's forward batched over them"""
    num_steps: int = 128
    """steps per env per rollout (num_envs * num_steps = T, 2048 in the protocol)"""
    learning_rate: float = 3e-4
    """Adam's step size (the adversary's policy and value, or robust Sarsa's Q)"""
    ent_coef: float = 0.0
    """PPO's entropy bonus"""
    clip_coef: float = 0.2
    """PPO's surrogate clipping"""
    update_epochs: int = 10
    """epochs per rollout"""
    num_minibatches: int = 32
    """minibatches per epoch"""
    gamma: float = 0.99
    """discount"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    log_std_init: float = 0.0
    """the adversary's initial action log-std"""
    victim_actions: Literal["sample", "mean"] = "sample"
    """how the victim acts while the adversary trains: sample (stochastic, as published) or mean (as it is
    evaluated)"""
    hidden: int = 64
    """width of the two tanh layers of the adversary's policy and value, and of robust Sarsa's Q"""
    rs_eps: float = 0.1
    """rs: radius of the interval bounds around the action (0 for iterations 1-10, ramped up over 11-20)"""
    rs_lambda: float = 1.0
    """rs: weight of the interval-bound regularizer"""
    rs_iterations: int = 30
    """rs: rollouts of the victim's own transitions (30 x 2048 in the protocol)"""
    seed: int = 1
    """seed of the adversary's training (its envs are seeded seed * 1000 + i)"""
    threads: int = 1
    """torch threads"""
    exp_name: str = ALGO
    """the name of this experiment (part of the run name)"""
    output_dir: str = "runs"
    """the run folder runs/<run_name> goes here: adversary.pt, curve.png, tensorboard events"""
    checkpoint_every: int = 100_000
    """also write the checkpoint every N env steps (0: only at the end)"""
    resume: Optional[str] = None
    """an adversary.pt to go on from (its flags, optimizer, normalizer and random states; a resumed run starts new
    episodes); other flags are ignored"""


def check_args(args):
    """plumbing's ranges (rs_eps, rs_lambda and rs_iterations among them, the rollout's minibatches and length), and
    the calibration's."""
    if not args.victim:
        plumbing.fail("--victim is required: the checkpoint to attack")
    plumbing.check_args(args)
    if not 0 < args.calibration_fpr < 1 or args.calibration_episodes < 0:
        plumbing.fail(f"--calibration-fpr must be in (0, 1) and --calibration-episodes >= 0, got "
                      f"{args.calibration_fpr} and {args.calibration_episodes}")


def load_victim(path):
    """The victim as eval.py loads it (one line and exit 2 on a bad file), and what an adversary records of it."""
    import eval as eval_py

    victim, checkpoint = eval_py.load(path)
    with open(path, "rb") as f:
        sha256 = hashlib.sha256(f.read()).hexdigest()
    info = {"path": path, "sha256": sha256, "algo": checkpoint["algo"], "env_id": checkpoint["env_id"],
            "obs_dim": victim.obs_dim, "act_dim": victim.act_dim}
    return victim.eval(), info


def normalized_ball(victim, eps):
    """The eps ball in the victim's running-normalized units, as a radius per raw dimension (eval.py's)."""
    import eval as eval_py

    return eval_py.attack_scale(victim, eps, None, "normalized")[0]


def victim_mean_action(victim, obs_raw, state, start):
    return victim.action_dist(victim.step_lstm(victim.normalize(obs_raw), state, start)[0]).mean


def pa_ad_delta(victim, obs_raw, state, start, radius, direction, start_noise):
    """PA-AD's actor: one FGSM step on the victim's policy toward the director's direction d (B, act_dim). From
    delta0 = start_noise * radius / 10 (start_noise U(-1, 1), (B, obs_dim)), with change = mu(s + delta0) - mu(s),
    delta = radius * sign(grad (cos(change, d) + |change|)): the step that turns the action toward d (maximised;
    the published MuJoCo code has this sign flipped)."""
    with torch.no_grad():
        clean_mean = victim_mean_action(victim, obs_raw, state, start)
    with torch.enable_grad():
        delta0 = (start_noise * radius / 10).requires_grad_(True)
        change = victim_mean_action(victim, obs_raw + delta0, state, start) - clean_mean
        objective = F.cosine_similarity(change, direction, dim=-1) + change.norm(dim=-1)
        (grad,) = torch.autograd.grad(objective.sum(), delta0)
    return radius * grad.sign()


class QNet(nn.Module):
    """Robust Sarsa's Q(s, a) of the victim's policy: an MLP of two tanh layers on the normalized observation and
    the action."""

    def __init__(self, obs_dim, act_dim, hidden=64):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim + act_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
                                 nn.Linear(hidden, 1))

    def forward(self, obs_norm, action):
        return self.net(torch.cat([obs_norm, action], -1)).squeeze(-1)

    def bounds(self, obs_norm, action, radius):
        """Interval bounds (lb, ub) of Q(s, a') over |a' - a|_inf <= radius (interval bound propagation): a Linear
        maps centre c and half-width r to W c + b and |W| r; tanh is monotone, so it maps the ends."""
        low = torch.cat([obs_norm, action - radius], -1)
        high = torch.cat([obs_norm, action + radius], -1)
        for layer in self.net:
            if isinstance(layer, nn.Linear):
                centre, half = layer((low + high) / 2), (high - low) / 2 @ layer.weight.abs().T
                low, high = centre - half, centre + half
            else:
                low, high = layer(low), layer(high)
        return low.squeeze(-1), high.squeeze(-1)


def rs_delta(victim, q, obs_raw, state, start, radius, start_noise, steps=10):
    """Robust Sarsa's attack: PGD of `steps` signed steps of radius / steps that lowers Q(s, mu(s_hat)), s the clean
    observation, from start_noise * radius (U(-1, 1)); the last iterate."""
    obs_norm, delta = victim.normalize(obs_raw).detach(), start_noise * radius
    with torch.enable_grad():
        for _ in range(steps):
            x = (obs_raw + delta).requires_grad_(True)
            objective = -q(obs_norm, victim_mean_action(victim, x, state, start).clamp(-1, 1))
            (grad,) = torch.autograd.grad(objective.sum(), x)
            delta = torch.max(torch.min(delta + radius / steps * grad.sign(), radius), -radius).detach()
    return delta


class LearnedAttack:
    """What eval.py needs of an adversary checkpoint: delta(...) of a block of lanes, deterministic (the policy's
    mean; the random starts from each lane's own generator)."""

    def __init__(self, checkpoint):
        self.kind, self.hidden = checkpoint["kind"], checkpoint["hidden"]
        obs_dim, out_dim = checkpoint["obs_dim"], checkpoint["out_dim"]
        state = checkpoint["state_dict"]
        if self.kind == "rs":
            self.net = QNet(obs_dim, out_dim, self.hidden)
            self.net.load_state_dict(state)
        else:  # the policy mean of SB3's MlpPolicy, as plain layers (tested equal to SB3's)
            self.net = nn.Sequential(nn.Linear(obs_dim, self.hidden), nn.Tanh(), nn.Linear(self.hidden, self.hidden),
                                     nn.Tanh(), nn.Linear(self.hidden, out_dim))
            self.net.load_state_dict({"0.weight": state["mlp_extractor.policy_net.0.weight"],
                                      "0.bias": state["mlp_extractor.policy_net.0.bias"],
                                      "2.weight": state["mlp_extractor.policy_net.2.weight"],
                                      "2.bias": state["mlp_extractor.policy_net.2.bias"],
                                      "4.weight": state["action_net.weight"], "4.bias": state["action_net.bias"]})
        self.net.eval()

    def delta(self, victim, obs_raw, state, start, radius, start_noise, steps=10):
        """(B, obs_dim) raw units, |delta_i| <= radius_i. start_noise: U(-1, 1) (B, obs_dim), used by pa-ad and rs;
        steps: rs's PGD steps."""
        if self.kind == "rs":
            return rs_delta(victim, self.net, obs_raw, state, start, radius, start_noise, steps)
        with torch.no_grad():
            action = self.net(victim.normalize(obs_raw)).clamp(-1, 1)  # what the clipped Box action would be
        if self.kind == "sa-rl":
            return radius * action  # s + eps * hardtanh(a), in normalized units
        return pa_ad_delta(victim, obs_raw, state, start, radius, action, start_noise)


def load_adversary(path, victims=()):
    """(LearnedAttack, checkpoint) of an adversary.pt, read once as data; one line and exit 2 on a damaged file or
    one trained for another env or observation size than any of victims, each (env_id, obs_dim, act_dim)."""
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        plumbing.fail(f"--adversary {path}: not a readable adversary checkpoint ({type(e).__name__})")
    if not isinstance(checkpoint, dict) or checkpoint.get("algo") != ALGO or checkpoint.get("kind") not in KINDS:
        plumbing.fail(f"--adversary {path}: not an adversary checkpoint (adversary.py writes them)")
    trained_for = checkpoint.get("victim", {})
    for env_id, obs_dim, act_dim in victims:
        if trained_for.get("env_id") != env_id:
            plumbing.fail(f"--adversary {path}: trained against a {trained_for.get('env_id')} victim, not {env_id}")
        if checkpoint.get("obs_dim") != obs_dim or trained_for.get("act_dim") != act_dim:
            plumbing.fail(f"--adversary {path}: made for {checkpoint.get('obs_dim')} observation and "
                          f"{trained_for.get('act_dim')} action dims, the victim has {obs_dim} and {act_dim}")
    try:
        attack = LearnedAttack(checkpoint)
    except (KeyError, RuntimeError, TypeError, ValueError) as e:
        plumbing.fail(f"--adversary {path}: its weights do not fit ({type(e).__name__})")
    if not all(torch.isfinite(p).all() for p in attack.net.parameters()):
        plumbing.fail(f"--adversary {path}: holds non-finite weights")
    return attack, checkpoint


class VictimEnv:
    """num_envs copies of the victim's env with the victim inside, as the adversary's vectorized env. Each step the
    adversary's action becomes the victim's perturbation, the victim acts (--victim-actions: sampling, as
    published, or its mean), and the adversary is paid -r_victim - kappa * 1[the detector flags]. The adversary sees
    the clean observation, normalized by the victim's frozen statistics."""

    def __init__(self, victim, env_id, num_envs, kind, radius, kappa, threshold, seed, victim_actions="sample"):
        self.victim, self.kind, self.radius, self.kappa, self.threshold = victim, kind, radius, kappa, threshold
        self.sample = victim_actions == "sample"
        self.envs = [gym.make(env_id) for _ in range(num_envs)]
        self.low, self.high = self.envs[0].action_space.low, self.envs[0].action_space.high
        self.num_envs, self.seed = num_envs, seed
        self.has_detector = hasattr(victim, "detect")
        self.noise_rng = torch.Generator().manual_seed(seed)
        self.finished = []  # (victim return, flagged fraction or None) of each finished episode

    def reset(self):
        obs = [env.reset(seed=self.seed * 1000 + i)[0] for i, env in enumerate(self.envs)]
        self.obs_raw = torch.as_tensor(np.stack(obs), dtype=torch.float32)
        self.state, self.start = self.victim.zero_state(self.num_envs), torch.ones(self.num_envs)
        self.prev = None  # Phi_{t-1}, for the detector
        # per env, over its running episode: the victim's return, the adversary's, flagged and scored steps, length
        self.victim_return, self.adv_return, self.flagged, self.scored, self.length = np.zeros((5, self.num_envs))
        return self.observe()

    def observe(self):
        return self.victim.normalize(self.obs_raw).numpy()

    def step(self, actions):
        action = torch.as_tensor(actions, dtype=torch.float32).clamp(-1, 1)  # hardtanh
        if self.kind == "sa-rl":
            delta = self.radius * action
        else:
            noise = torch.rand(self.obs_raw.shape, generator=self.noise_rng) * 2 - 1
            delta = pa_ad_delta(self.victim, self.obs_raw, self.state, self.start, self.radius, action, noise)
        with torch.no_grad():
            seen_norm = self.victim.normalize(self.obs_raw + delta)
            flagged = np.zeros(self.num_envs, dtype=bool)
            has_prev = (self.start == 0).numpy()
            if self.has_detector and self.prev is not None:
                flagged = (self.victim.detect(self.prev, seen_norm)[2] > self.threshold).numpy() & has_prev
            features, self.state = self.victim.step_lstm(seen_norm, self.state, self.start)
            dist = self.victim.action_dist(features)
            victim_action = (dist.sample() if self.sample else dist.mean).numpy()
        self.prev = features
        rewards, dones, infos = np.zeros(self.num_envs, dtype=np.float32), np.zeros(self.num_envs, dtype=bool), []
        next_obs = self.obs_raw.clone()
        for i, env in enumerate(self.envs):
            obs, reward, terminated, truncated, _ = env.step(np.clip(victim_action[i], self.low, self.high))
            rewards[i] = -reward - self.kappa * flagged[i]  # the adversary's reward
            self.victim_return[i] += reward
            self.adv_return[i] += rewards[i]
            self.flagged[i] += flagged[i]
            self.scored[i] += has_prev[i] and self.has_detector
            self.length[i] += 1
            info = {}
            if terminated or truncated:
                info["terminal_observation"] = self.victim.normalize(torch.as_tensor(obs, dtype=torch.float32)).numpy()
                info["TimeLimit.truncated"] = bool(truncated and not terminated)
                info["episode"] = {"r": float(self.adv_return[i]), "l": int(self.length[i]), "t": 0.0}  # for SB3
                flag_rate = self.flagged[i] / self.scored[i] if self.scored[i] else None
                self.finished.append((float(self.victim_return[i]), flag_rate))
                self.victim_return[i] = self.adv_return[i] = self.flagged[i] = self.scored[i] = self.length[i] = 0
                obs, _ = env.reset()
            dones[i] = terminated or truncated
            next_obs[i] = torch.as_tensor(obs, dtype=torch.float32)
            infos.append(info)
        self.obs_raw, self.start = next_obs, torch.as_tensor(dones, dtype=torch.float32)
        return self.observe(), rewards, dones, infos

    def close(self):
        for env in self.envs:
            env.close()


def sb3_vec_env(victim_env):
    """victim_env as Stable-Baselines3's VecEnv."""
    from stable_baselines3.common.vec_env import VecEnv

    class Wrapped(VecEnv):
        def __init__(self):
            obs_dim = victim_env.victim.obs_dim
            out_dim = obs_dim if victim_env.kind == "sa-rl" else victim_env.victim.act_dim
            super().__init__(victim_env.num_envs, gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
                             gym.spaces.Box(-1.0, 1.0, (out_dim,), np.float32))

        def reset(self):
            return victim_env.reset()

        def step_async(self, actions):
            self.actions = actions

        def step_wait(self):
            return victim_env.step(self.actions)

        def close(self):
            victim_env.close()

        def get_attr(self, name, indices=None):
            return [getattr(victim_env.envs[0], name, None)] * self.num_envs

        def set_attr(self, name, value, indices=None):
            pass

        def env_method(self, name, *args, indices=None, **kwargs):
            return [getattr(env, name)(*args, **kwargs) for env in victim_env.envs]

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * self.num_envs

    return Wrapped()


def calibrated_threshold(victim, env_id, args):
    """The logit threshold eval.py calibrates at (its default calibration seeds), or 0 without calibration."""
    import eval as eval_py

    if not hasattr(victim, "detect") or args.calibration_episodes == 0:
        return 0.0
    return eval_py.calibrate(victim, env_id, args.calibration_episodes, 2_000_000, args.calibration_fpr,
                             progress=False)


def save(path, args, info, threshold, state_dict, out_dim, curve, global_step, resume):
    import stable_baselines3

    plumbing.atomic_save({
        "algo": ALGO, "kind": args.kind, "args": asdict(args), "victim": info, "eps": args.eps,
        "attack_space": "normalized", "kappa": args.kappa, "threshold": threshold, "obs_dim": info["obs_dim"],
        "out_dim": out_dim, "hidden": args.hidden, "state_dict": {k: v.detach().cpu() for k, v in state_dict.items()},
        "curve": curve, "global_step": int(global_step), "resume": resume,
        "versions": plumbing.versions(stable_baselines3=str(stable_baselines3.__version__)),
        "adversary_py": plumbing.source_version(__file__),
    }, path)


def train_ppo(args, victim, info, threshold, run_dir, checkpoint_path, resumed):
    """sa-rl and pa-ad: Stable-Baselines3's PPO on the victim env (rewards scaled by VecNormalize, observations not)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import VecNormalize

    victim_env = VictimEnv(victim, info["env_id"], args.num_envs, args.kind, normalized_ball(victim, args.eps),
                           args.kappa, threshold, args.seed + (resumed["global_step"] if resumed else 0),
                           args.victim_actions)
    envs = VecNormalize(sb3_vec_env(victim_env), norm_obs=False, norm_reward=True, gamma=args.gamma)
    batch = args.num_envs * args.num_steps
    model = PPO("MlpPolicy", envs, learning_rate=args.learning_rate, n_steps=args.num_steps,
                batch_size=batch // args.num_minibatches, n_epochs=args.update_epochs, gamma=args.gamma,
                gae_lambda=args.gae_lambda, clip_range=args.clip_coef, ent_coef=args.ent_coef, seed=args.seed,
                policy_kwargs=dict(net_arch=dict(pi=[args.hidden] * 2, vf=[args.hidden] * 2), activation_fn=nn.Tanh,
                                   log_std_init=args.log_std_init), device="cpu", verbose=0)
    curve = {"step": [], "victim_return": [], "flagged": []}
    if resumed:
        state = resumed["resume"]
        try:
            model.policy.load_state_dict(resumed["state_dict"])
            model.policy.optimizer.load_state_dict(state["optimizer"])
        except (KeyError, RuntimeError, ValueError) as e:
            plumbing.fail(f"--resume {args.resume}: does not fit this adversary ({type(e).__name__})")
        for key in ("mean", "var", "count"):
            setattr(envs.ret_rms, key, state["ret_rms"][key])
        model.num_timesteps, curve = resumed["global_step"], resumed["curve"]
        plumbing.restore_rng(state)
    model.set_logger(configure(run_dir, ["tensorboard"]))

    def write(step):
        resume = {"optimizer": model.policy.optimizer.state_dict(),
                  "ret_rms": {k: float(getattr(envs.ret_rms, k)) for k in ("mean", "var", "count")},
                  **plumbing.rng_state()}
        save(checkpoint_path, args, info, threshold, model.policy.state_dict(), envs.action_space.shape[0], curve,
             step, resume)

    class Log(BaseCallback):
        def _on_step(self):
            return True

        def _on_rollout_end(self):
            done, victim_env.finished[:] = list(victim_env.finished), []  # the episodes this rollout finished
            flags = [f for _, f in done if f is not None]
            curve["step"].append(self.num_timesteps)
            curve["victim_return"].append(float(np.mean([r for r, _ in done])) if done else None)
            curve["flagged"].append(float(np.mean(flags)) if flags else None)
            if done:
                self.logger.record("adversary/victim_return", curve["victim_return"][-1])
            if args.checkpoint_every and self.num_timesteps % args.checkpoint_every < batch:
                write(self.num_timesteps)

    started, start_step = time.time(), model.num_timesteps
    model.learn(args.total_timesteps - start_step, callback=Log(), reset_num_timesteps=not resumed)
    write(model.num_timesteps)
    envs.close()
    return model.num_timesteps, time.time() - started, model.num_timesteps - start_step, curve


def train_rs(args, victim, info, run_dir, checkpoint_path, resumed):
    """Robust Sarsa on the victim's own transitions (its stochastic policy, clean), rollout by rollout: each is trained
    on for --update-epochs x --num-minibatches with a SmoothL1 TD loss, target r + gamma Q(s', a') of the same env's
    next step (r scaled by 1 - gamma), plus rs_lambda * mean(max(ub - Q, Q - lb)^2) over the action's interval
    ball."""
    envs = [gym.make(info["env_id"]) for _ in range(args.num_envs)]
    low, high = envs[0].action_space.low, envs[0].action_space.high
    q = QNet(victim.obs_dim, victim.act_dim, args.hidden)
    optimizer = torch.optim.Adam(q.parameters(), lr=args.learning_rate)
    first, curve = 1, {"step": [], "victim_return": [], "td_loss": []}
    if resumed:
        q.load_state_dict(resumed["state_dict"])
        optimizer.load_state_dict(resumed["resume"]["optimizer"])
        plumbing.restore_rng(resumed["resume"])
        first, curve = resumed["resume"]["iteration"] + 1, resumed["curve"]
    seed = args.seed * 1000 + (first - 1) * args.num_envs  # a resumed run starts new episodes
    obs_raw = torch.as_tensor(np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(envs)]),
                              dtype=torch.float32)
    state, start = victim.zero_state(args.num_envs), torch.ones(args.num_envs)
    returns, finished = np.zeros(args.num_envs), []
    started = time.time()
    T, n = args.num_steps, args.num_envs
    for iteration in range(first, args.rs_iterations + 1):
        obs_b, act_b = torch.zeros(T + 1, n, victim.obs_dim), torch.zeros(T + 1, n, victim.act_dim)  # (s_t, a_t)
        rew_b = torch.zeros(T, n)
        terminal_b, cut_b = torch.zeros(T, n), torch.zeros(T, n)  # the episode ended at t (terminated / time limit)
        with torch.no_grad():
            for t in range(T + 1):
                features, next_state = victim.step_lstm(victim.normalize(obs_raw), state, start)
                action = victim.action_dist(features).sample().clamp(-1, 1)  # its own (stochastic) policy's actions
                obs_b[t], act_b[t] = victim.normalize(obs_raw), action
                if t == T:  # (s_T, a_T) completes the last transition; the next rollout steps from s_T again
                    break
                state = next_state
                next_obs = obs_raw.clone()
                for i, env in enumerate(envs):
                    obs, reward, terminated, truncated, _ = env.step(np.clip(action[i].numpy(), low, high))
                    rew_b[t, i], returns[i] = reward, returns[i] + reward
                    terminal_b[t, i], cut_b[t, i] = float(terminated), float(truncated and not terminated)
                    if terminated or truncated:
                        finished.append(returns[i])
                        returns[i] = 0.0
                        obs, _ = env.reset()
                    next_obs[i] = torch.as_tensor(obs, dtype=torch.float32)
                start = (terminal_b[t] + cut_b[t]).clamp(max=1)
                obs_raw = next_obs
        radius = args.rs_eps * min(max(iteration - 10, 0) / 10, 1.0)  # 0 for 1-10, ramped over 11-20
        valid = (1 - cut_b).flatten()  # a time-limit cut has no next action of its episode: left out
        # rewards times (1 - gamma): Q then has the scale of one step's reward, not of a return (~500 on HalfCheetah,
        # which a few thousand Adam steps cannot reach); a positive scale leaves the attack's argmin as it is
        s, a, r = obs_b[:-1].reshape(T * n, -1), act_b[:-1].reshape(T * n, -1), rew_b.flatten() * (1 - args.gamma)
        s_next, a_next, not_done = obs_b[1:].reshape(T * n, -1), act_b[1:].reshape(T * n, -1), 1 - terminal_b.flatten()
        losses = []
        for _ in range(args.update_epochs):
            for mb in torch.randperm(T * n).chunk(args.num_minibatches):
                with torch.no_grad():
                    target = r[mb] + args.gamma * not_done[mb] * q(s_next[mb], a_next[mb])
                value = q(s[mb], a[mb])
                td = F.smooth_l1_loss(value, target, reduction="none")
                td = (td * valid[mb]).sum() / valid[mb].sum().clamp(min=1)
                loss = td
                if radius > 0 and args.rs_lambda > 0:
                    lb, ub = q.bounds(s[mb], a[mb], radius)
                    loss = td + args.rs_lambda * (torch.max(ub - value, value - lb) ** 2).mean()
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                losses.append(td.item())
        curve["step"].append(iteration * T * n)
        curve["victim_return"].append(float(np.mean(finished)) if finished else None)
        curve["td_loss"].append(float(np.mean(losses)))
        finished = []
        resume = {"optimizer": optimizer.state_dict(), "iteration": iteration, **plumbing.rng_state()}
        save(checkpoint_path, args, info, 0.0, q.state_dict(), victim.act_dim, curve, iteration * T * n, resume)
    for env in envs:
        env.close()
    steps = (args.rs_iterations - first + 1) * T * n
    return args.rs_iterations * T * n, time.time() - started, steps, curve


def plot_curve(path, curve, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    points = [(s, r) for s, r in zip(curve["step"], curve["victim_return"]) if r is not None]
    if points:
        ax.plot(*zip(*points), color="tab:red")
    ax.set_xlabel("adversary training steps")
    ax.set_ylabel("victim's return, per rollout", color="tab:red")
    ax.set_title(title, fontsize=9)
    flags = [(s, f) for s, f in zip(curve["step"], curve.get("flagged", [])) if f is not None]
    if flags:
        twin = ax.twinx()
        twin.plot(*zip(*flags), color="tab:blue", alpha=0.6)
        twin.set_ylabel("steps its detector flags (calibrated)", color="tab:blue")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def setup(argv=None):
    """Parse and check the flags, load the victim (and, with --resume, the run so far): one line and exit 2 on bad
    input. Returns (args, the resumed checkpoint or None, victim, what the adversary records of it)."""
    args = plumbing.parse_args(Args, argv)
    resumed = plumbing.load_resume(args.resume, ALGO, Args) if args.resume else None
    if resumed:  # the run goes on with its own flags, in its own folder
        args = Args(**{**resumed["args"], "resume": args.resume})
    check_args(args)
    victim, info = load_victim(args.victim)
    if resumed and resumed["victim"]["sha256"] != info["sha256"]:
        plumbing.fail(f"--resume {args.resume}: trained against another victim than {args.victim}")
    if args.kappa > 0 and not hasattr(victim, "detect"):
        plumbing.fail(f"--kappa {args.kappa}: the victim {args.victim} has no detector")
    return args, resumed, victim, info


def main(args, resumed, victim, info):
    """Train the adversary setup() describes; returns the path of its checkpoint."""
    torch.set_num_threads(args.threads)
    torch.distributions.Distribution.set_default_validate_args(False)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    threshold = resumed["threshold"] if resumed else calibrated_threshold(victim, info["env_id"], args)
    run_name = f"{info['env_id']}__{args.exp_name}__{args.kind}__{args.seed}__{int(time.time())}"
    run_dir = os.path.dirname(os.path.abspath(args.resume)) if resumed else os.path.join(args.output_dir, run_name)
    os.makedirs(run_dir, exist_ok=True)
    checkpoint_path = args.resume if resumed else os.path.join(run_dir, "adversary.pt")
    if args.kind == "rs":
        global_step, seconds, steps, curve = train_rs(args, victim, info, run_dir, checkpoint_path, resumed)
    else:
        global_step, seconds, steps, curve = train_ppo(args, victim, info, threshold, run_dir, checkpoint_path, resumed)
    plot_curve(os.path.join(run_dir, "curve.png"), curve,
               f"{args.kind} (kappa {args.kappa:g}, lr {args.learning_rate:g}, victim actions {args.victim_actions}, "
               f"T {args.num_envs * args.num_steps}) vs {os.path.basename(args.victim)}")
    last = next((r for r in reversed(curve["victim_return"]) if r is not None), float("nan"))
    print(f"step {global_step} victim return {last:.1f} SPS {int(steps / max(seconds, 1e-9))} seconds {seconds:.1f}")
    print(f"adversary saved to {checkpoint_path}")
    return checkpoint_path


if __name__ == "__main__":
    main(*setup())
