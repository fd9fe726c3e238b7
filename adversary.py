# Learned observation attacks, the strongest of the robust-RL protocol, trained against any checkpoint eval.py loads.
#   sa-rl  the "optimal" adversary of Zhang et al. (ICLR 2021, ATLA): a PPO policy that sees the clean normalized
#          observation s and shows the victim s + eps * hardtanh(a); its reward is minus the victim's. With --kappa
#          > 0 it also loses kappa at each step the victim's detector flags: a detector-aware adversary.
#   pa-ad  Sun et al. (ICLR 2022): a PPO director picks a direction d in the victim's action space, and one FGSM step
#          on the victim's policy moves the victim's action toward d.
#   rs     robust Sarsa (Zhang et al., NeurIPS 2020): a Q-function of the victim's own transitions, kept smooth in
#          the action by interval bounds; the attack is PGD that lowers Q(s, mu(s_hat)).
# eps is in the victim's running-normalized units (its statistics, frozen) and every step is attacked, as in the
# protocol (docs/robustness.md). One run trains K adversaries at once: give several values to a per-configuration
# flag (--learning-rate 1e-3 3e-3 1e-2 --victim-actions sample mean: K = 6) and each member of the cross product
# is written as its own checkpoint, runs/<run>/<label>/adversary.pt (runs/<run>/adversary.pt when K = 1).
# `python eval.py VICTIM --protocol robust-rl --adversary ADV.pt` evaluates one.
import itertools
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from types import SimpleNamespace
from typing import List, Literal, Optional

import gymnasium as gym
import mujoco
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import episodes
import plumbing
from attacks import ADVERSARY_ALGO as ALGO
from attacks import KINDS, QNet, attack_scale, pa_ad_delta
RUN_STATE = "run.pt"  # in the run folder: what --resume restores of a PPO run (every member's training state)
# the per-configuration flags (a list each; a run's members are their cross product) -> their name in a label
PER_CONFIG = {"learning_rate": "lr", "value_learning_rate": "vlr", "ent_coef": "ent", "clip_coef": "clip",
              "anneal_lr": "anneal", "victim_actions": "", "kappa": "kappa", "seed": "seed"}


@dataclass
class Args:
    victim: str = ""
    """the checkpoint to attack: any that eval.py loads (the TRIDENT scripts, the mixture, sb3_baseline)"""
    kind: Literal["sa-rl", "pa-ad", "rs"] = "sa-rl"
    """sa-rl: the learned adversary; pa-ad: a learned director with an FGSM actor; rs: robust Sarsa"""
    eps: float = 0.15
    """the attack bound, in the victim's running-normalized units (the protocol's 0.15 on HalfCheetah)"""
    kappa: List[float] = field(default_factory=lambda: [0.0])
    """per configuration. sa-rl, pa-ad: the reward also loses kappa at each step the victim's detector flags at its
    calibrated threshold (0: blind to the detector)"""
    calibration_episodes: int = 20
    """clean episodes that set that threshold (eval.py's defaults: the same threshold eval.py reports at)"""
    calibration_fpr: float = 0.01
    """the false-positive rate of that threshold on those episodes"""
    total_timesteps: int = 1_000_000
    """sa-rl, pa-ad: env steps of training, per adversary (rs: --rs-iterations rollouts)"""
    num_envs: int = 16
    """envs per adversary, stepped side by side with the other adversaries' (one victim forward for all)"""
    num_steps: int = 128
    """steps per env per rollout (num_envs * num_steps = T, 2048 in the protocol)"""
    learning_rate: List[float] = field(default_factory=lambda: [3e-4])
    """per configuration. Adam's step size of the adversary's policy (rs: of its Q)"""
    value_learning_rate: List[float] = field(default_factory=list)
    """per configuration. Adam's step size of the adversary's value network (none given: --learning-rate's, as SB3's
    single optimizer)"""
    anneal_lr: List[bool] = field(default_factory=lambda: [False])
    """per configuration. anneal both step sizes linearly to 0 over the run (CleanRL's schedule)"""
    ent_coef: List[float] = field(default_factory=lambda: [0.0])
    """per configuration. PPO's entropy bonus"""
    clip_coef: List[float] = field(default_factory=lambda: [0.2])
    """per configuration. PPO's surrogate clipping"""
    victim_actions: List[Literal["sample", "mean"]] = field(default_factory=lambda: ["sample"])
    """per configuration. how the victim acts while the adversary trains: sample (stochastic, as published) or mean
    (as it is evaluated)"""
    seed: List[int] = field(default_factory=lambda: [1])
    """per configuration. seed of an adversary's training: its init, its noise, its minibatches (one generator) and
    its envs (seeded seed * 1000 + i)"""
    update_epochs: int = 10
    """epochs per rollout"""
    num_minibatches: int = 32
    """minibatches per epoch"""
    gamma: float = 0.99
    """discount"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    vf_coef: float = 0.5
    """weight of the value loss (it matters only through the gradient clipping: each network has its own columns)"""
    max_grad_norm: float = 0.5
    """each adversary's whole gradient is clipped to this norm (SB3's)"""
    log_std_init: float = 0.0
    """the adversary's initial action log-std"""
    hidden: int = 64
    """width of the two tanh layers of the adversary's policy and value, and of robust Sarsa's Q"""
    max_episode_steps: Optional[int] = None
    """cut the victim's episodes at this many steps (default: the env's own limit, 1000 on HalfCheetah)"""
    rs_eps: float = 0.1
    """rs: radius of the interval bounds around the action (0 for iterations 1-10, ramped up over 11-20)"""
    rs_lambda: float = 1.0
    """rs: weight of the interval-bound regularizer"""
    rs_iterations: int = 30
    """rs: rollouts of the victim's own transitions (30 x 2048 in the protocol)"""
    threads: int = 1
    """torch threads"""
    env_step: Literal["auto", "gymnasium"] = "auto"
    """auto: HalfCheetah's step taken for all envs at once (step_cheetahs) where it gives gymnasium's numbers to the
    bit, checked at start; gymnasium: each env's own env.step"""
    exp_name: str = ALGO
    """the name of this experiment (part of the run name)"""
    output_dir: str = "runs"
    """the run folder runs/<run_name> goes here: each adversary's adversary.pt and curve.png, tensorboard events"""
    checkpoint_every: int = 100_000
    """also write the checkpoints every N env steps (0: only at the end)"""
    init: Optional[str] = None
    """sa-rl, pa-ad: an adversary.pt of the same kind and shape (adversary.py's, or the one trident_atla.py co-trains)
    whose policy and value weights start every member, in place of a fresh initialization; Adam and the reward
    scale start fresh (how far a co-trained adversary is from a fresh one's strength: docs/atla.md)"""
    resume: Optional[str] = None
    """any adversary.pt of a run to go on from: the whole run resumes (its flags, each member's weights, optimizer,
    reward scale and generator); a resumed run starts new episodes; other flags are ignored, but a larger
    --total-timesteps trains a PPO run on to it (a finished run too)"""


