# TRIDENT: recurrent PPO with a predictive residual detector, trained under FGSM observation attacks.
# Paper: "TRIDENT: Integrating Predictive Residual Detection into Recurrent PPO for Adversarial
# Robustness" (Gade et al.); the specification is Algorithm 1 in its Appendix A.2 ("Alg. 1 l.N" below).
# Layout follows CleanRL's ppo_continuous_action.py, with ppo_atari_lstm.py's recurrent storage.
import os
import random
import time
from dataclasses import dataclass
from typing import Literal, Optional

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.distributions import Normal

import plumbing

ALGO = "trident_ppo_lstm"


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
    """auto: use accel/ (C rollout step, fused unroll) where it matches this script on this agent; off: never"""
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
    total_timesteps: int = 2_000_000
    """total environment steps of the experiment"""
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
    """FGSM bound epsilon_FGSM (raw observation units by default, see --attack-space)"""
    p_attack: float = 0.3
    """probability that an env is attacked at a step (Alg. 1 l.6)"""
    attack_space: Literal["raw", "normalized"] = "raw"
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


def fgsm_attack(agent, obs_raw, lstm_state, episode_start, eps, attack_mask, attack_space="raw"):
    """Alg. 1 l.6-9: FGSM on -V in raw observation space, one batched backward for every attacked env.

    The gradient flows through the normalization and the LSTM from each env's current state; the
    state is not advanced (the new state is thrown away). obs_raw (B, obs_dim), attack_mask (B,) bool.
    Returns the observation the agent sees: s_raw + eps * sign(g) where attacked, s_raw elsewhere.
    """
    idx = attack_mask.nonzero().squeeze(1)
    if len(idx) == 0 or eps == 0:
        return obs_raw
    obs = obs_raw[idx].clone().requires_grad_(True)
    with torch.enable_grad():
        state = (lstm_state[0][:, idx], lstm_state[1][:, idx])
        features, _ = agent.step_lstm(agent.normalize(obs), state, episode_start[idx])
        (grad,) = torch.autograd.grad(-agent.get_value(features).sum(), obs)  # envs independent: per-env grads
    delta = eps * grad.sign()  # l.7's division by sqrt(Var[s]) is inside the chain rule; it changes no sign
    if attack_space == "normalized":  # eps in normalized units: scale the step back to raw by sqrt(Var[s])
        delta = delta * torch.sqrt(agent.obs_var + 1e-8)
    attacked = obs_raw.clone()
    attacked[idx] += delta
    return attacked


