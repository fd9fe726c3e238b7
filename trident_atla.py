# TRIDENT trained by ATLA's recipe (Zhang et al. 2021, "Robust RL on State Observations with Learned Optimal
# Adversary"), with the SA regularizer (Zhang et al. 2020) and the detector kept: an SA-RL adversary (an MLP policy
# on the clean normalized observation, perturbation eps * sqrt(Var[s]) * hardtanh(a), reward minus the agent's) is
# trained by PPO at the published settings in phases that alternate 1:1 with the agent's (--adv-population: N of
# them, trained in turn, each attacked episode drawing one); in the agent's phases it attacks every step of the
# attacked episodes (--adv-share of them; the others get trident_mixture.py's mixture at --p-attack), and
# --clean-share of the episodes are clean, which the detector needs. The agent's loss adds
# sa_kappa * max over the eps ball (SGLD) of sum(((mu(s_hat) - mu(s)) / sigma)^2), along whole TBPTT sequences. The
# detector labels every perturbed step, the learned adversary's too. The co-trained adversary is written beside
# the agent as adversary.pt, which eval.py --adversary scores. A copy of trident_mixture.py changed only there.
import copy
import math
import os
import random
import time
from dataclasses import dataclass
from typing import Literal, Optional, Tuple

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.distributions import Normal

import plumbing

ALGO = "trident_atla"