def short(value):
    """A number as a label writes it, the shorter of 0.001 and 1e-3."""
    mantissa, exponent = f"{value:e}".split("e")
    return min(f"{value:g}", f"{float(mantissa):g}e{int(exponent)}", key=len)


def configurations(args):
    """The run's members: (label, flags) for each point of the cross product of the PER_CONFIG lists, flags a dict
    of every flag with one value each (what its checkpoint records). The label names the values that vary in the
    run (lr1e-3_mean); it is "" when K = 1."""
    lists = {name: list(getattr(args, name)) for name in PER_CONFIG if name != "value_learning_rate"}
    lists["value_learning_rate"] = list(args.value_learning_rate) or [None]  # None: the member's learning rate
    members = []
    for values in itertools.product(*lists.values()):
        member = {**asdict(args), **dict(zip(lists, values))}
        if member["value_learning_rate"] is None:
            member["value_learning_rate"] = member["learning_rate"]
        label = [f"{PER_CONFIG[name]}{short(value)}" if isinstance(value, (int, float)) and not isinstance(value, bool)
                 else (name if value is True else f"no{name}" if value is False else value)
                 for name, value in zip(lists, values) if len(lists[name]) > 1]
        members.append(("_".join(label), member))
    return members


def check_args(args):
    """plumbing's ranges for every member (rs_eps, rs_lambda and rs_iterations among them, the rollout's minibatches
    and length), and the calibration's."""
    if not args.victim:
        plumbing.fail("--victim is required: the checkpoint to attack")
    for name in PER_CONFIG:
        values = getattr(args, name)
        if name != "value_learning_rate" and not values:
            plumbing.fail(f"--{name.replace('_', '-')} needs at least one value")
        if len(set(values)) != len(values):
            plumbing.fail(f"--{name.replace('_', '-')} gives a value twice: {' '.join(map(str, values))}")
    members = configurations(args)
    if args.kind == "rs" and len(members) > 1:
        plumbing.fail("--kind rs trains one Q-function per run: give one value to each per-configuration flag")
    for _, member in members:
        plumbing.check_args(SimpleNamespace(**member))
        if not (math.isfinite(member["value_learning_rate"]) and member["value_learning_rate"] > 0):
            plumbing.fail(f"--value-learning-rate must be finite numbers > 0, got {member['value_learning_rate']}")
    if args.max_episode_steps is not None and args.max_episode_steps < 1:
        plumbing.fail(f"--max-episode-steps must be >= 1, got {args.max_episode_steps}")
    if not 0 < args.calibration_fpr < 1 or args.calibration_episodes < 0:
        plumbing.fail(f"--calibration-fpr must be in (0, 1) and --calibration-episodes >= 0, got "
                      f"{args.calibration_fpr} and {args.calibration_episodes}")


def load_victim(path):
    """The victim as eval.py loads it (one line and exit 2 on a bad file), and what an adversary records of it."""
    victim, checkpoint = episodes.load(path)
    info = {"path": path, "sha256": checkpoint["sha256"], "algo": checkpoint["algo"], "env_id": checkpoint["env_id"],
            "obs_dim": victim.obs_dim, "act_dim": victim.act_dim}
    return victim.eval(), info


def normalized_ball(victim, eps):
    """The eps ball in the victim's running-normalized units, as a radius per raw dimension (eval.py's)."""
    return attack_scale(victim, eps, None, "normalized")[0]


# ---- the trainer: K PPO adversaries of one kind in one process, against one victim ----
# Member k of a run is one configuration of the cross product of the per-configuration flags (PER_CONFIG). Its
# policy and value weights are row k of one (K, P) tensor, so each layer of all K runs as one torch.baddbmm, and
# each env step runs one victim forward over all K x num_envs envs. Nothing else is shared: member k draws every
# random number (its init, its actions' noise, the victim's, PA-AD's starts, its minibatches) from its own
# generator seeded with its seed, so it trains as it would alone (tests/test_adversary.py checks).


def sb3_layout(obs_dim, out_dim, hidden):
    """name -> shape of the adversary's weights, named and shaped as SB3's MlpPolicy names them (two tanh layers of
    `hidden` for the policy and for the value; a state-independent log-std), the format eval.py loads."""
    layout = {"log_std": (out_dim,)}
    for net in ("policy_net", "value_net"):
        layout.update({f"mlp_extractor.{net}.0.weight": (hidden, obs_dim), f"mlp_extractor.{net}.0.bias": (hidden,),
                       f"mlp_extractor.{net}.2.weight": (hidden, hidden), f"mlp_extractor.{net}.2.bias": (hidden,)})
    layout.update({"action_net.weight": (out_dim, hidden), "action_net.bias": (out_dim,),
                   "value_net.weight": (1, hidden), "value_net.bias": (1,)})
    return layout