@torch.no_grad()
def rollout_step(agent, obs_raw, lstm_state, episode_start, attack_mask, eps, attack_space):
    """Alg. 1 l.5-10 for every env at once. Returns what the rollout stores, in this order: seen_norm (B, obs_dim),
    the normalized observation the agent saw; clean_norm, the normalized clean one (the predictor's target); Phi_t
    (B, d_h); the new LSTM state; a_t (B, act_dim); y_t (B,), attacked or not."""
    agent.update_obs_rms(obs_raw)  # statistics of clean observations only
    obs_seen = fgsm_attack(agent, obs_raw, lstm_state, episode_start, eps, attack_mask, attack_space)  # l.6-9
    seen_norm, clean_norm = agent.normalize(obs_seen), agent.normalize(obs_raw)
    attacked = (seen_norm != clean_norm).any(1)  # y_t = 1 where the agent saw a perturbation, not where one was tried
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
    global_step, start_iteration = 0, 1
    if resumed:  # the agent, optimizer, normalizers and random states where the checkpoint left them
        global_step, start_iteration = plumbing.restore_training(args.resume, resumed, agent, optimizer, envs,
                                                                 attack_rng)
    # The rollout step and the unroll the loop runs: the functions above, or accel/'s faster ones where they give
    # the same numbers on this agent (checked now; one line where accel steps aside). --accel off: always these.
    step_fn, unroll_fn = plumbing.accelerate(args, agent, Agent.unroll, rollout_step)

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

    def to_sequences(x):  # (num_steps, num_envs, ...) -> (seq_len, num_sequences, ...); env e chunk k: k * num_envs + e
        x = x.reshape(num_chunks, args.seq_len, args.num_envs, *x.shape[2:]).transpose(0, 1)
        return x.reshape(args.seq_len, num_sequences, *x.shape[3:])

    # TRY NOT TO MODIFY: start the game
    start_time, start_step = time.time(), global_step
    rollout_seconds = update_seconds = 0.0
    first_seed = args.seed + (start_iteration - 1) * args.num_envs  # a resumed run starts new episodes
    next_obs_np, _ = envs.reset(seed=[first_seed + i for i in range(args.num_envs)])
    next_obs = torch.as_tensor(next_obs_np, dtype=torch.float32, device=device)
    next_start = torch.ones(args.num_envs, device=device)
    lstm_state = agent.zero_state(args.num_envs)  # h_0 = 0 (Alg. 1 l.3)
    prev_features = torch.zeros(args.num_envs, args.hidden, device=device)  # Phi_{t-1} at the first step
    episodic_returns = []

    for iteration in range(start_iteration, args.num_iterations + 1):  # Alg. 1 l.2
        if args.anneal_lr:
            frac = 1.0 - (iteration - 1.0) / args.num_iterations
            optimizer.param_groups[0]["lr"] = frac * args.learning_rate
        first_prev_features = prev_features
        iteration_start = time.time()

        # ---- Rollout with FGSM attacks (Alg. 1 l.4-15) ----
        for step in range(args.num_steps):
            global_step += args.num_envs
            if step % args.seq_len == 0:
                chunk_h[step // args.seq_len], chunk_c[step // args.seq_len] = lstm_state[0][0], lstm_state[1][0]
            attack_mask = torch.from_numpy(attack_rng.random(args.num_envs) < args.p_attack).to(device)  # l.6
            # l.7-10: FGSM on -V where attacked, the LSTM step on what the agent sees, a_t; into the storage (l.12)
            (seen_norm[step], clean_norm[step], rollout_features[step], lstm_state, actions[step],
             attack_labels[step]) = step_fn(agent, next_obs, lstm_state, next_start, attack_mask, args.eps,
                                            args.attack_space)
            starts[step] = next_start

            # TRY NOT TO MODIFY: execute the game and log data (l.11)
            action = actions[step].cpu().numpy().clip(action_low, action_high)
            next_obs_np, reward, terminations, truncations, infos = envs.step(action)
            reward = torch.as_tensor(reward, dtype=torch.float32, device=device)
            idx = np.nonzero(truncations & ~terminations)[0]  # a time-limit cut: bootstrap with V(final_obs)
            if len(idx) > 0:  # (an env that also terminated gets no bootstrap)
                final_obs = torch.as_tensor(np.stack(infos["final_obs"][idx]), dtype=torch.float32, device=device)
                reward[idx] += truncation_bootstrap(agent, final_obs, lstm_state, idx, args.gamma)
            rewards[step] = reward
            next_obs = torch.as_tensor(next_obs_np, dtype=torch.float32, device=device)
            next_done = np.logical_or(terminations, truncations)
            next_start = torch.as_tensor(next_done, dtype=torch.float32, device=device)  # l.13: h reset next step
            if "episode" in infos:
                finished = infos["_episode"]
                for r, l in zip(infos["episode"]["r"][finished], infos["episode"]["l"][finished]):
                    episodic_returns.append(float(r))
                    writer.add_scalar("charts/episodic_return", r, global_step)
                    writer.add_scalar("charts/episodic_length", l, global_step)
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
        for epoch in range(args.update_epochs):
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

                # l.26
                loss = pg_loss - args.ent_coef * entropy_loss + v_loss * args.vf_coef + args.lambda_d * detect_loss
                plumbing.stop_if_not_finite(loss, iteration, policy=pg_loss, value=v_loss, detect=detect_loss)

                optimizer.zero_grad()  # l.27
                loss.backward()
                clip_grad_norms(agent, args.max_grad_norm)
                optimizer.step()

            if args.target_kl is not None and approx_kl > args.target_kl:
                break
        update_seconds += time.time() - update_start

        y_pred, y_true = b_values.flatten().cpu().numpy(), b_returns.flatten().cpu().numpy()
        var_y = np.var(y_true)
        explained_var = np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y
        sps = int((global_step - start_step) / (time.time() - start_time))
        recent_return = np.mean(episodic_returns[-10:]) if episodic_returns else float("nan")

        # TRY NOT TO MODIFY: record rewards for plotting purposes
        scalars = {"charts/learning_rate": optimizer.param_groups[0]["lr"], "charts/SPS": sps,
                   "losses/value_loss": v_loss.item(), "losses/policy_loss": pg_loss.item(),
                   "losses/entropy": entropy_loss.item(), "losses/old_approx_kl": old_approx_kl.item(),
                   "losses/approx_kl": approx_kl.item(), "losses/first_minibatch_ratio_error": first_ratio_error,
                   "losses/clipfrac": np.mean(clipfracs), "losses/explained_variance": explained_var,
                   "losses/focal_loss": focal.item(), "losses/pred_loss": pred_loss.item(),
                   "detection/accuracy": det_accuracy, "detection/precision": tp / max(tp + fp, 1),
                   "detection/recall": tp / max(tp + fn, 1), "detection/false_positive_rate": fp / max(fp + tn, 1)}
        if (~truth).any():
            scalars["detection/residual_norm_clean"] = residual_norm[~truth].mean().item()
        if truth.any():
            scalars["detection/residual_norm_attacked"] = residual_norm[truth].mean().item()
        for name, value in scalars.items():
            writer.add_scalar(name, value, global_step)
        print(f"iter {iteration}/{args.num_iterations} step {global_step} return {recent_return:.1f} "
              f"det_acc {det_accuracy:.3f} SPS {sps}", flush=True)

        if args.save_model and (iteration == args.num_iterations or  # the last, and every --checkpoint-every
                                args.checkpoint_every and iteration % args.checkpoint_every == 0):
            plumbing.save_checkpoint(checkpoint_path, ALGO, agent, args, global_step, iteration,
                                     plumbing.resume_state(optimizer, envs, attack_rng))  # atomic

    if args.save_model:
        print(f"model saved to {checkpoint_path}")
    print(f"seconds: rollout {rollout_seconds:.2f} update {update_seconds:.2f} total {time.time() - start_time:.2f}")
    plumbing.finish_run(args, envs, writer)