@dataclass
class Args:
    exp_name: str = ALGO
    """the name of this experiment (part of the run name)"""
    seed: int = 1
    """seed of the experiment"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = False
    """if toggled, run on CUDA when a GPU is present (off by default: see README, speed)"""
    threads: int = 2
    """torch intra-op threads (2 suits this project's 2-core machine; see README)"""
    accel: Literal["auto", "off"] = "auto"
    """auto: use accel/'s fused unroll where it matches this script's on this agent; off: never (the C rollout
    step is FGSM only: never used here)"""
    track: bool = False
    """if toggled, track the run with Weights & Biases, as CleanRL's --track does (tensorboard events are always
    written under runs/<run_name>; WANDB_MODE=offline needs no server)"""
    wandb_project_name: str = "trident"
    """the W&B project of --track"""
    wandb_entity: Optional[str] = None
    """the W&B entity (team) of --track"""
    capture_video: bool = False
    """whether to capture videos of the agent's performances (env 0, into runs/<run_name>/videos; MUJOCO_GL=egl)"""
    save_model: bool = True
    """write the checkpoint runs/<run_name>/trident.pt"""
    checkpoint_every: int = 10
    """also write the checkpoint every N iterations (0: only at the end)"""
    resume: Optional[str] = None
    """a checkpoint to go on from (its run folder, flags, optimizer, normalizers, random states and iteration; the
    envs' own state is not saved, so a resumed run starts new episodes); other flags are ignored"""

    # Algorithm specific arguments
    env_id: str = "HalfCheetah-v5"
    """the id of the environment"""
    total_timesteps: int = 10_000_000
    """total environment steps of the experiment, the adversary's phases included (ATLA's 5M for the agent at 1:1)"""
    learning_rate: float = 3e-4
    """the learning rate of the optimizer (alpha)"""
    anneal_lr: bool = True
    """linearly anneal the learning rate to 0 (Alg. 1 l.30)"""
    num_envs: int = 8
    """the number of parallel game environments"""
    num_steps: int = 256
    """the number of steps to run in each environment per policy rollout (N_steps); episodes and the LSTM state
    carry over from one rollout to the next, as in CleanRL (Alg. 1 l.3 resets them each iteration)"""
    gamma: float = 0.99
    """the discount factor gamma"""
    gae_lambda: float = 0.95
    """the lambda for the general advantage estimation (lambda_GAE)"""
    num_minibatches: int = 4
    """the number of mini-batches (each holds whole T_seq sequences)"""
    update_epochs: int = 10
    """the K epochs to update the policy"""
    norm_adv: bool = True
    """toggles advantages normalization, per minibatch as in CleanRL (Alg. 1 l.16 normalizes the whole batch)"""
    clip_coef: float = 0.2
    """the surrogate clipping coefficient (epsilon_clip)"""
    clip_vloss: bool = True
    """toggles whether or not to use a clipped loss for the value function (Alg. 1 l.21)"""
    ent_coef: float = 0.0
    """coefficient of the entropy (c_2)"""
    vf_coef: float = 0.5
    """coefficient of the value function (c_1 = 0.5 * vf_coef, as in CleanRL)"""
    max_grad_norm: float = 0.5
    """the maximum norm for the gradient clipping (g_max), of the RL parameters and of the detector's apart"""
    target_kl: Optional[float] = None
    """the target KL divergence threshold (early stop of the epochs)"""

    # TRIDENT specific arguments
    hidden: int = 256
    """LSTM hidden size d_h (also the width of the actor, critic and predictor heads)"""
    log_std_init: float = -1.0
    """initial value of the state-independent action log-std"""
    eps: float = 0.15
    """the attack bound of the learned adversary, of the mixture when --eps-range is not given, and the ball sensor
    noise is clipped to (normalized units by default, see --attack-space)"""
    p_attack: float = 0.3
    """probability that an env is attacked at a step (Alg. 1 l.6)"""
    attack_space: Literal["raw", "normalized"] = "normalized"
    """raw: eps in raw observation units (the paper); normalized: eps in running-normalized units (SA-PPO)"""
    seq_len: int = 32
    """TBPTT sequence length T_seq (must divide num_steps)"""
    tbptt_init: Literal["stored", "zero"] = "stored"
    """state each TBPTT sequence starts from: stored (the rollout's state at that step) or zero (Alg. 1 l.19)"""
    lambda_d: float = 1.0
    """weight lambda_d of the detection loss (Alg. 1 l.26)"""
    pred_coef: float = 0.1
    """weight of the prediction loss inside the detection loss (Alg. 1 l.24)"""
    focal_gamma: float = 2.0
    """focal loss focusing parameter gamma_focal (Alg. 1 l.23)"""
    focal_alpha: float = 0.25
    """focal loss weight alpha on the attacked class (Alg. 1 l.23)"""

    # the mixture (each piece off: the paper's algorithm)
    attacks: Tuple[Literal["fgsm", "pgd", "random", "mad", "adaptive"], ...] = ("fgsm", "pgd", "random", "mad")
    """each attacked step draws one of these, uniformly (the paper: fgsm only; adaptive: pgd that keeps the
    detector's logit under 0). pgd and mad take k steps of eps/k from a uniform start in the ball and keep the last
    iterate (eval.py's up to commit 004144c), weaker than eval.py's --attack pgd now (docs/detector.md)"""
    eps_range: Optional[Tuple[float, float]] = None
    """each step the mixture attacks draws its eps uniformly from [low, high] (paper 8.2); none: always --eps (the
    learned adversary's is always --eps)"""
    attack_steps: int = 10
    """k, the steps of pgd and mad (step size eps/k)"""
    noise_prob: float = 0.3
    """probability that a clean step gets gaussian sensor noise, labelled clean (0: none, the paper)"""
    noise_std: float = 0.075
    """std of that noise in the units of --eps (eval.py's default eps/2), clipped to the --eps ball"""
    kappa: float = 1.0
    """adaptive: weight of the detector penalty, maximise -V - kappa * max(0, logit), as eval.py's"""

    # the learned adversary (ATLA; the defaults are config_halfcheetah_atla_lstm_sappo.json's but its policy's lr and
    # entropy, which are adversary.py's strongest measured SA-RL configuration: docs/atla.md)
    clean_share: float = 0.2
    """probability that an episode of the agent's phases is not attacked at all: the detector's clean steps"""
    adv_share: float = 1.0
    """probability that another episode of the agent's phases is attacked at every step by the learned adversary
    (1.0: ATLA's; its own phases attack every episode); the rest get the mixture at --p-attack"""
    agent_iterations: int = 1
    """iterations of each agent phase (the agent learns, the adversary is fixed)"""
    adversary_iterations: int = 1
    """iterations of each adversary phase (the adversary learns on every env, the agent is fixed); their env steps
    count in --total-timesteps"""
    eps_warmup: float = 0.75
    """the share of the iterations over which the SA regularizer's eps grows linearly from 0 to --eps (0: none; ATLA's
    ramp is the regularizer's alone: its adversary attacks at full eps from the first iteration)"""
    attack_warmup: bool = False
    """if toggled, the learned adversary's and the mixture's eps follow the same ramp (this script's earlier default;
    docs/atla.md compares the two)"""
    adv_hidden: int = 64
    """width of the adversary's two tanh layers (policy and value), as SB3's MlpPolicy and adversary.py"""
    adv_log_std_init: float = 0.0
    """initial log-std of the adversary's actions"""
    adv_learning_rate: float = 3e-4
    """the adversary's Adam learning rate of its policy (not annealed; ATLA's 1e-2 widens its log-std: docs)"""
    adv_value_learning_rate: float = 3e-4
    """the adversary's Adam learning rate of its value network"""
    adv_ent_coef: float = 0.0
    """the adversary's PPO entropy bonus (ATLA's: 1e-3)"""
    adv_clip_coef: float = 0.2
    """the adversary's PPO surrogate clipping"""
    adv_update_epochs: int = 10
    """the adversary's PPO epochs per phase iteration"""
    adv_num_minibatches: int = 32
    """the adversary's PPO minibatches (of single steps: it has no memory): 320 Adam steps per 2048, as adversary.py"""
    adv_agent_phase_actions: Literal["mean", "sample"] = "mean"
    """how the adversary acts in the agent's phases: its mean (as eval.py scores it) or a sample (as it trains)"""
    adv_victim_actions: Literal["sample", "mean"] = "sample"
    """how the agent acts in the adversary's phases, where it does not learn: a sample (ATLA's) or its mean (as
    eval.py scores it, and as adversary.py --victim-actions mean trains a fresh adversary)"""
    adv_population: int = 1
    """N co-trained adversaries (1: ATLA's one): each attacked episode of the agent's phases draws one of them, and
    the adversary phases train them in turn, each on every env of its phase; written adversary.pt, adversary_1.pt"""
    adv_reset_every: int = 0
    """re-initialize the adversaries (weights and optimizer) every this many cycles, counted back from the last, so
    that the final one has learned in the last cycles alone (0: never, ATLA's; 488 cycles: a fresh SA-RL's 1M steps)"""
    adv_final_iterations: int = 0
    """adversary-only iterations after the last agent update, the agent's weights and statistics held, so that
    adversary.pt ends as a real attack on the final agent (488: a fresh SA-RL's 1M steps; 0: none, ATLA's); their env
    steps come on top of --total-timesteps"""
    adv_final_reset: bool = False
    """if toggled, the adversaries start afresh (weights and optimizer) at the final phase's start, so that
    adversary.pt ends as a fresh SA-RL adversary of --adv-final-iterations trained against the final agent"""
    adv_lag: int = 0
    """the agent's phases are attacked by the adversaries as they were this many cycles ago (0: as they are, ATLA's),
    so that each adversary phase trains against an agent that has not yet answered what it learns"""

    # the SA regularizer (SA-PPO)
    sa_kappa: float = 0.03
    """weight of the SA regularizer (0: off)"""
    sa_steps: int = 2
    """SGLD steps of the regularizer's inner maximization, each eps/sa_steps, in normalized units"""
    sa_detach_std: bool = False
    """if toggled, the regularizer's sigma takes no gradient (this script's earlier default; off: SA-PPO's and
    ATLA's, the term then also holds sigma up)"""

    # to be filled in runtime
    batch_size: int = 0
    """the batch size (computed in runtime)"""
    minibatch_size: int = 0
    """the mini-batch size in samples (computed in runtime)"""
    num_iterations: int = 0
    """the number of iterations (computed in runtime)"""


def make_env(env_id, video_dir=None):
    def thunk():
        if video_dir:  # --capture-video, env 0: gymnasium's schedule (episodes 0, 1, 8, 27, ..., 1000, 2000, ...)
            return gym.wrappers.RecordVideo(gym.make(env_id, render_mode="rgb_array", disable_env_checker=True),
                                           video_dir)
        return gym.make(env_id, disable_env_checker=True)  # checked once by check_env

    return thunk


def make_envs(env_id, num_envs, gamma, video_dir=None):
    """Same-step autoreset: the obs after a done is the new episode's first, the finished episode's last is
    info["final_obs"] (gymnasium 1.x). No observation wrapper: normalization lives in the Agent (Alg. 1 note 1)."""
    envs = gym.vector.SyncVectorEnv([make_env(env_id, video_dir if i == 0 else None) for i in range(num_envs)],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    envs = gym.wrappers.vector.RecordEpisodeStatistics(envs)  # raw returns, before reward scaling
    envs = gym.wrappers.vector.NormalizeReward(envs, gamma=gamma)
    return gym.wrappers.vector.ClipReward(envs, -10, 10)


def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    """Shared LSTM backbone f_theta feeding actor, critic and the predictive detector (g_phi, d_phi).

    Observations enter raw; the running normalization is part of the agent, so an attack on the raw
    observation is differentiated through it and a checkpoint carries its statistics.
    """

    def __init__(self, obs_dim, act_dim, hidden=256, log_std_init=-1.0, clip_obs=10.0):
        super().__init__()
        self.obs_dim, self.act_dim, self.hidden, self.clip_obs = obs_dim, act_dim, hidden, clip_obs
        # running mean/var of the clean raw observations (as gymnasium's NormalizeObservation)
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_var", torch.ones(obs_dim))
        self.register_buffer("obs_count", torch.tensor(1e-4))
        self.lstm = nn.LSTM(obs_dim, hidden)  # f_theta
        for name, param in self.lstm.named_parameters():
            if "bias" in name:
                nn.init.constant_(param, 0)
            elif "weight" in name:
                nn.init.orthogonal_(param, 1.0)
        self.actor_mean = nn.Sequential(  # pi_theta: mean through tanh
            layer_init(nn.Linear(hidden, hidden)), nn.Tanh(), layer_init(nn.Linear(hidden, act_dim), std=0.01),
            nn.Tanh(),
        )
        self.actor_logstd = nn.Parameter(torch.full((1, act_dim), log_std_init))  # state-independent
        self.critic = nn.Sequential(  # V_theta
            layer_init(nn.Linear(hidden, hidden)), nn.Tanh(), layer_init(nn.Linear(hidden, 1), std=1.0),
        )
        self.predictor = nn.Sequential(  # g_phi(Phi_{t-1}) -> s_hat_t, normalized observation space
            layer_init(nn.Linear(hidden, hidden)), nn.Tanh(), layer_init(nn.Linear(hidden, obs_dim), std=0.01)
        )
        self.residual_analyzer = nn.Sequential(  # d_phi(res_t) -> attack logit
            layer_init(nn.Linear(obs_dim, 64)), nn.Tanh(), layer_init(nn.Linear(64, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, 1), std=1.0),
        )

    def normalize(self, obs_raw):
        return torch.clamp((obs_raw - self.obs_mean) / torch.sqrt(self.obs_var + 1e-8), -self.clip_obs, self.clip_obs)

    @torch.no_grad()
    def update_obs_rms(self, obs_raw):
        """Merge a batch (batch, obs_dim) of clean observations into the running mean and variance."""
        batch_mean, batch_var, batch_count = obs_raw.mean(0), obs_raw.var(0, correction=0), obs_raw.shape[0]
        delta, count = batch_mean - self.obs_mean, self.obs_count
        total = count + batch_count
        sum_of_squares = self.obs_var * count + batch_var * batch_count + delta**2 * count * batch_count / total
        self.obs_var.copy_(sum_of_squares / total)
        self.obs_mean.add_(delta * batch_count / total)
        self.obs_count.copy_(total)

    def zero_state(self, batch):
        return tuple(torch.zeros(1, batch, self.hidden, device=self.obs_mean.device) for _ in range(2))

    def step_lstm(self, obs_norm, lstm_state, episode_start):
        """One step for a batch of envs. obs_norm (B, obs_dim), episode_start (B,) in {0, 1}.
        The state is zeroed where a new episode starts (Alg. 1 l.13). Returns Phi_t (B, d_h), (h, c)."""
        keep = (1.0 - episode_start).view(1, -1, 1)
        out, lstm_state = self.lstm(obs_norm.unsqueeze(0), (lstm_state[0] * keep, lstm_state[1] * keep))
        return out[0], lstm_state

    def step_lstm_cell(self, obs_norm, lstm_state, episode_start):
        """Phi_t of step_lstm, written out as the LSTM cell's equations on the same weights: equal up to float
        rounding (tested), and its backward is a few matmuls, several times cheaper than nn.LSTM's for one step
        (the inner steps of pgd and mad)."""
        keep = (1.0 - episode_start).view(-1, 1)
        h, c = lstm_state[0][0] * keep, lstm_state[1][0] * keep
        gates = F.linear(obs_norm, self.lstm.weight_ih_l0, self.lstm.bias_ih_l0) + F.linear(
            h, self.lstm.weight_hh_l0, self.lstm.bias_hh_l0)
        i, f, g, o = gates.chunk(4, dim=1)  # PyTorch's gate order
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        return torch.sigmoid(o) * torch.tanh(c)

    def unroll(self, obs_norm, starts, init_state):
        """TBPTT unroll (Alg. 1 l.19) of whole sequences from init_state, resetting where starts[t] = 1.
        obs_norm (T, B, obs_dim), starts (T, B), init_state (1, B, d_h) x 2. Returns Phi (T, B, d_h)."""
        features, lstm_state = [], init_state
        for t in range(obs_norm.shape[0]):
            phi, lstm_state = self.step_lstm(obs_norm[t], lstm_state, starts[t])
            features.append(phi)
        return torch.stack(features)

    def get_value(self, features):
        return self.critic(features).squeeze(-1)

    def action_dist(self, features):
        mean = self.actor_mean(features)
        return Normal(mean, self.actor_logstd.expand_as(mean).exp())

    def detect(self, prev_features, obs_norm):
        """s_hat_t = g_phi(Phi_{t-1}); res_t = s_t - s_hat_t; logit of P(attacked) = d_phi(res_t) (Alg. 1 l.22)."""
        obs_pred = self.predictor(prev_features)
        residual = obs_norm - obs_pred
        return obs_pred, residual, self.residual_analyzer(residual).squeeze(-1)


class Adversary(nn.Module):
    """The learned SA-RL adversary: a policy on the clean normalized observation whose action a perturbs it by
    eps * sqrt(Var[s]) * hardtanh(a) (in raw units), with a value head; PPO trains it on minus the agent's reward."""

    def __init__(self, obs_dim, hidden=64, log_std_init=0.0):
        super().__init__()
        self.actor_mean = nn.Sequential(
            layer_init(nn.Linear(obs_dim, hidden)), nn.Tanh(), layer_init(nn.Linear(hidden, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, obs_dim), std=0.01),
        )
        self.actor_logstd = nn.Parameter(torch.full((1, obs_dim), log_std_init))
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs_dim, hidden)), nn.Tanh(), layer_init(nn.Linear(hidden, hidden)), nn.Tanh(),
            layer_init(nn.Linear(hidden, 1), std=1.0),
        )

    def get_value(self, obs_norm):
        return self.critic(obs_norm).squeeze(-1)

    def dist(self, obs_norm):
        mean = self.actor_mean(obs_norm)
        return Normal(mean, self.actor_logstd.expand_as(mean).exp())