class StackedPolicies:
    """K actor-critics of one shape. All weights live in params (K, P); member k's are row k, cut into SB3's
    names and shapes by sb3_layout. Initialized as SB3 does: orthogonal, gain sqrt(2) on the hidden layers, 0.01 on
    the action layer, 1 on the value layer, zero biases, log-std log_std_init."""

    def __init__(self, obs_dim, out_dim, hidden, log_std_init, generators):
        self.layout, offset = {}, 0
        for name, shape in sb3_layout(obs_dim, out_dim, hidden).items():
            self.layout[name] = (offset, shape)
            offset += math.prod(shape)
        self.params = torch.zeros(len(generators), offset)
        gains = {"mlp_extractor": math.sqrt(2), "action_net": 0.01, "value_net": 1.0}
        for k, generator in enumerate(generators):
            for name, (start, shape) in self.layout.items():
                if name.endswith("weight"):
                    weight = nn.init.orthogonal_(torch.empty(shape), gains[name.split(".")[0]], generator=generator)
                    self.params[k, start:start + weight.numel()] = weight.flatten()
            self.params[k, slice(*self.span("log_std"))] = log_std_init
        self.params.requires_grad_(True)

    def span(self, name):
        start, shape = self.layout[name]
        return start, start + math.prod(shape)

    def __call__(self, obs):
        """obs (K, B, obs_dim) -> the policy's mean (K, B, out_dim), its log-std (K, 1, out_dim), the value (K, B).
        One split of params gives every layer's weights as views (one concatenation in the backward pass)."""
        sizes = [math.prod(shape) for _, shape in self.layout.values()]
        w = {name: part.view(-1, *shape) for (name, (_, shape)), part in
             zip(self.layout.items(), self.params.split(sizes, dim=1))}

        def linear(x, layer):  # (K, B, in) -> (K, B, out): one batched matmul for all K members
            return torch.baddbmm(w[f"{layer}.bias"].unsqueeze(1), x, w[f"{layer}.weight"].mT)

        pi = torch.tanh(linear(torch.tanh(linear(obs, "mlp_extractor.policy_net.0")), "mlp_extractor.policy_net.2"))
        vf = torch.tanh(linear(torch.tanh(linear(obs, "mlp_extractor.value_net.0")), "mlp_extractor.value_net.2"))
        return linear(pi, "action_net"), w["log_std"].unsqueeze(1), linear(vf, "value_net").squeeze(-1)

    def state_dict(self, k):
        """Member k's weights under SB3's names: what its checkpoint holds and eval.py's LearnedAttack loads."""
        return {name: self.params[k, slice(*self.span(name))].detach().view(shape).clone()
                for name, (_, shape) in self.layout.items()}

    def load_state_dict(self, k, state):
        with torch.no_grad():
            for name, (_, shape) in self.layout.items():
                self.params[k, slice(*self.span(name))] = state[name].flatten()