def uniform_in_ball(rng, radius):
    """Uniform in the box |delta_i| <= radius_i (B, obs_dim), drawn from the numpy generator the attack mask uses."""
    return torch.from_numpy(rng.uniform(-1.0, 1.0, tuple(radius.shape))).float().to(radius.device) * radius


def perturb(agent, obs_raw, lstm_state, episode_start, radius, kinds, steps, rng, prev_features=None, kappa=1.0):
    """The attacks for a batch of envs (B, obs_dim), env i attacked by kinds[i]: obs_raw + delta, |delta_i| <= radius_i.
    fgsm: Alg. 1 l.7-8, one signed step on -V; random: uniform in the ball; pgd: `steps` signed steps of radius/steps
    on -V from a random start, projected back on the ball, the last iterate (weaker than eval.py's pgd, the best
    iterate of attacks.py); mad: the same on KL(pi(clean) || pi(attacked)). pgd and
    mad share each step's backward (an env's gradient is its own objective's: envs are independent); adaptive: pgd
    minus kappa * max(0, detector logit given prev_features, Phi_{t-1}), keeping the lowest-V iterate the detector
    does not flag (pgd at an episode's first step). The gradient goes through the normalization and the
    LSTM from each env's own state, which is not advanced."""
    obs_seen = obs_raw.clone()
    for name in ("random", "fgsm", "iterative"):
        idx = torch.tensor([kind == name or (name == "iterative" and kind in ("pgd", "mad", "adaptive"))
                            for kind in kinds],
                           device=obs_raw.device).nonzero().squeeze(1)
        if len(idx) == 0:
            continue
        obs, r, start = obs_raw[idx], radius[idx], episode_start[idx]
        state = (lstm_state[0][:, idx], lstm_state[1][:, idx])
        if name == "random":
            obs_seen[idx] = obs + uniform_in_ball(rng, r)
            continue
        with torch.enable_grad():
            if name == "fgsm":
                x = obs.clone().requires_grad_(True)
                features, _ = agent.step_lstm(agent.normalize(x), state, start)
                (grad,) = torch.autograd.grad(-agent.get_value(features).sum(), x)  # envs independent: own grads
                obs_seen[idx] = obs + r * grad.sign()  # l.7's division by sqrt(Var[s]) changes no sign
                continue
            is_mad = torch.tensor([kinds[i] == "mad" for i in idx.tolist()], device=obs_raw.device)
            watch = torch.tensor([kinds[i] == "adaptive" for i in idx.tolist()], device=obs_raw.device) & (start == 0)
            prev = prev_features[idx] if prev_features is not None and watch.any() else None
            clean_dist = agent.action_dist(agent.step_lstm_cell(agent.normalize(obs), state, start))
            delta = uniform_in_ball(rng, r)  # random start in the ball
            best, best_value = delta, torch.full_like(start, math.inf)  # adaptive: the quiet iterate with lowest V

            def keep_if_better(delta, values, logits):
                quiet_and_lower = watch & (logits <= 0.0) & (values < best_value)
                return torch.where(quiet_and_lower[:, None], delta, best), torch.where(quiet_and_lower, values,
                                                                                      best_value)

            for k in range(steps):
                x = (obs + delta).requires_grad_(True)
                x_norm = agent.normalize(x)
                features = agent.step_lstm_cell(x_norm, state, start)
                values = agent.get_value(features)
                kl = torch.distributions.kl_divergence(clean_dist, agent.action_dist(features)).sum(-1)
                objective = torch.where(is_mad, kl, -values)  # mad: move the actions; pgd and adaptive: lower V
                if prev is not None:
                    logits = agent.detect(prev, x_norm)[2]
                    objective = objective - kappa * torch.where(watch, torch.relu(logits), 0.0)
                    if k > 0:  # delta is the iterate of step k
                        best, best_value = keep_if_better(delta.detach(), values.detach(), logits.detach())
                (grad,) = torch.autograd.grad(objective.sum(), x)
                delta = torch.max(torch.min(delta + r / steps * grad.sign(), r), -r)  # project back on the ball
            if prev is not None:  # the last iterate, then the best quiet one where there is one
                with torch.no_grad():
                    x_norm = agent.normalize(obs + delta)
                    values = agent.get_value(agent.step_lstm_cell(x_norm, state, start))
                    best, best_value = keep_if_better(delta, values, agent.detect(prev, x_norm)[2])
                delta = torch.where(torch.isfinite(best_value)[:, None], best, delta)
            obs_seen[idx] = obs + delta
    return obs_seen


@torch.no_grad()
def rollout_step(agent, obs_raw, lstm_state, episode_start, attack_mask, attack_kind, attack_eps, noise_mask, args,
                 rng, prev_features, learned_mask, learned_direction, learned_eps, update_stats=True):
    """Alg. 1 l.5-10 for every env at once, under the mixture and the learned adversary. attack_mask (B,) bool;
    attack_kind (B,) indices into args.attacks; attack_eps (B,), the mixture's; noise_mask (B,) bool: sensor noise
    on the steps not attacked; learned_mask (B,) bool: the envs the learned adversary attacks instead, by
    learned_direction (B, obs_dim), its hardtanh(a), at learned_eps (a float: --eps, ramped only with --attack-warmup);
    prev_features (B, d_h): Phi_{t-1}, for the adaptive attack's detector; update_stats: off in the final adversary
    phase, which holds the agent as eval.py does. Returns what the rollout stores, in this
    order: seen_norm (B, obs_dim), the normalized observation the agent saw; clean_norm, the normalized clean one
    (the predictor's target); Phi_t (B, d_h); the new LSTM state; a_t (B, act_dim); y_t (B,), attacked or not."""
    if update_stats:
        agent.update_obs_rms(obs_raw)  # statistics of clean observations only
    unit = torch.sqrt(agent.obs_var + 1e-8) if args.attack_space == "normalized" else torch.ones_like(agent.obs_var)
    kinds = [args.attacks[k] if attacked and not learned else "none"
             for k, attacked, learned in zip(attack_kind, attack_mask.tolist(), learned_mask.tolist())]
    radius = attack_eps[:, None] * unit  # (B, obs_dim), raw units
    obs_seen = perturb(agent, obs_raw, lstm_state, episode_start, radius, kinds, args.attack_steps, rng,
                       prev_features, args.kappa)  # l.6-9
    learned = obs_raw + learned_eps * unit * learned_direction  # s + eps hardtanh(a)
    obs_seen = torch.where(learned_mask[:, None], learned, obs_seen)
    seen_norm, clean_norm = agent.normalize(obs_seen), agent.normalize(obs_raw)
    attacked = (seen_norm != clean_norm).any(1)  # y_t = 1 where the agent saw a perturbation, not where one was tried
    noisy = (noise_mask & ~attack_mask & ~learned_mask).nonzero().squeeze(1)
    if len(noisy) > 0:  # sensor noise, clipped to the eps ball: it changes what the agent sees, not y_t
        ball = args.eps * unit
        noise = torch.from_numpy(rng.standard_normal((len(noisy), agent.obs_dim))).float().to(unit.device)
        noise = noise * args.noise_std * unit
        seen_norm[noisy] = agent.normalize(obs_raw[noisy] + torch.max(torch.min(noise, ball), -ball))
    features, lstm_state = agent.step_lstm(seen_norm, lstm_state, episode_start)  # l.10
    action = agent.action_dist(features).sample()  # a_t ~ pi_theta_old(Phi_t)
    return seen_norm, clean_norm, features, lstm_state, action, attacked


def compute_gae(rewards, values, starts, next_value, next_start, gamma, gae_lambda):
    """Alg. 1 l.16. rewards, values, starts: (num_steps, num_envs); starts[t] = 1 when obs[t] begins an
    episode, so the episode ended at step t - 1. Truncated steps carry their bootstrap in the reward."""
    num_steps = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    lastgaelam = 0
    for t in reversed(range(num_steps)):
        if t == num_steps - 1:
            nextnonterminal, nextvalues = 1.0 - next_start, next_value
        else:
            nextnonterminal, nextvalues = 1.0 - starts[t + 1], values[t + 1]
        delta = rewards[t] + gamma * nextvalues * nextnonterminal - values[t]
        advantages[t] = lastgaelam = delta + gamma * gae_lambda * nextnonterminal * lastgaelam
    return advantages, advantages + values


def focal_loss(logits, labels, alpha=0.25, gamma=2.0):
    """Alg. 1 l.23, per element: alpha_t (1 - p_t)^gamma BCE, alpha on the attacked class (y = 1)."""
    bce = F.binary_cross_entropy_with_logits(logits, labels, reduction="none")
    p = torch.sigmoid(logits)
    p_t = labels * p + (1 - labels) * (1 - p)
    alpha_t = labels * alpha + (1 - labels) * (1 - alpha)
    return alpha_t * (1 - p_t) ** gamma * bce


def truncation_bootstrap(agent, final_obs, lstm_state, idx, gamma):
    """gamma * V(final_obs) for the envs idx whose episode a time limit cut: one more LSTM step from each episode's
    own state (the state after its last step; the reset at the next step is for the new episode)."""
    with torch.no_grad():
        final_state = (lstm_state[0][:, idx], lstm_state[1][:, idx])
        no_start = torch.zeros(len(idx), device=final_obs.device)
        final_features, _ = agent.step_lstm(agent.normalize(final_obs), final_state, no_start)
        return gamma * agent.get_value(final_features)


def detection_loss(agent, features, obs_norm, clean_norm, labels, has_prev, args):
    """Alg. 1 l.22-25 over whole sequences (T, B, ...): s_hat_t = g_phi(detach(Phi_{t-1})) is set against s_t (the
    residual of what arrived) and the clean s_t (the prediction's target), t = 1..T-1, where Phi_{t-1} is of the
    same episode (has_prev). Returns L_detect = L_focal + pred_coef * L_pred, and both parts."""
    obs_pred, _, det_logits = agent.detect(features[:-1].detach(), obs_norm[1:])  # Phi_{t-1} with s_t
    valid = has_prev[1:]
    num_valid = valid.sum().clamp(min=1)
    focal = (focal_loss(det_logits, labels[1:], args.focal_alpha, args.focal_gamma) * valid).sum() / num_valid
    pred_loss = (((obs_pred - clean_norm[1:]) ** 2).mean(-1) * valid).sum() / num_valid
    return focal + args.pred_coef * pred_loss, focal, pred_loss


def clip_grad_norms(agent, max_grad_norm):
    """l.27's gradient clip, on the RL parameters (backbone, actor, critic) and on the detector's apart: the
    detector's gradients never reach the backbone, so they must not scale the RL step either. Returns both norms."""
    detector = {id(p) for p in [*agent.predictor.parameters(), *agent.residual_analyzer.parameters()]}
    rl_params = [p for p in agent.parameters() if id(p) not in detector]
    detector_params = [p for p in agent.parameters() if id(p) in detector]
    return (nn.utils.clip_grad_norm_(rl_params, max_grad_norm, foreach=True),
            nn.utils.clip_grad_norm_(detector_params, max_grad_norm, foreach=True))


def evaluate_sequences(agent, unroll, obs_norm, starts, actions, init_state):
    """The update's forward over whole TBPTT sequences (T, B, ...): features, log-probs, entropy, values."""
    features = unroll(agent, obs_norm, starts, init_state)
    dist = agent.action_dist(features)
    return features, dist.log_prob(actions).sum(-1), dist.entropy().sum(-1), agent.get_value(features)


def sgld_delta(agent, obs_norm, starts, init_state, clean_mean, eps, steps, unroll=Agent.unroll):
    """SA-PPO's inner maximization along whole TBPTT sequences (T, B, obs_dim), in normalized units: a delta with
    |delta_t| <= eps that raises sum_i ((mu(s + delta)_t,i - mu(s)_t,i) / sigma_i)^2, each step's delta also entering
    the LSTM; `steps` SGLD steps of eps/steps (signed ascent with SA-PPO's tiny noise, projected back on the ball)
    from a uniform start of one step. clean_mean: mu(s), held fixed. unroll: the update's (Agent.unroll, or accel/'s
    where it gives the same numbers)."""
    step = eps / steps
    sigma = agent.actor_logstd.exp().detach()
    delta = (torch.rand_like(obs_norm) * 2 - 1) * step
    for _ in range(steps):
        x = (obs_norm + delta).requires_grad_(True)
        gap = ((agent.action_dist(unroll(agent, x, starts, init_state)).mean - clean_mean) / sigma) ** 2
        (grad,) = torch.autograd.grad(gap.sum(), x)
        noise = torch.randn_like(grad) * math.sqrt(2 * step) * 1e-5  # SGLD's noise at SA-PPO's temperature
        delta = (delta + step * (grad + noise).sign()).clamp(-eps, eps)
    return delta.detach()