def gaussian_log_prob(action, mean, log_std):
    """log N(action; mean, exp(log_std)^2), summed over the action's dimensions (SB3's DiagGaussianDistribution)."""
    return (-0.5 * ((action - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def gaussian_entropy(log_std):  # (K, 1, out_dim) -> (K,)
    return (log_std + 0.5 * (1 + math.log(2 * math.pi))).sum(-1).squeeze(-1)


class StackedAdam:
    """Adam (PyTorch's formula; eps 1e-5, as SB3 sets it) on the (K, P) parameters, every member with its own step
    size: lr is (K, P), so a member's policy and value columns can step at different rates."""

    def __init__(self, params, betas=(0.9, 0.999), eps=1e-5):
        self.params, self.betas, self.eps = params, betas, eps
        self.m, self.v, self.t = torch.zeros_like(params), torch.zeros_like(params), 0

    @torch.no_grad()
    def step(self, lr):
        beta1, beta2 = self.betas
        grad, self.t = self.params.grad, self.t + 1
        self.m.lerp_(grad, 1 - beta1)  # m = beta1 m + (1 - beta1) g
        self.v.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        denom = (self.v / (1 - beta2**self.t)).sqrt_().add_(self.eps)
        self.params.addcdiv_(self.m * (lr / (1 - beta1**self.t)), denom, value=-1.0)


class RewardScale:
    """SB3's VecNormalize(norm_reward=True) for each member: the reward divided by the running std of its
    discounted return, clipped to +-10. returns (K, n); mean, var, count (K,)."""

    def __init__(self, K, n, gamma):
        self.gamma, self.returns = gamma, torch.zeros(K, n, dtype=torch.float64)
        self.mean, self.var, self.count = torch.zeros(K, dtype=torch.float64), torch.ones(K, dtype=torch.float64), \
            torch.full((K,), 1e-4, dtype=torch.float64)

    def __call__(self, rewards, dones):  # (K, n) each
        self.returns = self.returns * self.gamma + rewards
        batch_mean, batch_var, n = self.returns.mean(1), self.returns.var(1, correction=0), rewards.shape[1]
        delta, total = batch_mean - self.mean, self.count + n
        self.mean = self.mean + delta * n / total
        self.var = (self.var * self.count + batch_var * n + delta**2 * self.count * n / total) / total
        self.count = total
        scaled = (rewards / torch.sqrt(self.var[:, None] + 1e-8)).clamp(-10, 10)
        self.returns[dones] = 0.0
        return scaled.float()


def step_cheetahs(envs, actions, obs):
    """gymnasium's HalfCheetahEnv.step (v5) for many envs at once: the same MuJoCo calls and the same arithmetic,
    without the per-call checks, dicts and properties (a large share of the env's time). actions (N, act_dim);
    writes the observations into obs (N, obs_dim) and returns the rewards (N,)."""
    x_before, x_after, nq = np.empty(len(envs)), np.empty(len(envs)), envs[0].model.nq
    for i, (env, action) in enumerate(zip(envs, actions)):
        data = env.data
        x_before[i] = data.qpos[0]
        data.ctrl[:] = action
        mujoco.mj_step(env.model, data, nstep=env.frame_skip)
        mujoco.mj_rnePostConstraint(env.model, data)
        x_after[i] = data.qpos[0]
        obs[i, :nq - 1], obs[i, nq - 1:] = data.qpos[1:], data.qvel  # the x position is not observed
    env = envs[0]
    forward = env._forward_reward_weight * ((x_after - x_before) / env.dt)
    return forward - env._ctrl_cost_weight * np.sum(np.square(actions), axis=1)


def cheetah_step_agrees(env_id, num_envs=4, steps=300):
    """Whether step_cheetahs applies to env_id (gymnasium's HalfCheetah-v5, positions excluded, no rendering) and
    gives env.step's observations and rewards to the bit, on scratch envs stepped both ways with random actions."""
    env = gym.make(env_id).unwrapped
    if type(env).__module__ != "gymnasium.envs.mujoco.half_cheetah_v5" or env.render_mode is not None \
            or not env._exclude_current_positions_from_observation:
        return False
    made = [env, *(gym.make(env_id).unwrapped for _ in range(2 * num_envs - 1))]
    for i, scratch in enumerate(made):
        scratch.reset(seed=i % num_envs)
    rng, act_dim = np.random.default_rng(0), env.action_space.shape[0]
    obs = np.empty((num_envs, env.observation_space.shape[0]), dtype=np.float32)
    for _ in range(steps):
        actions = rng.uniform(-1, 1, (num_envs, act_dim)).astype(np.float32)
        rewards = step_cheetahs(made[num_envs:], actions, obs)
        for i in range(num_envs):
            expected, reward, *_ = made[i].step(actions[i])
            if not (np.array_equal(expected.astype(np.float32), obs[i]) and reward == rewards[i]):
                return False
    return True


class VictimEnvs:
    """K x n copies of the victim's env with the victim inside: the adversaries' vectorized env, member k's envs in
    row k. Each step member k's action becomes the victim's perturbation (sa-rl: eps * a; pa-ad: one FGSM step
    toward the direction a), the victim acts on what it sees (sampling, as published, or its mean:
    --victim-actions), and member k is paid -r_victim - kappa_k * 1[the victim's detector flags the step at its
    calibrated threshold]. An adversary sees the clean observation, normalized by the victim's frozen statistics. The
    victim's LSTM state is reset where an episode starts. The envs are stepped through env.unwrapped and the time
    limit is counted here (gymnasium's wrappers check the API, which these envs need no check of); HalfCheetah's are
    stepped all at once by step_cheetahs where it checks equal (--env-step)."""

    def __init__(self, victim, env_id, kind, radius, members, threshold, generators, num_envs, max_episode_steps=None,
                 env_step="auto"):
        self.victim, self.kind, self.radius, self.threshold, self.generators = victim, kind, radius, threshold, \
            generators
        self.K, self.n = len(members), num_envs
        self.kappa = torch.tensor([m["kappa"] for m in members]).repeat_interleave(num_envs)  # (K * n,)
        self.sample = torch.tensor([m["victim_actions"] == "sample" for m in members]).repeat_interleave(num_envs)
        self.watch = hasattr(victim, "detect") and bool((self.kappa > 0).any())  # the detector runs only if it pays
        made = [gym.make(env_id) for _ in range(self.K * num_envs)]
        self.max_episode_steps = max_episode_steps or made[0].spec.max_episode_steps
        self.low, self.high = made[0].action_space.low, made[0].action_space.high
        self.envs = [env.unwrapped for env in made]
        self.batched = env_step == "auto" and cheetah_step_agrees(env_id)
        self.seeds = [m["seed"] * 1000 + i for m in members for i in range(num_envs)]
        self.finished = [[] for _ in members]  # per member: (victim return, flagged fraction or None) per episode

    def draw(self, draw, width):  # (K * n, width): member k's rows from its own generator
        return torch.cat([draw((self.n, width), generator=g) for g in self.generators])

    def reset(self, seed_offset=0):
        obs = [env.reset(seed=seed + seed_offset)[0] for seed, env in zip(self.seeds, self.envs)]
        self.obs_raw = torch.as_tensor(np.stack(obs), dtype=torch.float32)
        self.state, self.start = self.victim.zero_state(self.K * self.n), torch.ones(self.K * self.n)
        self.features = None  # Phi_{t-1}, for the detector
        self.length = np.zeros(self.K * self.n, dtype=np.int64)
        self.victim_return, self.flags, self.scored = np.zeros((3, self.K * self.n))
        return self.observe()

    def observe(self):  # (K, n, obs_dim)
        return self.victim.normalize(self.obs_raw).view(self.K, self.n, -1)

    def step(self, actions):
        """actions (K, n, out_dim). Returns (next observation (K, n, obs_dim), the adversaries' rewards (K, n),
        dones (K, n), the time limit's cut (K, n), the observation each cut episode ended on (K, n, obs_dim))."""
        action = actions.reshape(self.K * self.n, -1).clamp(-1, 1)  # hardtanh
        if self.kind == "sa-rl":
            delta = self.radius * action
        else:
            noise = self.draw(torch.rand, self.obs_raw.shape[1]) * 2 - 1
            delta = pa_ad_delta(self.victim, self.obs_raw, self.state, self.start, self.radius, action, noise)
        victim_noise = self.draw(torch.randn, self.victim.act_dim)  # drawn in every mode: the streams stay aligned
        with torch.no_grad():
            self.seen_norm = self.victim.normalize(self.obs_raw + delta)
            has_prev = self.start == 0
            self.flagged = torch.zeros(self.K * self.n, dtype=torch.bool)
            if self.watch and self.features is not None:
                self.flagged = (self.victim.detect(self.features, self.seen_norm)[2] > self.threshold) & has_prev
            self.features, self.state = self.victim.step_lstm(self.seen_norm, self.state, self.start)
            dist = self.victim.action_dist(self.features)
            self.victim_action = torch.where(self.sample[:, None], dist.mean + dist.stddev * victim_noise, dist.mean)
        victim_action = np.clip(self.victim_action.numpy(), self.low, self.high)
        next_obs, reward = np.empty(self.obs_raw.shape, dtype=np.float32), np.empty(self.K * self.n)
        terminated, truncated = np.zeros(self.K * self.n, dtype=bool), np.zeros(self.K * self.n, dtype=bool)
        final_obs = np.zeros(self.obs_raw.shape, dtype=np.float32)
        self.length += 1
        if self.batched:  # HalfCheetah never terminates
            reward[:] = step_cheetahs(self.envs, victim_action, next_obs)
        else:
            for i, env in enumerate(self.envs):
                next_obs[i], reward[i], terminated[i], _, _ = env.step(victim_action[i])
        truncated[:] = (self.length >= self.max_episode_steps) & ~terminated
        for i in np.flatnonzero(terminated | truncated):
            final_obs[i] = next_obs[i]
            next_obs[i] = self.envs[i].reset()[0]
        flagged = self.flagged.numpy()
        self.victim_return += reward
        self.flags += flagged
        self.scored += has_prev.numpy() & self.watch
        dones = terminated | truncated
        for i in np.flatnonzero(dones):
            rate = self.flags[i] / self.scored[i] if self.scored[i] else None
            self.finished[i // self.n].append((float(self.victim_return[i]), rate))
            self.victim_return[i] = self.flags[i] = self.scored[i] = self.length[i] = 0
        rewards = -torch.as_tensor(reward, dtype=torch.float32) - self.kappa * self.flagged  # the adversaries' reward
        self.obs_raw, self.start = torch.from_numpy(next_obs), torch.as_tensor(dones, dtype=torch.float32)
        final_norm = self.victim.normalize(torch.from_numpy(final_obs)).view(self.K, self.n, -1)
        shape = (self.K, self.n)
        return (self.observe(), rewards.view(shape), torch.from_numpy(dones).view(shape),
                torch.from_numpy(truncated).view(shape), final_norm)

    def close(self):
        for env in self.envs:
            env.close()


def calibrated_threshold(victim, env_id, args):
    """The logit threshold eval.py calibrates at (its default calibration seeds), or 0 without calibration."""
    if not hasattr(victim, "detect") or args.calibration_episodes == 0:
        return 0.0
    return episodes.calibrate(victim, env_id, args.calibration_episodes, 2_000_000, args.calibration_fpr,
                             progress=False)


def save(path, member, info, threshold, state_dict, out_dim, curve, global_step, resume):
    """One adversary's checkpoint, its own flags in "args" (one value each)."""
    plumbing.atomic_save({
        "algo": ALGO, "kind": member["kind"], "args": member, "victim": info, "eps": member["eps"],
        "attack_space": "normalized", "kappa": member["kappa"], "threshold": threshold, "obs_dim": info["obs_dim"],
        "out_dim": out_dim, "hidden": member["hidden"], "state_dict": state_dict, "curve": curve,
        "global_step": int(global_step), "resume": resume, "versions": plumbing.versions(),
        "adversary_py": plumbing.source_version(__file__),
    }, path)


def init_weights(path, kind, obs_dim, out_dim, hidden):
    """The weights of --init (data only), checked against this run's kind and shapes: one line and exit 2 if not."""
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
        state, found = checkpoint["state_dict"], tuple(checkpoint.get(k) for k in ("kind", "obs_dim", "out_dim",
                                                                                  "hidden"))
    except Exception as e:
        plumbing.fail(f"--init {path}: not an adversary.pt that adversary.py or trident_atla.py wrote "
                      f"({type(e).__name__})")
    layout = sb3_layout(obs_dim, out_dim, hidden)
    if checkpoint.get("algo") != ALGO or not isinstance(state, dict) or set(state) != set(layout):
        plumbing.fail(f"--init {path}: not an adversary.pt that adversary.py or trident_atla.py wrote")
    if found != (kind, obs_dim, out_dim, hidden) or any(tuple(state[n].shape) != shape for n, shape in layout.items()):
        plumbing.fail(f"--init {path}: a {found[0]} adversary of obs_dim {found[1]}, out_dim {found[2]}, hidden "
                      f"{found[3]}; this run trains {kind} of {obs_dim}, {out_dim}, {hidden}")
    return state


def train_ppo(args, members, paths, victim, info, threshold, run_dir, resumed):
    """sa-rl and pa-ad: PPO as SB3 runs it (advantages normalized per minibatch, no value clipping, the gradient
    clipped to --max-grad-norm per member, rewards scaled by VecNormalize, a time-limit cut bootstrapped with
    gamma V(its last observation)) for the K members at once. members: each one's flags; paths: its checkpoint."""
    K, n, T = len(members), args.num_envs, args.num_steps
    batch, out_dim = n * T, victim.obs_dim if args.kind == "sa-rl" else victim.act_dim
    minibatch = batch // args.num_minibatches
    generators = [torch.Generator().manual_seed(m["seed"]) for m in members]
    policies = StackedPolicies(victim.obs_dim, out_dim, args.hidden, args.log_std_init, generators)
    if args.init and not resumed:  # every member starts from the same given weights
        given = init_weights(args.init, args.kind, victim.obs_dim, out_dim, args.hidden)
        for k in range(K):
            policies.load_state_dict(k, given)
    optimizer, reward_scale = StackedAdam(policies.params), RewardScale(K, n, args.gamma)
    curves = [{"step": [], "victim_return": [], "flagged": []} for _ in members]
    global_step = 0
    if resumed:  # the run's state as run.pt left it: each member's weights, Adam moments, reward scale, generator
        for k, state in enumerate(resumed["members"]):
            policies.load_state_dict(k, state["state_dict"])
            optimizer.m[k], optimizer.v[k] = state["adam_m"], state["adam_v"]
            reward_scale.mean[k], reward_scale.var[k], reward_scale.count[k] = state["reward_scale"]
            generators[k].set_state(state["generator"])
            curves[k] = state["curve"]
        optimizer.t, global_step = resumed["adam_t"], resumed["global_step"]
        plumbing.restore_rng(resumed)
    envs = VictimEnvs(victim, info["env_id"], args.kind, normalized_ball(victim, args.eps), members, threshold,
                      generators, n, args.max_episode_steps, args.env_step)
    print("env step: " + ("all envs at once (step_cheetahs, checked equal to env.step)" if envs.batched else
                          "each env's own env.step"), flush=True)
    obs = envs.reset(seed_offset=global_step)  # a resumed run starts new episodes
    start = torch.ones(K, n)
    # the columns of params that are the value network's: they step at the member's value learning rate
    is_value = torch.zeros(policies.params.shape[1], dtype=torch.bool)
    for name in policies.layout:
        if "value_net" in name:
            is_value[slice(*policies.span(name))] = True
    lr = torch.tensor([m["learning_rate"] for m in members])[:, None]  # (K, 1)
    value_lr = torch.tensor([m["value_learning_rate"] for m in members])[:, None]
    anneal = torch.tensor([float(m["anneal_lr"]) for m in members])[:, None]
    ent_coef = torch.tensor([m["ent_coef"] for m in members])  # (K,)
    clip = torch.tensor([m["clip_coef"] for m in members])[:, None]  # (K, 1)
    clip_low, clip_high, entropy_bonus = 1 - clip, 1 + clip, bool((ent_coef != 0).any())
    writer = plumbing.tensorboard(run_dir, args, resumed)
    # storage, member first: (K, T, n, ...)
    obs_b, actions_b = torch.zeros(K, T, n, victim.obs_dim), torch.zeros(K, T, n, out_dim)
    logprobs_b, rewards_b, starts_b, values_b = torch.zeros((4, K, T, n))
    num_updates, first = math.ceil(args.total_timesteps / batch), global_step // batch + 1  # as SB3's
    started = time.time()
    print(f"segment from step {global_step}: {K} adversaries", flush=True)  # its cost: robust_rl_table.py

    def write(step):
        """The run's state first, in one file (a crash between the members' files cannot leave the run out of step),
        then each member's checkpoint, which points to it."""
        state = [{"state_dict": policies.state_dict(k), "adam_m": optimizer.m[k].clone(),
                  "adam_v": optimizer.v[k].clone(), "generator": generators[k].get_state(), "curve": curves[k],
                  "reward_scale": [float(x[k]) for x in (reward_scale.mean, reward_scale.var, reward_scale.count)]}
                 for k in range(K)]
        plumbing.atomic_save({"algo": ALGO, "args": asdict(args), "global_step": step, "adam_t": optimizer.t,
                              "members": state, **plumbing.rng_state()}, os.path.join(run_dir, RUN_STATE))
        for k, (member, path) in enumerate(zip(members, paths)):
            resume = {"run_state": os.path.relpath(os.path.join(run_dir, RUN_STATE), os.path.dirname(path))}
            save(path, member, info, threshold, state[k]["state_dict"], out_dim, curves[k], step, resume)

    for update in range(first, num_updates + 1):
        # ---- rollout: T steps of K x n envs ----
        for t in range(T):
            with torch.no_grad():
                mean, log_std, value = policies(obs)  # (K, n, out_dim), (K, 1, out_dim), (K, n)
                noise = torch.stack([torch.randn(n, out_dim, generator=g) for g in generators])
                action = mean + log_std.exp() * noise
                obs_b[:, t], actions_b[:, t], starts_b[:, t] = obs, action, start
                logprobs_b[:, t], values_b[:, t] = gaussian_log_prob(action, mean, log_std), value
            obs, reward, done, cut, final_obs = envs.step(action)
            reward = reward_scale(reward.double(), done)
            if cut.any():  # a time-limit cut is not the end of the adversary's task: bootstrap, as SB3 does
                with torch.no_grad():
                    reward = reward + args.gamma * policies(final_obs)[2] * cut
            rewards_b[:, t], start = reward, done.float()
        global_step += batch

        # ---- GAE (lambda 0.95, gamma 0.99), as SB3's compute_returns_and_advantage ----
        with torch.no_grad():
            next_value, advantages, last_gae = policies(obs)[2], torch.zeros(K, T, n), 0.0
            for t in reversed(range(T)):
                next_non_start = 1.0 - (start if t == T - 1 else starts_b[:, t + 1])
                following = next_value if t == T - 1 else values_b[:, t + 1]
                delta = rewards_b[:, t] + args.gamma * following * next_non_start - values_b[:, t]
                advantages[:, t] = last_gae = delta + args.gamma * args.gae_lambda * next_non_start * last_gae
            returns = advantages + values_b

        # ---- PPO update: every member's minibatches side by side, (K, minibatch, ...) ----
        flat = lambda x: x.reshape(K, batch, *x.shape[3:])  # noqa: E731  (K, T, n, ...) -> (K, T * n, ...)
        b_obs, b_actions, b_logprobs, b_adv, b_returns = map(flat, (obs_b, actions_b, logprobs_b, advantages, returns))
        schedule = 1.0 - anneal * (update - 1) / num_updates  # (K, 1): 1, or CleanRL's linear annealing to 0
        step_size = torch.where(is_value, value_lr * schedule, lr * schedule)  # (K, P)
        rows = torch.arange(K)[:, None]
        for _ in range(args.update_epochs):
            order = torch.stack([torch.randperm(batch, generator=g) for g in generators])  # (K, batch)
            # each member's data in its own shuffled order, so that minibatch i is the slice [i * size, (i + 1) * size)
            e_obs, e_actions, e_logprobs, e_adv, e_returns = (x[rows, order] for x in
                                                              (b_obs, b_actions, b_logprobs, b_adv, b_returns))
            # advantages normalized within each minibatch (SB3's), all of the epoch's minibatches at once
            e_adv = e_adv.view(K, args.num_minibatches, minibatch)
            e_adv = ((e_adv - e_adv.mean(2, keepdim=True)) / (e_adv.std(2, keepdim=True) + 1e-8)).view(K, batch)
            for mb in (slice(i, i + minibatch) for i in range(0, batch, minibatch)):
                mean, log_std, value = policies(e_obs[:, mb])
                ratio = (gaussian_log_prob(e_actions[:, mb], mean, log_std) - e_logprobs[:, mb]).exp()  # (K, size)
                adv = e_adv[:, mb]
                pg_loss = -torch.min(adv * ratio, adv * ratio.clamp(clip_low, clip_high)).mean(1)  # (K,)
                v_loss = ((value - e_returns[:, mb]) ** 2).mean(1)
                loss = pg_loss + args.vf_coef * v_loss
                if entropy_bonus:  # a state-independent log-std: the entropy is the log-std's alone
                    loss = loss - ent_coef * gaussian_entropy(log_std)
                loss = loss.sum()  # member k's gradient is its own loss's
                policies.params.grad = None
                loss.backward()
                with torch.no_grad():  # clip each member's whole gradient to max_grad_norm (SB3's clip_grad_norm_)
                    norm = policies.params.grad.norm(dim=1, keepdim=True)
                    policies.params.grad.mul_((args.max_grad_norm / (norm + 1e-6)).clamp(max=1.0))
                optimizer.step(step_size)

        # ---- logging: each member's finished episodes of this rollout ----
        for k, curve in enumerate(curves):
            done_episodes, envs.finished[k] = envs.finished[k], []
            flags = [f for _, f in done_episodes if f is not None]
            curve["step"].append(global_step)
            curve["victim_return"].append(float(np.mean([r for r, _ in done_episodes])) if done_episodes else None)
            curve["flagged"].append(float(np.mean(flags)) if flags else None)
            if done_episodes:
                writer.add_scalar(f"adversary/victim_return/{k}", curve["victim_return"][-1], global_step)
        writer.add_scalar("charts/SPS", int(K * (global_step - (first - 1) * batch) / (time.time() - started)),
                          global_step)
        if args.checkpoint_every and global_step % args.checkpoint_every < batch:
            write(global_step)  # then its seconds, which a stop before the closing line would otherwise lose
            print(f"checkpoint at step {global_step}: {K * (global_step - (first - 1) * batch)} steps in "
                  f"{time.time() - started:.1f} s so far", flush=True)
    write(global_step)
    envs.close()
    writer.close()
    return global_step, time.time() - started, K * (num_updates - first + 1) * batch, curves


def sarsa_pairs(obs_b, act_b, rew_b, terminal_b, cut_b, gamma):
    """Robust Sarsa's transitions (s_t, a_t, r_t, s_t+1, a_t+1), each (T * n, ...), from a rollout of n envs:
    obs_b, act_b (T + 1, n, ...), rew_b, terminal_b, cut_b (T, n). Step t + 1 of the same env is paired with step t
    (a buffer flattened env after env and shifted by one would pair an env's last step with the next env's first).
    A time-limit cut has no next action of its episode: valid is 0 there. Rewards are times (1 - gamma): Q then has
    the scale of one step's reward, not of a return (~500 on HalfCheetah, which a few thousand Adam steps cannot
    reach); a positive scale leaves the attack's argmin as it is."""
    T, n = rew_b.shape
    s, a, r = obs_b[:-1].reshape(T * n, -1), act_b[:-1].reshape(T * n, -1), rew_b.flatten() * (1 - gamma)
    s_next, a_next, not_done = obs_b[1:].reshape(T * n, -1), act_b[1:].reshape(T * n, -1), 1 - terminal_b.flatten()
    return s, a, r, s_next, a_next, not_done, (1 - cut_b).flatten()


def train_rs(args, victim, info, checkpoint_path, resumed, run_args):
    """Robust Sarsa on the victim's own transitions (its stochastic policy, clean), rollout by rollout: each is trained
    on for --update-epochs x --num-minibatches with a SmoothL1 TD loss, target r + gamma Q(s', a') of the same env's
    next step (r scaled by 1 - gamma), plus rs_lambda * mean(max(ub - Q, Q - lb)^2) over the action's interval
    ball. args: the one member's flags (a value each)."""
    limit = {"max_episode_steps": args.max_episode_steps} if args.max_episode_steps else {}
    envs = [gym.make(info["env_id"], **limit) for _ in range(args.num_envs)]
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
        s, a, r, s_next, a_next, not_done, valid = sarsa_pairs(obs_b, act_b, rew_b, terminal_b, cut_b, args.gamma)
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
        resume = {"optimizer": optimizer.state_dict(), "iteration": iteration, "run_args": run_args,
                  **plumbing.rng_state()}
        save(checkpoint_path, vars(args), info, 0.0, q.state_dict(), victim.act_dim, curve, iteration * T * n, resume)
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
    """Parse and check the flags, load the victim (and, with --resume, the run's state): one line and exit 2 on bad
    input. Returns (args, None or {"checkpoint": the adversary.pt named, "run": the run's state (sa-rl, pa-ad)},
    victim, what the adversary records of it)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = plumbing.parse_args(Args, argv)
    resumed = None
    train_on = any(a == "--total-timesteps" or a.startswith("--total-timesteps=") for a in argv)
    if args.resume:  # the run goes on with its own flags, in its own folder
        named = plumbing.load_resume(args.resume, ALGO, Args)
        resumed, run_args = {"checkpoint": named, "run": None}, named["resume"].get("run_args")  # rs: in its file
        if "run_state" in named["resume"]:  # sa-rl, pa-ad: the run's state, beside or above each member
            path = os.path.join(os.path.dirname(os.path.abspath(args.resume)), named["resume"]["run_state"])
            try:
                resumed["run"] = torch.load(path, map_location="cpu", weights_only=True)
                run_args = resumed["run"]["args"]
            except Exception as e:
                plumbing.fail(f"--resume {args.resume}: its run state {path} is not readable ({type(e).__name__})")
        if not plumbing.are_flags_of(run_args, Args):
            plumbing.fail(f"--resume {args.resume}: written by an older adversary.py; train it anew")
        budget = run_args["total_timesteps"]
        if train_on and args.total_timesteps < budget:
            plumbing.fail(f"--total-timesteps {args.total_timesteps}: the run to resume has a budget of {budget}; "
                          "a resumed run can only train on")
        if train_on and run_args["kind"] == "rs":
            plumbing.fail("--total-timesteps: rs's budget is --rs-iterations, which a resumed run keeps")
        args = Args(**{**run_args, "resume": args.resume,
                       "total_timesteps": args.total_timesteps if train_on else budget})
    check_args(args)
    victim, info = load_victim(args.victim)
    if resumed and resumed["checkpoint"]["victim"]["sha256"] != info["sha256"]:
        plumbing.fail(f"--resume {args.resume}: trained against another victim than {args.victim}")
    if args.init and args.kind == "rs":
        plumbing.fail("--init: rs trains a Q-function, not a policy to start from")
    if args.init and not resumed:
        init_weights(args.init, args.kind, victim.obs_dim, victim.obs_dim if args.kind == "sa-rl" else victim.act_dim,
                     args.hidden)
    if max(args.kappa) > 0 and not hasattr(victim, "detect"):
        plumbing.fail(f"--kappa {max(args.kappa):g}: the victim {args.victim} has no detector")
    return args, resumed, victim, info


def run_folder(checkpoint_path, K):
    """The run folder of one of its checkpoints: runs/<run>/adversary.pt (K = 1) or runs/<run>/<label>/adversary.pt."""
    folder = os.path.dirname(os.path.abspath(checkpoint_path))
    return folder if K == 1 else os.path.dirname(folder)


def member_paths(run_dir, members):
    return [os.path.join(run_dir, label, "adversary.pt") for label, _ in members]


def main(args, resumed, victim, info):
    """Train the adversaries setup() describes; returns the paths of their checkpoints, one per member."""
    torch.set_num_threads(args.threads)
    torch.distributions.Distribution.set_default_validate_args(False)
    members = configurations(args)
    torch.manual_seed(members[0][1]["seed"])
    np.random.seed(members[0][1]["seed"])
    threshold = resumed["checkpoint"]["threshold"] if resumed else calibrated_threshold(victim, info["env_id"], args)
    run_name = f"{info['env_id']}__{args.exp_name}__{args.kind}__{args.seed[0]}__{int(time.time())}"
    run_dir = run_folder(args.resume, len(members)) if resumed else os.path.join(args.output_dir, run_name)
    paths = member_paths(run_dir, members)
    for path in paths:
        os.makedirs(os.path.dirname(path), exist_ok=True)
    if args.kind == "rs":
        global_step, seconds, steps, curves = train_rs(SimpleNamespace(**members[0][1]), victim, info, paths[0],
                                                       resumed and resumed["checkpoint"], run_args=asdict(args))
        curves = [curves]
    else:
        global_step, seconds, steps, curves = train_ppo(args, [m for _, m in members], paths, victim, info,
                                                        threshold, run_dir, resumed and resumed["run"])
    for (label, member), path, curve in zip(members, paths, curves):
        plot_curve(os.path.join(os.path.dirname(path), "curve.png"), curve,
                   f"{args.kind} (kappa {member['kappa']:g}, lr {member['learning_rate']:g}, victim actions "
                   f"{member['victim_actions']}, seed {member['seed']}, T {args.num_envs * args.num_steps}) vs "
                   f"{os.path.basename(args.victim)}")
        last = next((r for r in reversed(curve["victim_return"]) if r is not None), float("nan"))
        print(f"{label or args.kind}: step {global_step} victim return {last:.1f}, saved to {path}")
    print(f"{len(members)} adversaries, {steps} steps in {seconds:.1f} s: SPS {int(steps / max(seconds, 1e-9))}")
    return paths


if __name__ == "__main__":
    main(*setup())