def sa_regularizer(agent, obs_norm, starts, init_state, clean_mean, eps, steps, unroll=Agent.unroll, detach_std=False):
    """The SA regularizer: sum_i ((mu(s + delta) - mu(s)) / sigma)^2 at sgld_delta's delta, its mean over (T, B).
    sigma takes the gradient (SA-PPO's robust_ppo_detach_stdev false, as ATLA's config): the term then also pushes
    sigma up, which keeps it from shrinking the 1/sigma^2 weight without bound; detach_std: it does not."""
    delta = sgld_delta(agent, obs_norm, starts, init_state, clean_mean, eps, steps, unroll)
    mean = agent.action_dist(unroll(agent, obs_norm + delta, starts, init_state)).mean
    sigma = agent.actor_logstd.exp().detach() if detach_std else agent.actor_logstd.exp()
    return (((mean - clean_mean) / sigma) ** 2).sum(-1).mean()


def adversary_gae(agent_rewards, bootstrap, values, starts, next_value, next_start, args):
    """The adversary's advantages and returns (ATLA): its reward is minus the agent's, plus its own bootstrap
    gamma V_adv(final_obs) where a time limit cut an episode. (num_steps, num_envs) each."""
    return compute_gae(-agent_rewards + bootstrap, values, starts, next_value, next_start, args.gamma, args.gae_lambda)


def adversary_update(adversary, optimizer, obs, actions, logprobs, advantages, returns, args):
    """PPO on the adversary's steps of one iteration, flat (N, ...), at adversary.py's settings: clipped surrogate,
    entropy bonus, value loss (CleanRL's 0.5 MSE, no value clipping), advantages normalized per minibatch, the
    gradient clipped to --max-grad-norm. Returns the last losses."""
    inds = np.arange(obs.shape[0])
    minibatch = obs.shape[0] // args.adv_num_minibatches
    for epoch in range(args.adv_update_epochs):
        np.random.shuffle(inds)
        for start in range(0, minibatch * args.adv_num_minibatches, minibatch):
            mb = inds[start : start + minibatch]
            dist = adversary.dist(obs[mb])
            ratio = (dist.log_prob(actions[mb]).sum(-1) - logprobs[mb]).clamp(max=20.0).exp()
            mb_advantages = (advantages[mb] - advantages[mb].mean()) / (advantages[mb].std() + 1e-8)
            pg_loss = torch.max(-mb_advantages * ratio, -mb_advantages * torch.clamp(
                ratio, 1 - args.adv_clip_coef, 1 + args.adv_clip_coef)).mean()
            v_loss = 0.5 * ((adversary.get_value(obs[mb]) - returns[mb]) ** 2).mean()
            loss = pg_loss - args.adv_ent_coef * dist.entropy().sum(-1).mean() + args.vf_coef * v_loss
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(adversary.parameters(), args.max_grad_norm, foreach=True)
            optimizer.step()
    return pg_loss.item(), v_loss.item()


def save_adversary(path, adversary, args, victim_path, obs_dim, act_dim, global_step, curve):
    """The co-trained adversary as adversary.py writes one (SB3's MlpPolicy names), so that eval.py --adversary
    scores it against the agent it was trained with (atomic, as every checkpoint here)."""
    w = {k: v.detach().cpu().clone() for k, v in adversary.state_dict().items()}
    state_dict = {"log_std": w["actor_logstd"][0], "action_net.weight": w["actor_mean.4.weight"],
                  "action_net.bias": w["actor_mean.4.bias"], "value_net.weight": w["critic.4.weight"],
                  "value_net.bias": w["critic.4.bias"]}
    for net, ours in (("policy_net", "actor_mean"), ("value_net", "critic")):
        for i in (0, 2):
            state_dict[f"mlp_extractor.{net}.{i}.weight"] = w[f"{ours}.{i}.weight"]
            state_dict[f"mlp_extractor.{net}.{i}.bias"] = w[f"{ours}.{i}.bias"]
    plumbing.atomic_save({
        "algo": "adversary", "kind": "sa-rl", "args": {"co_trained_by": ALGO, **vars(args)},
        "victim": {"path": victim_path, "sha256": None, "algo": ALGO, "env_id": args.env_id, "obs_dim": obs_dim,
                   "act_dim": act_dim},
        "eps": args.eps, "attack_space": args.attack_space, "kappa": 0.0, "threshold": None, "obs_dim": obs_dim,
        "out_dim": obs_dim, "hidden": args.adv_hidden, "state_dict": state_dict, "curve": curve,
        "global_step": int(global_step), "resume": None, "versions": plumbing.versions(),
    }, path)


def load_agent(path, checkpoint=None):
    """Rebuild an Agent from a checkpoint (data only: weights_only=True). Returns (agent, checkpoint).
    checkpoint: the file's dict, if it is read already."""
    return plumbing.load_agent(path, ALGO, Agent, checkpoint)


if __name__ == "__main__":
    args, resumed = plumbing.setup(Args, ALGO)  # flags checked (one line and exit 2 if bad); --resume: its own flags
    args.batch_size = args.num_envs * args.num_steps
    num_sequences = args.batch_size // args.seq_len
    sequences_per_minibatch = num_sequences // args.num_minibatches
    args.minibatch_size = sequences_per_minibatch * args.seq_len
    args.num_iterations = args.total_timesteps // args.batch_size
    run_name = f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir, checkpoint_path = plumbing.start_run(args, run_name, resumed, "trident.pt")  # W&B too with --track
    writer = plumbing.tensorboard(run_dir, args, resumed)

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.set_num_threads(args.threads)
    torch.distributions.Distribution.set_default_validate_args(False)  # per-step argument checks prove nothing here
    attack_rng = np.random.default_rng(args.seed)
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    # env setup
    envs = make_envs(args.env_id, args.num_envs, args.gamma,
                     os.path.join(run_dir, "videos") if args.capture_video else None)
    obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    action_low, action_high = envs.single_action_space.low, envs.single_action_space.high

    agent = Agent(obs_dim, act_dim, args.hidden, args.log_std_init).to(device)  # Alg. 1 l.1
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5, fused=True)  # one kernel per step
    with torch.random.fork_rng():  # the adversaries have their own seed and random stream; the agent's: the mixture's
        torch.manual_seed(args.seed + 1)
        adversaries = [Adversary(obs_dim, args.adv_hidden, args.adv_log_std_init).to(device)
                       for _ in range(args.adv_population)]
    def adversary_optimizer(adversary):  # the policy's and the value's step sizes, as ATLA's two optimizers
        return torch.optim.Adam([
            {"params": [*adversary.actor_mean.parameters(), adversary.actor_logstd], "lr": args.adv_learning_rate},
            {"params": adversary.critic.parameters(), "lr": args.adv_value_learning_rate}], eps=1e-5, fused=True)
    adv_optimizers = [adversary_optimizer(adversary) for adversary in adversaries]

    def reset_adversaries(cycle):  # --adv-reset-every: fresh weights (seeded by the cycle) and a fresh Adam
        with torch.random.fork_rng():
            torch.manual_seed(args.seed + 1 + cycle)
            for k, adversary in enumerate(adversaries):
                adversary.load_state_dict(Adversary(obs_dim, args.adv_hidden, args.adv_log_std_init).state_dict())
                adv_optimizers[k] = adversary_optimizer(adversary)
    adv_generator = torch.Generator(device=device).manual_seed(args.seed + 1)  # the adversary's action noise
    adversary_curve = {"step": [], "return_under_adversary": [], "clean_return": []}  # logged per iteration
    # --adv-lag: the adversaries' weights at the start of each of the last adv_lag + 1 cycles, oldest first; the
    # agent's phases are attacked by lagged, a copy holding the oldest
    snapshots, lagged = [], copy.deepcopy(adversaries) if args.adv_lag else adversaries
    global_step, start_iteration = 0, 1
    if resumed:  # the agent, optimizer, normalizers and random states where the checkpoint left them
        global_step, start_iteration = plumbing.restore_training(args.resume, resumed, agent, optimizer, envs,
                                                                 attack_rng)
        try:  # and the adversaries' (a checkpoint written before --adv-population holds one, as "adversary")
            saved = resumed["resume"]
            for adversary, adv_optimizer, state, optimizer_state in zip(
                    adversaries, adv_optimizers, saved.get("adversaries") or [saved["adversary"]],
                    saved.get("adversary_optimizers") or [saved["adversary_optimizer"]], strict=True):
                adversary.load_state_dict(state)
                adv_optimizer.load_state_dict(optimizer_state)
            adv_generator.set_state(resumed["resume"]["adversary_rng"])
            adversary_curve = resumed["resume"].get("adversary_curve", adversary_curve)
            snapshots = resumed["resume"].get("adversary_snapshots") or []
            for held, state in zip(lagged, snapshots[0] if snapshots else []):
                held.load_state_dict(state)
        except (KeyError, ValueError, TypeError, RuntimeError) as e:
            plumbing.fail(f"--resume {args.resume}: holds no adversary that fits ({type(e).__name__})")
    # The unroll the update runs: Agent.unroll, or accel/'s fused one where it gives the same numbers on this agent
    # (checked now; one line where accel steps aside). --accel off: always Agent.unroll.
    _, unroll_fn = plumbing.accelerate(args, agent, Agent.unroll)

    # ALGO Logic: storage setup. Convention: starts[t] = 1 when seen_norm[t] is the first observation of an
    # episode (the previous one ended at t - 1, by termination or by truncation). A truncated episode is
    # not terminal: its step reward gets gamma * V(final_obs) added, so GAE may then cut at the boundary.
    # observations are stored normalized (CleanRL stores them raw): what the agent saw (l.12), and the clean one
    seen_norm = torch.zeros((args.num_steps, args.num_envs, obs_dim), device=device)
    clean_norm = torch.zeros((args.num_steps, args.num_envs, obs_dim), device=device)  # the predictor's target
    actions = torch.zeros((args.num_steps, args.num_envs, act_dim), device=device)
    rewards = torch.zeros((args.num_steps, args.num_envs), device=device)
    starts = torch.zeros((args.num_steps, args.num_envs), device=device)
    attack_labels = torch.zeros((args.num_steps, args.num_envs), device=device)  # y_t
    rollout_features = torch.zeros((args.num_steps, args.num_envs, args.hidden), device=device)  # Phi_t
    num_chunks = args.num_steps // args.seq_len
    chunk_h = torch.zeros((num_chunks, args.num_envs, args.hidden), device=device)  # state entering each sequence
    chunk_c = torch.zeros((num_chunks, args.num_envs, args.hidden), device=device)
    # the adversary's: what it saw (the clean normalized observation), its action, log-prob, value and reward
    adv_obs = torch.zeros((args.num_steps, args.num_envs, obs_dim), device=device)
    adv_actions = torch.zeros((args.num_steps, args.num_envs, obs_dim), device=device)
    adv_logprobs = torch.zeros((args.num_steps, args.num_envs), device=device)
    adv_values = torch.zeros((args.num_steps, args.num_envs), device=device)
    agent_rewards = torch.zeros((args.num_steps, args.num_envs), device=device)  # the agent's, before its bootstrap
    adv_bootstrap = torch.zeros((args.num_steps, args.num_envs), device=device)  # gamma V_adv(final_obs) at a cut
    adv_steps = torch.zeros((args.num_steps, args.num_envs), dtype=torch.bool, device=device)  # the steps it attacked

    def to_sequences(x):  # (num_steps, num_envs, ...) -> (seq_len, num_sequences, ...); env e chunk k: k * num_envs + e
        x = x.reshape(num_chunks, args.seq_len, args.num_envs, *x.shape[2:]).transpose(0, 1)
        return x.reshape(args.seq_len, num_sequences, *x.shape[3:])

    # TRY NOT TO MODIFY: start the game
    start_time, start_step = time.time(), global_step
    rollout_seconds = update_seconds = 0.0
    adv_pg_loss = adv_v_loss = float("nan")  # until a phase of the adversary has steps to learn from
    first_seed = args.seed + (start_iteration - 1) * args.num_envs  # a resumed run starts new episodes
    next_obs_np, _ = envs.reset(seed=[first_seed + i for i in range(args.num_envs)])
    next_obs = torch.as_tensor(next_obs_np, dtype=torch.float32, device=device)
    next_start = torch.ones(args.num_envs, device=device)
    lstm_state = agent.zero_state(args.num_envs)  # h_0 = 0 (Alg. 1 l.3)
    prev_features = torch.zeros(args.num_envs, args.hidden, device=device)  # Phi_{t-1} at the first step
    episodic_returns, adversary_returns = [], []  # the mixture's and the clean episodes, the learned adversary's
    learned_episode = torch.zeros(args.num_envs, dtype=torch.bool, device=device)  # the learned adversary's envs
    clean_episode = torch.zeros(args.num_envs, dtype=torch.bool, device=device)  # the envs no attack touches
    episode_adversary = torch.zeros(args.num_envs, dtype=torch.long, device=device)  # which adversary, in the agent's
    env_index = torch.arange(args.num_envs, device=device)
    clean_returns = []

    cycle_length = args.agent_iterations + args.adversary_iterations  # one agent phase, then one adversary phase
    num_cycles = -(-args.num_iterations // cycle_length)
    last_iteration = args.num_iterations + args.adv_final_iterations
    for iteration in range(start_iteration, last_iteration + 1):  # Alg. 1 l.2
        if args.anneal_lr:
            frac = max(0.0, 1.0 - (iteration - 1.0) / args.num_iterations)
            optimizer.param_groups[0]["lr"] = frac * args.learning_rate
        first_prev_features = prev_features
        iteration_start = time.time()
        # ATLA: agent_iterations with the adversary fixed, then adversary_iterations with the agent fixed
        final_phase = iteration > args.num_iterations  # --adv-final-iterations: the adversary alone, the agent held
        adversary_phase = (iteration - 1) % cycle_length >= args.agent_iterations or final_phase
        cycle = (iteration - 1) // cycle_length
        training = cycle % args.adv_population  # the adversary this cycle's phase trains: each in turn
        if (args.adv_reset_every and 0 < cycle < num_cycles and (num_cycles - cycle) % args.adv_reset_every == 0 and
                (iteration - 1) % cycle_length == 0):  # at the cycle's start
            reset_adversaries(cycle)
        if args.adv_final_reset and iteration == args.num_iterations + 1:  # the final phase: a fresh adversary
            reset_adversaries(num_cycles)
        if args.adv_lag and (iteration - 1) % cycle_length == 0:  # this cycle's agent phase: the oldest snapshot
            snapshots = [*snapshots, [{k: v.clone() for k, v in a.state_dict().items()} for a in adversaries]]
            snapshots = snapshots[-(args.adv_lag + 1):]
            for held, state in zip(lagged, snapshots[0]):
                held.load_state_dict(state)
        eps_scale = min(1.0, (iteration - 1) / (args.eps_warmup * args.num_iterations)) if args.eps_warmup else 1.0
        attack_scale = eps_scale if args.attack_warmup else 1.0  # the regularizer's ramp, or full eps at once (ATLA)

        # ---- Rollout with FGSM attacks (Alg. 1 l.4-15) ----
        for step in range(args.num_steps):
            global_step += args.num_envs
            if step % args.seq_len == 0:
                chunk_h[step // args.seq_len], chunk_c[step // args.seq_len] = lstm_state[0][0], lstm_state[1][0]
            attack_mask = torch.from_numpy(attack_rng.random(args.num_envs) < args.p_attack).to(device)  # l.6
            # each attacked env's attack and eps, each clean env's sensor noise (a piece that is off draws nothing)
            attack_kind = attack_rng.integers(len(args.attacks), size=args.num_envs) if len(args.attacks) > 1 else \
                np.zeros(args.num_envs, dtype=np.int64)
            attack_eps = torch.full((args.num_envs,), args.eps) if args.eps_range is None else \
                torch.from_numpy(attack_rng.uniform(*args.eps_range, size=args.num_envs)).float()
            noise_mask = torch.from_numpy(attack_rng.random(args.num_envs) < args.noise_prob) if args.noise_prob > 0 \
                else torch.zeros(args.num_envs, dtype=torch.bool)
            attack_eps, noise_mask = attack_eps.to(device) * attack_scale, noise_mask.to(device)
            new_episode = next_start.bool()  # each new episode: clean, the learned adversary's, or the mixture's
            if args.clean_share > 0:
                drawn = torch.from_numpy(attack_rng.random(args.num_envs) < args.clean_share).to(device)
                clean_episode = torch.where(new_episode, drawn, clean_episode)
            if args.adv_share > 0:
                drawn = torch.from_numpy(attack_rng.random(args.num_envs) < args.adv_share).to(device)
                learned_episode = torch.where(new_episode, drawn & ~clean_episode, learned_episode)
            if args.adv_population > 1:  # and which of the adversaries attacks it in the agent's phases
                drawn = torch.from_numpy(attack_rng.integers(args.adv_population, size=args.num_envs)).to(device)
                episode_adversary = torch.where(new_episode, drawn, episode_adversary)
            learned_mask = (learned_episode | adversary_phase) & ~clean_episode  # in its own phase, every attacked env
            attack_mask = attack_mask & ~clean_episode
            adv_obs[step] = agent.normalize(next_obs)
            with torch.no_grad():  # a ~ N(mu(s), sigma) of each env's adversary, from their own generator; or its mean
                acting = torch.full_like(episode_adversary, training) if adversary_phase else episode_adversary
                dists = [adversary.dist(adv_obs[step]) for adversary in  # each on every env: (B, obs_dim)
                         (adversaries if adversary_phase else lagged)]
                adv_dist = Normal(torch.stack([d.mean for d in dists])[acting, env_index],
                                  torch.stack([d.stddev for d in dists])[acting, env_index])
                adv_actions[step] = adv_dist.mean + adv_dist.stddev * torch.randn(
                    adv_dist.mean.shape, generator=adv_generator, device=device)
                if not adversary_phase and args.adv_agent_phase_actions == "mean":
                    adv_actions[step] = adv_dist.mean
                adv_logprobs[step] = adv_dist.log_prob(adv_actions[step]).sum(-1)
                adv_values[step] = adversaries[training].get_value(adv_obs[step])
                adv_steps[step] = learned_mask
            # l.7-10: the attacks where attacked, the LSTM step on what the agent sees, a_t; into the storage (l.12)
            (seen_norm[step], clean_norm[step], rollout_features[step], lstm_state, actions[step],
             attack_labels[step]) = rollout_step(agent, next_obs, lstm_state, next_start, attack_mask, attack_kind,
                                                 attack_eps, noise_mask, args, attack_rng,
                                                 rollout_features[step - 1] if step else first_prev_features,
                                                 learned_mask, adv_actions[step].clamp(-1.0, 1.0),
                                                 args.eps * attack_scale, not final_phase)
            if adversary_phase and args.adv_victim_actions == "mean":  # the fixed agent acts by its mean
                with torch.no_grad():
                    actions[step] = agent.actor_mean(rollout_features[step])
            starts[step] = next_start

            # TRY NOT TO MODIFY: execute the game and log data (l.11)
            action = actions[step].cpu().numpy().clip(action_low, action_high)
            next_obs_np, reward, terminations, truncations, infos = envs.step(action)
            reward = torch.as_tensor(reward, dtype=torch.float32, device=device)
            agent_rewards[step], adv_bootstrap[step] = reward, 0.0  # (as scaled for the agent)
            idx = np.nonzero(truncations & ~terminations)[0]  # a time-limit cut: bootstrap with V(final_obs)
            if len(idx) > 0:  # (an env that also terminated gets no bootstrap)
                final_obs = torch.as_tensor(np.stack(infos["final_obs"][idx]), dtype=torch.float32, device=device)
                reward[idx] += truncation_bootstrap(agent, final_obs, lstm_state, idx, args.gamma)
                with torch.no_grad():
                    adv_bootstrap[step, idx] = args.gamma * adversaries[training].get_value(agent.normalize(final_obs))
            rewards[step] = reward
            next_obs = torch.as_tensor(next_obs_np, dtype=torch.float32, device=device)
            next_done = np.logical_or(terminations, truncations)
            next_start = torch.as_tensor(next_done, dtype=torch.float32, device=device)  # l.13: h reset next step
            if "episode" in infos:  # by the episode's kind: a learned one was the adversary's at every step
                finished = infos["_episode"]
                for i in np.nonzero(finished)[0]:
                    r, kind = float(infos["episode"]["r"][i]), ("learned" if learned_episode[i] else "clean" if
                                                                clean_episode[i] else "mixture")
                    (adversary_returns if kind == "learned" else episodic_returns).append(r)
                    if kind == "clean":
                        clean_returns.append(r)
                    writer.add_scalar({"learned": "adversary/episodic_return", "clean": "charts/clean_return",
                                       "mixture": "charts/episodic_return"}[kind], r, global_step)
                    writer.add_scalar("charts/episodic_length", infos["episode"]["l"][i], global_step)
        prev_features = rollout_features[-1].clone()  # the storage is overwritten by the next rollout
        rollout_seconds += time.time() - iteration_start

        with torch.no_grad():
            # ---- Detection during the rollout (logged, never acted on): Phi_{t-1} with full history ----
            prev_phi = torch.cat([first_prev_features[None], rollout_features[:-1]])  # (num_steps, num_envs, d_h)
            _, residual, logits = agent.detect(prev_phi, seen_norm)
            has_prev = starts == 0  # no Phi_{t-1} of the same episode at an episode start
            flagged, truth = (logits > 0)[has_prev], attack_labels[has_prev].bool()
            tp, fp = (flagged & truth).sum().item(), (flagged & ~truth).sum().item()
            tn, fn = (~flagged & ~truth).sum().item(), (~flagged & truth).sum().item()
            residual_norm = residual.norm(dim=-1)[has_prev]
            det_accuracy = (tp + tn) / max(tp + tn + fp + fn, 1)

            # ---- v_t and log pi_old(a_t) of the acting policy (l.10, 12), and GAE (l.16) ----
            values = agent.get_value(rollout_features)  # (num_steps, num_envs)
            logprobs = agent.action_dist(rollout_features).log_prob(actions).sum(-1)
            next_features, _ = agent.step_lstm(agent.normalize(next_obs), lstm_state, next_start)
            next_value = agent.get_value(next_features)
            advantages, returns = compute_gae(rewards, values, starts, next_value, next_start, args.gamma,
                                              args.gae_lambda)

        # ---- the batch as whole TBPTT sequences (seq_len, num_sequences, ...) ----
        b_seen_norm, b_clean_norm, b_actions = (to_sequences(x) for x in (seen_norm, clean_norm, actions))
        b_starts, b_labels, b_logprobs = to_sequences(starts), to_sequences(attack_labels), to_sequences(logprobs)
        b_values, b_advantages, b_returns = to_sequences(values), to_sequences(advantages), to_sequences(returns)
        if args.tbptt_init == "stored":  # (num_chunks, num_envs, d_h) -> (1, num_sequences, d_h), same order
            b_init = (chunk_h.reshape(1, num_sequences, args.hidden), chunk_c.reshape(1, num_sequences, args.hidden))
        else:  # Alg. 1 l.19 as written: a fresh zero state per sequence
            b_init = agent.zero_state(num_sequences)
        # the predictor needs Phi_{t-1} of the same episode inside the sequence
        b_has_prev = torch.cat([torch.zeros(1, num_sequences, device=device), 1.0 - b_starts[1:]])

        # ---- Optimizing the policy, value and detector (Alg. 1 l.17-29) ----
        update_start = time.time()
        seq_inds = np.arange(num_sequences)
        clipfracs = []
        for epoch in range(0 if adversary_phase else args.update_epochs):  # the agent is fixed in the adversary's phase
            np.random.shuffle(seq_inds)
            for start in range(0, num_sequences, sequences_per_minibatch):
                mb = seq_inds[start : start + sequences_per_minibatch]  # whole sequences (l.18)
                mb_init = (b_init[0][:, mb], b_init[1][:, mb])
                features, newlogprob, entropy, newvalue = evaluate_sequences(
                    agent, unroll_fn, b_seen_norm[:, mb], b_starts[:, mb], b_actions[:, mb], mb_init)  # l.19
                # cap: a ratio above e^20 (an action the old policy all but excluded) carries no gradient, not NaN
                logratio = (newlogprob - b_logprobs[:, mb]).clamp(max=20.0)
                ratio = logratio.exp()
                with torch.no_grad():
                    old_approx_kl = (-logratio).mean()
                    approx_kl = ((ratio - 1) - logratio).mean()
                    clipfracs += [((ratio - 1.0).abs() > args.clip_coef).float().mean().item()]
                    if epoch == 0 and start == 0:  # 0 up to float error with --tbptt-init stored (tested)
                        first_ratio_error = (ratio - 1.0).abs().max().item()

                mb_advantages = b_advantages[:, mb]
                if args.norm_adv:
                    mb_advantages = (mb_advantages - mb_advantages.mean()) / (mb_advantages.std() + 1e-8)

                # Policy loss (l.20)
                pg_loss1 = -mb_advantages * ratio
                pg_loss2 = -mb_advantages * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)
                pg_loss = torch.max(pg_loss1, pg_loss2).mean()
                entropy_loss = entropy.mean()

                # Value loss (l.21)
                if args.clip_vloss:
                    v_loss_unclipped = (newvalue - b_returns[:, mb]) ** 2
                    v_clipped = b_values[:, mb] + torch.clamp(newvalue - b_values[:, mb], -args.clip_coef,
                                                              args.clip_coef)
                    v_loss_clipped = (v_clipped - b_returns[:, mb]) ** 2
                    v_loss = 0.5 * torch.max(v_loss_unclipped, v_loss_clipped).mean()
                else:
                    v_loss = 0.5 * ((newvalue - b_returns[:, mb]) ** 2).mean()

                # Detection loss (l.22-25)
                detect_loss, focal, pred_loss = detection_loss(agent, features, b_seen_norm[:, mb],
                                                               b_clean_norm[:, mb], b_labels[:, mb], b_has_prev[:, mb],
                                                               args)

                # SA-PPO: the policy's mean kept smooth over the eps ball (normalized units), along the sequences
                sa_loss = sa_regularizer(agent, b_seen_norm[:, mb], b_starts[:, mb], mb_init,
                                         agent.actor_mean(features).detach(), args.eps * eps_scale, args.sa_steps,
                                         unroll_fn, args.sa_detach_std) \
                    if args.sa_kappa > 0 and eps_scale > 0 else torch.zeros(())

                # l.26
                loss = pg_loss - args.ent_coef * entropy_loss + v_loss * args.vf_coef + args.lambda_d * detect_loss
                loss = loss + args.sa_kappa * sa_loss
                plumbing.stop_if_not_finite(loss, iteration, policy=pg_loss, value=v_loss, detect=detect_loss)

                optimizer.zero_grad()  # l.27
                loss.backward()
                clip_grad_norms(agent, args.max_grad_norm)
                optimizer.step()

            if args.target_kl is not None and approx_kl > args.target_kl:
                break
        if adversary_phase and adv_steps.sum() >= args.adv_num_minibatches:  # ---- the adversary's PPO update ----
            with torch.no_grad():
                adv_next_value = adversaries[training].get_value(agent.normalize(next_obs))
                adv_advantages, adv_returns = adversary_gae(agent_rewards, adv_bootstrap, adv_values, starts,
                                                            adv_next_value, next_start, args)
            attacked_steps = adv_steps.flatten()  # the clean episodes' steps are not its
            adv_pg_loss, adv_v_loss = adversary_update(adversaries[training], adv_optimizers[training], *(
                x.reshape(args.batch_size, *x.shape[2:])[attacked_steps]  # (num_steps, num_envs, ...) -> (N, ...)
                for x in (adv_obs, adv_actions, adv_logprobs, adv_advantages, adv_returns)), args)
        update_seconds += time.time() - update_start

        y_pred, y_true = b_values.flatten().cpu().numpy(), b_returns.flatten().cpu().numpy()
        var_y = np.var(y_true)
        explained_var = np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y
        sps = int((global_step - start_step) / (time.time() - start_time))
        recent_return = np.mean(episodic_returns[-10:]) if episodic_returns else float("nan")

        # TRY NOT TO MODIFY: record rewards for plotting purposes
        log_std = agent.actor_logstd.mean().item()
        scalars = {"charts/learning_rate": optimizer.param_groups[0]["lr"], "charts/SPS": sps,
                   "charts/action_log_std": log_std,
                   "charts/eps_scale": eps_scale, "charts/attack_eps_scale": attack_scale,
                   "detection/accuracy": det_accuracy, "detection/precision": tp / max(tp + fp, 1),
                   "detection/recall": tp / max(tp + fn, 1), "detection/false_positive_rate": fp / max(fp + tn, 1)}
        if adversary_phase:  # the agent did not learn; its detector's recall is against the learned adversary alone
            scalars.update({"adversary/policy_loss": adv_pg_loss, "adversary/value_loss": adv_v_loss,
                            "adversary/detector_recall": tp / max(tp + fn, 1)})
        else:
            scalars.update({
                "losses/value_loss": v_loss.item(), "losses/policy_loss": pg_loss.item(),
                "losses/entropy": entropy_loss.item(), "losses/old_approx_kl": old_approx_kl.item(),
                "losses/approx_kl": approx_kl.item(), "losses/first_minibatch_ratio_error": first_ratio_error,
                "losses/clipfrac": np.mean(clipfracs), "losses/explained_variance": explained_var,
                "losses/focal_loss": focal.item(), "losses/pred_loss": pred_loss.item(),
                "losses/sa_regularizer": sa_loss.item()})
        if (~truth).any():
            scalars["detection/residual_norm_clean"] = residual_norm[~truth].mean().item()
        if truth.any():
            scalars["detection/residual_norm_attacked"] = residual_norm[truth].mean().item()
        for name, value in scalars.items():
            writer.add_scalar(name, value, global_step)
        adversary_return = np.mean(adversary_returns[-10:]) if adversary_returns else float("nan")
        clean_return = np.mean(clean_returns[-10:]) if clean_returns else float("nan")
        for key, value in (("step", global_step), ("return_under_adversary", adversary_return),
                           ("clean_return", clean_return)):
            adversary_curve[key].append(float(value))
        print(f"iter {iteration}/{last_iteration} {'adversary' if adversary_phase else 'agent'} step "
              f"{global_step} return {recent_return:.1f} clean {clean_return:.1f} under the adversary "
              f"{adversary_return:.1f} eps_scale {eps_scale:.3f} attack_scale {attack_scale:.3f} "
              f"log_std {log_std:.2f} det_acc {det_accuracy:.3f} SPS {sps}", flush=True)

        if args.save_model and (iteration == last_iteration or  # the last, and every --checkpoint-every
                                args.checkpoint_every and iteration % args.checkpoint_every == 0):
            plumbing.save_checkpoint(checkpoint_path, ALGO, agent, args, global_step, iteration,  # atomic
                                     {**plumbing.resume_state(optimizer, envs, attack_rng),  # and the adversaries'
                                      "adversaries": [adversary.state_dict() for adversary in adversaries],
                                      "adversary_optimizers": [o.state_dict() for o in adv_optimizers],
                                      "adversary_rng": adv_generator.get_state(), "adversary_curve": adversary_curve,
                                      "adversary_snapshots": snapshots})
            for k, adversary in enumerate(adversaries):  # adversary.pt, adversary_1.pt, ...
                save_adversary(os.path.join(os.path.dirname(checkpoint_path), f"adversary{f'_{k}' if k else ''}.pt"),
                               adversary, args, checkpoint_path, obs_dim, act_dim, global_step, adversary_curve)

    if args.save_model:
        print(f"model saved to {checkpoint_path}")
    print(f"seconds: rollout {rollout_seconds:.2f} update {update_seconds:.2f} total {time.time() - start_time:.2f}")
    plumbing.finish_run(args, envs, writer)
