# TRIDENT: recurrent PPO with a predictive residual detector, trained under FGSM observation attacks.
# Paper: "TRIDENT: Integrating Predictive Residual Detection into Recurrent PPO for Adversarial
# Robustness" (Gade et al.); the specification is Algorithm 1 in its Appendix A.2 ("Alg. 1 l.N" below).
# Layout follows CleanRL's ppo_continuous_action.py, with ppo_atari_lstm.py's recurrent storage.
import math
import os
import random
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from typing import Literal, Optional

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from torch.distributions import Normal

ALGO = "trident_ppo_lstm"


@dataclass
class Args:
    exp_name: str = ALGO
    """the name of this experiment (part of the run name)"""
    seed: int = 1
    """seed of the experiment"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    threads: int = 2
    """torch intra-op threads (2 suits this project's 2-core machine; see README)"""
    track: bool = True
    """write tensorboard events under runs/<run_name>"""
    save_model: bool = True
    """write the checkpoint runs/<run_name>/trident.pt"""
    checkpoint_every: int = 10
    """also write the checkpoint every N iterations (0: only at the end)"""

    # Algorithm specific arguments
    env_id: str = "HalfCheetah-v5"
    """the id of the environment"""
    total_timesteps: int = 1_000_000
    """total environment steps of the experiment"""
    learning_rate: float = 3e-4
    """the learning rate of the optimizer (alpha)"""
    anneal_lr: bool = True
    """linearly anneal the learning rate to 0 (Alg. 1 l.30)"""
    num_envs: int = 8
    """the number of parallel game environments"""
    num_steps: int = 256
    """the number of steps to run in each environment per policy rollout (N_steps)"""
    gamma: float = 0.99
    """the discount factor gamma"""
    gae_lambda: float = 0.95
    """the lambda for the general advantage estimation (lambda_GAE)"""
    num_minibatches: int = 4
    """the number of mini-batches (each holds whole T_seq sequences)"""
    update_epochs: int = 5
    """the K epochs to update the policy"""
    norm_adv: bool = True
    """toggles advantages normalization (Alg. 1 l.16)"""
    clip_coef: float = 0.2
    """the surrogate clipping coefficient (epsilon_clip)"""
    clip_vloss: bool = True
    """toggles whether or not to use a clipped loss for the value function (Alg. 1 l.21)"""
    ent_coef: float = 0.0
    """coefficient of the entropy (c_2)"""
    vf_coef: float = 0.5
    """coefficient of the value function (c_1 = 0.5 * vf_coef, as in CleanRL)"""
    max_grad_norm: float = 0.5
    """the maximum norm for the gradient clipping (g_max)"""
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
    """raw: eps in raw observation units (the paper); normalized: eps in running-normalized units (SA-PPO/ATLA)"""
    seq_len: int = 32
    """TBPTT sequence length T_seq (must divide num_steps)"""
    rollout_kernel: Literal["auto", "c", "torch"] = "auto"
    """the rollout step (FGSM + LSTM step + actor mean): c = one call of kernels/rollout_step.c, compiled with gcc and tested equal to attack_and_step; torch = attack_and_step in PyTorch; auto = c where gcc builds it, else torch"""
    update_kernel: Literal["auto", "c", "torch"] = "auto"
    """the update's LSTM unroll: c = LSTMSequence, the recurrences in kernels/lstm_sequence.c (an autograd Function tested equal to nn.LSTM); torch = nn.LSTM (oneDNN); auto = c where gcc builds it, else torch"""
    tbptt_init: Literal["stored", "zero"] = "stored"
    """state each TBPTT sequence starts from: stored (the rollout's detached state at that step) or zero (Alg. 1 l.19 read literally; see README)"""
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


def fail(message):
    """Bad input: one line naming the problem, exit status 2, no traceback."""
    print(f"{os.path.basename(sys.argv[0] or ALGO)}: error: {message}", file=sys.stderr)
    sys.exit(2)


def check_args(args):
    if not (math.isfinite(args.eps) and args.eps >= 0):  # also refuses nan and inf
        fail(f"--eps must be a finite number >= 0, got {args.eps}")
    if not 0.0 <= args.p_attack <= 1.0:
        fail(f"--p-attack must be in [0, 1], got {args.p_attack}")
    for name in ("num_envs", "num_steps", "seq_len", "num_minibatches", "update_epochs", "hidden", "threads"):
        if getattr(args, name) < 1:
            fail(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.num_steps % args.seq_len != 0:
        fail(f"--seq-len {args.seq_len} must divide --num-steps {args.num_steps}")
    num_sequences = args.num_envs * args.num_steps // args.seq_len
    if num_sequences % args.num_minibatches != 0:
        fail(f"--num-minibatches {args.num_minibatches} must divide the {num_sequences} sequences "
             f"(num_envs * num_steps / seq_len)")
    if args.total_timesteps < args.num_envs * args.num_steps:
        fail(f"--total-timesteps {args.total_timesteps} is less than one rollout ({args.num_envs * args.num_steps})")
    if not (args.learning_rate > 0 and args.max_grad_norm > 0) or args.checkpoint_every < 0:
        fail("--learning-rate and --max-grad-norm must be > 0, --checkpoint-every >= 0")
    if not (0 <= args.gamma <= 1 and 0 <= args.gae_lambda <= 1 and 0 <= args.focal_alpha <= 1):
        fail("--gamma, --gae-lambda and --focal-alpha must be in [0, 1]")


def check_env(env_id):
    """Fail with one line on an unknown env id or spaces TRIDENT cannot handle."""
    try:
        env = gym.make(env_id)
    except Exception as e:  # gymnasium raises several error types for a bad id
        fail(f"--env-id {env_id!r} cannot be made: {e}")
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    if not isinstance(act_space, gym.spaces.Box):
        fail(f"--env-id {env_id}: action space {act_space} is not a Box (TRIDENT is for continuous control)")
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        fail(f"--env-id {env_id}: observation space {obs_space} is not a flat Box")


def make_env(env_id):
    def thunk():
        return gym.make(env_id, disable_env_checker=True)  # checked once by check_env

    return thunk


def make_envs(env_id, num_envs, gamma):
    """Same-step autoreset: the obs after a done is the new episode's first, the finished episode's last
    is info["final_obs"] (gymnasium 1.x). Episode statistics and CleanRL's reward scaling run batched
    over all envs. No observation wrapper: normalization lives inside the Agent (Alg. 1 note 1)."""
    envs = gym.vector.SyncVectorEnv([make_env(env_id) for _ in range(num_envs)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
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
        # running mean/var of the clean raw observations (Welford merge, as gymnasium's NormalizeObservation)
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_var", torch.ones(obs_dim))
        self.register_buffer("obs_count", torch.tensor(1e-4))
        self.lstm = nn.LSTM(obs_dim, hidden)  # f_theta
        self.lstm_kernels = None  # set to load_kernels(): the update's unroll runs LSTMSequence (the C recurrences)
        for name, param in self.lstm.named_parameters():
            if "bias" in name:
                nn.init.constant_(param, 0)
            elif "weight" in name:
                nn.init.orthogonal_(param, 1.0)
        self.actor_mean = nn.Sequential(  # pi_theta: mean through tanh
            layer_init(nn.Linear(hidden, hidden)), nn.Tanh(), layer_init(nn.Linear(hidden, act_dim), std=0.01), nn.Tanh()
        )
        self.actor_logstd = nn.Parameter(torch.full((1, act_dim), log_std_init))  # state-independent
        self.critic = nn.Sequential(layer_init(nn.Linear(hidden, hidden)), nn.Tanh(), layer_init(nn.Linear(hidden, 1), std=1.0))
        self.predictor = nn.Sequential(  # g_phi(Phi_{t-1}) -> s_hat_t, normalized observation space
            layer_init(nn.Linear(hidden, hidden)), nn.Tanh(), layer_init(nn.Linear(hidden, obs_dim), std=0.01)
        )
        self.residual_analyzer = nn.Sequential(  # d_phi(res_t) -> attack logit
            layer_init(nn.Linear(obs_dim, 64)), nn.Tanh(), layer_init(nn.Linear(64, 64)), nn.Tanh(), layer_init(nn.Linear(64, 1), std=1.0)
        )

    # --- observation normalization -------------------------------------------------------------
    def normalize(self, obs_raw):
        return torch.clamp((obs_raw - self.obs_mean) / torch.sqrt(self.obs_var + 1e-8), -self.clip_obs, self.clip_obs)

    @torch.no_grad()
    def update_obs_rms(self, obs_raw):
        """Merge a batch (batch, obs_dim) of clean observations into the running mean/var (Welford). In numpy,
        in place on views of the buffers: it runs every rollout step on 8 rows, where one torch op costs
        several numpy ops (README, speed)."""
        x = np.asarray(obs_raw, dtype=np.float32)
        mean, var, count = self.obs_mean.numpy(), self.obs_var.numpy(), self.obs_count.numpy()
        batch_count = x.shape[0]
        batch_mean = x.sum(0) / batch_count
        centered = x - batch_mean
        batch_var = (centered * centered).sum(0) / batch_count
        delta, total = batch_mean - mean, count + batch_count
        var[:] = (var * count + batch_var * batch_count + delta * delta * (count * batch_count / total)) / total
        mean += delta * (batch_count / total)
        count[...] = total

    # --- backbone ------------------------------------------------------------------------------
    def zero_state(self, batch):
        return (torch.zeros(1, batch, self.hidden), torch.zeros(1, batch, self.hidden))

    def step_lstm(self, obs_norm, lstm_state, episode_start):
        """One step for a batch of envs. obs_norm (B, obs_dim), episode_start (B,) in {0, 1}.
        The state is zeroed where a new episode starts (Alg. 1 l.13). Returns Phi_t (B, d_h), (h, c)."""
        keep = (1.0 - episode_start).view(1, -1, 1)
        out, lstm_state = self.lstm(obs_norm.unsqueeze(0), (lstm_state[0] * keep, lstm_state[1] * keep))
        return out[0], lstm_state

    def lstm_cell(self, obs_norm, hh, c_prev):
        """The nn.LSTM step written out (gate order i, f, g, o), for the rollout's fast path.
        hh = W_hh h_{t-1} + b_hh + b_ih, (B, 4 d_h). Returns h_t, c_t and the gates (for dV/ds)."""
        i, f, g, o = torch.addmm(hh, obs_norm, self.lstm.weight_ih_l0.t()).chunk(4, 1)
        i, f, g, o = i.sigmoid(), f.sigmoid(), g.tanh(), o.sigmoid()
        c = torch.addcmul(f * c_prev, i, g)
        tanh_c = c.tanh()
        return o * tanh_c, c, (i, f, g, o, tanh_c)

    def run_lstm(self, obs_norm, state):
        """self.lstm over a sequence (T, B, obs_dim) from state; returns the output (T, B, d_h). With
        self.lstm_kernels set, the same through LSTMSequence (equal, tested)."""
        if self.lstm_kernels is None:
            return self.lstm(obs_norm, state)[0]
        lstm = self.lstm
        return LSTMSequence.apply(self.lstm_kernels, obs_norm, state[0], state[1], lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0)

    def unroll_masked_loop(self, obs_norm, starts, lstm_state):
        """Reference TBPTT unroll: a step loop with the state reset where starts[t] = 1.
        obs_norm (T, B, obs_dim), starts (T, B). Returns Phi (T, B, d_h), final state."""
        features = []
        for t in range(obs_norm.shape[0]):
            phi, lstm_state = self.step_lstm(obs_norm[t], lstm_state, starts[t])
            features.append(phi)
        return torch.stack(features), lstm_state

    def unroll(self, obs_norm, starts, init_state=None):
        """TBPTT unroll (Alg. 1 l.19) from init_state (zero if None) in one fused nn.LSTM call. Equal to
        unroll_masked_loop (tested). obs_norm (T, B, obs_dim), starts (T, B), init_state (1, B, d_h) x 2.
        Returns Phi (T, B, d_h)."""
        T, B = starts.shape
        if init_state is None:
            init_state = self.zero_state(B)
        keep = (1.0 - starts[0]).view(1, -1, 1)  # a sequence that opens an episode starts from zero
        h0, c0 = init_state[0] * keep, init_state[1] * keep
        if not starts[1:].any():
            return self.run_lstm(obs_norm, (h0, c0))
        # Episode starts inside: cut every sequence there into segments, left-align the S segments in a
        # (T, S) batch (the first segment of each sequence keeps its initial state, the others start at
        # zero) and run them in one call. The LSTM is causal: the padding after a segment's end never
        # reaches that segment's outputs, and nothing is read from it.
        begins = starts.t().reshape(-1).clone()  # (B*T,), sequence-major: 1 where a segment begins
        begins[::T] = 1
        b_idx, t_idx = torch.arange(B).repeat_interleave(T), torch.arange(T).repeat(B)
        segment = begins.cumsum(0).long() - 1  # the segment of each (b, t)
        first_t = t_idx[begins.bool()]  # (S,) where each segment begins
        pos = t_idx - first_t[segment]  # position of (b, t) inside its segment
        padded = obs_norm.new_zeros(T, len(first_t), obs_norm.shape[2])
        padded[pos, segment] = obs_norm[t_idx, b_idx]
        opens = (first_t == 0).nonzero().squeeze(1)  # the first segment of each sequence, in order of b
        h_init = h0.new_zeros(1, len(first_t), self.hidden).index_copy(1, opens, h0)
        c_init = c0.new_zeros(1, len(first_t), self.hidden).index_copy(1, opens, c0)
        out = self.run_lstm(padded, (h_init, c_init))
        return out[pos, segment].reshape(B, T, self.hidden).transpose(0, 1)

    # --- heads ---------------------------------------------------------------------------------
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


class PhaseTimer:
    """Wall-clock seconds per phase of the loop; lap(phase) books the time since the previous lap."""

    def __init__(self):
        self.seconds, self.last = {}, time.perf_counter()

    def lap(self, phase):
        now = time.perf_counter()
        self.seconds[phase] = self.seconds.get(phase, 0.0) + now - self.last
        self.last = now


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
        features, _ = agent.step_lstm(agent.normalize(obs), (lstm_state[0][:, idx], lstm_state[1][:, idx]), episode_start[idx])
        (grad,) = torch.autograd.grad(-agent.get_value(features).sum(), obs)  # envs independent: grad of sum = per-env grads
    delta = eps * grad.sign()
    if attack_space == "normalized":  # eps in normalized units: scale the step back to raw by sqrt(Var[s])
        delta = delta * torch.sqrt(agent.obs_var + 1e-8)
    attacked = obs_raw.clone()
    attacked[idx] += delta
    return attacked


@torch.no_grad()
def attack_and_step(agent, obs_raw, lstm_state, episode_start, eps, attack_mask, attack_space="raw"):
    """The rollout's fast path for Alg. 1 l.6-10: fgsm_attack, then normalize and step_lstm, in one pass
    with the gradient of V written out (no autograd): dV/ds through the critic (Linear-Tanh-Linear), the
    LSTM cell and the normalization clamp. W_hh h_{t-1} is computed once for the gradient and the step.
    Equal to the autograd reference (tested). Returns obs_seen_raw, obs_norm (what the agent saw),
    clean_norm, Phi_t (B, d_h) and the new state."""
    keep = (1.0 - episode_start).unsqueeze(1)  # state zeroed at an episode start (l.13)
    h_prev, c_prev = lstm_state[0][0] * keep, lstm_state[1][0] * keep
    lstm = agent.lstm
    hh = torch.addmm(lstm.bias_ih_l0 + lstm.bias_hh_l0, h_prev, lstm.weight_hh_l0.t())
    z = (obs_raw - agent.obs_mean) * torch.rsqrt(agent.obs_var + 1e-8)
    clean_norm = z.clamp(-agent.clip_obs, agent.clip_obs)
    obs_seen, obs_norm = obs_raw, clean_norm
    if eps > 0 and attack_mask.any():
        h, _, (i, f, g, o, tanh_c) = agent.lstm_cell(clean_norm, hh, c_prev)
        hidden_layer, output_layer = agent.critic[0], agent.critic[2]
        a1 = torch.addmm(hidden_layer.bias, h, hidden_layer.weight.t()).tanh()
        dv_dh = ((1 - a1 * a1) * output_layer.weight).mm(hidden_layer.weight)  # (B, d_h)
        dv_dc = dv_dh * o * (1 - tanh_c * tanh_c)
        dv_dgates = torch.cat([dv_dc * g * i * (1 - i), dv_dc * c_prev * f * (1 - f), dv_dc * i * (1 - g * g), dv_dh * tanh_c * o * (1 - o)], 1)
        inside = (z >= -agent.clip_obs) & (z <= agent.clip_obs)  # the clamp passes gradient only inside
        dv_ds = dv_dgates.mm(lstm.weight_ih_l0) * inside  # times 1/sqrt(Var[s]) > 0 (l.7): no change of sign
        delta = -eps * dv_ds.sign()  # l.8: sign of the gradient of -V
        if attack_space == "normalized":
            delta = delta * torch.sqrt(agent.obs_var + 1e-8)
        obs_seen = torch.where(attack_mask.unsqueeze(1), obs_raw + delta, obs_raw)
        obs_norm = agent.normalize(obs_seen)
    h, c, _ = agent.lstm_cell(obs_norm, hh, c_prev)  # l.10 on the observation the agent sees
    return obs_seen, obs_norm, clean_norm, h, (h.unsqueeze(0), c.unsqueeze(0))


# --- the C kernels: the rollout step (same arithmetic as the PyTorch step, one call per step) and the update's
# LSTM recurrences (an autograd Function equal to nn.LSTM); both tested equal to PyTorch (README) ---
KERNEL_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "kernels")
KERNEL_FILES = ("linear.h", "rollout_step.c", "lstm_sequence.c")
# -ffast-math for the vectorized expf/tanhf, at compile time only: linked with it, GCC < 13 would set flush-to-zero
# for the whole process and change every torch op on denormals. -fno-semantic-interposition: -fPIC alone made
# the LSTM recurrence ~1.7x slower here (GCC 12). -fopenmp: the update's recurrences run on torch's OpenMP threads
KERNEL_CFLAGS = ("-O3", "-march=native", "-ffast-math", "-fPIC", "-fno-semantic-interposition", "-fopenmp")


def load_kernels():
    """Compile kernels/*.c with gcc once (cached by source and CPU) and load them with ctypes. Returns the
    library (rollout_step, lstm_sequence_forward, lstm_sequence_backward), or raises OSError /
    subprocess.CalledProcessError when it cannot be built."""
    import ctypes
    import hashlib
    import tempfile

    key = hashlib.sha256(" ".join(KERNEL_CFLAGS).encode())
    for name in KERNEL_FILES:
        with open(os.path.join(KERNEL_DIR, name), "rb") as f:
            key.update(f.read())
    if os.path.exists("/proc/cpuinfo"):  # -march=native: a cached build is only good for the CPU it was made on
        with open("/proc/cpuinfo") as f:
            key.update(next((line for line in f if line.startswith("flags")), "").encode())
    cache = os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "trident")
    library = os.path.join(cache, f"kernels_{key.hexdigest()[:16]}.so")
    if not os.path.exists(library):
        os.makedirs(cache, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=cache) as tmp:
            sources = [name for name in KERNEL_FILES if name.endswith(".c")]
            objects = [f"{tmp}/{name[:-2]}.o" for name in sources]
            for name, obj in zip(sources, objects):
                subprocess.run(["gcc", *KERNEL_CFLAGS, "-c", os.path.join(KERNEL_DIR, name), "-o", obj], check=True, capture_output=True)
            subprocess.run(["gcc", "-shared", "-fopenmp", *objects, "-o", f"{tmp}/k.so", "-lm"], check=True, capture_output=True)
            os.replace(f"{tmp}/k.so", library)  # atomic: a concurrent run sees no half-written library
    kernels = ctypes.CDLL(library)
    signatures = {
        "rollout_step": [ctypes.c_int] * 4 + [ctypes.c_void_p] * 6 + [ctypes.c_float, ctypes.c_int, ctypes.c_float] + [ctypes.c_void_p] * 25,
        "lstm_sequence_forward": [ctypes.c_int] * 3 + [ctypes.c_void_p] * 8,
        "lstm_sequence_backward": [ctypes.c_int] * 3 + [ctypes.c_void_p] * 10,
    }
    for name, argtypes in signatures.items():
        getattr(kernels, name).restype, getattr(kernels, name).argtypes = None, argtypes
    return kernels


def pack_panels(w):
    """A matrix (k, n) for the C kernel's matmuls: with n a multiple of 32, reordered into panels of 32
    columns (n / 32, k, 32), each read front to back; otherwise (and vectors) as it is, contiguous."""
    if w.dim() == 2 and w.shape[1] % 32 == 0:
        return w.reshape(w.shape[0], w.shape[1] // 32, 32).transpose(0, 1).contiguous()
    return w.contiguous()


class RolloutKernel:
    """The rollout's PyTorch step (agent.update_obs_rms, attack_and_step, agent.actor_mean, torch.normal) in
    one call of the C kernel. Equal to it to float tolerance (tests/test_kernel.py). prepare() takes the
    weights once per rollout (they are fixed there)."""

    def __init__(self, kernels, agent, num_envs, eps, attack_space):
        self.kernel, self.agent, self.num_envs, self.eps, self.normalized = kernels.rollout_step, agent, num_envs, float(eps), int(attack_space == "normalized")
        self.work = torch.empty(num_envs * (20 * agent.hidden + 2 * agent.obs_dim))

    @torch.no_grad()
    def prepare(self):
        agent, lstm = self.agent, self.agent.lstm
        critic1, critic2, actor1, actor2 = agent.critic[0], agent.critic[2], agent.actor_mean[0], agent.actor_mean[2]
        self.weights = [pack_panels(w.detach()) for w in (  # the order of the C signature; (in, out) for the matmuls
            lstm.weight_ih_l0, lstm.weight_ih_l0.t(), lstm.weight_hh_l0.t(), lstm.bias_ih_l0 + lstm.bias_hh_l0,
            critic1.weight, critic1.weight.t(), critic1.bias, critic2.weight, actor1.weight.t(), actor1.bias, actor2.weight.t(), actor2.bias,
            agent.actor_logstd.exp())]
        # the statistics change in place every step, the weights not at all until the next prepare(): their addresses hold
        self.fixed_ptrs = [agent.obs_mean.data_ptr(), agent.obs_var.data_ptr(), agent.obs_count.data_ptr(), *(w.data_ptr() for w in self.weights)]

    @torch.no_grad()
    def step(self, obs_raw, lstm_state, episode_start, attack_mask, noise, out=None):
        """Merges obs_raw (clean) into the agent's running statistics, then attack_and_step and the actor's mean
        on the same inputs, and draws the action mean + std * noise (noise = torch.randn(num_envs, act_dim): the
        draw of torch.normal(mean, std)). obs_norm, clean_norm, Phi_t and the action are written into out (four
        (num_envs, ...) float32 contiguous tensors: the rollout's storage at this step) or new tensors.
        Returns obs_seen_raw, obs_norm, clean_norm, Phi_t, (h, c), actor mean, action."""
        agent, (num_envs, obs_dim) = self.agent, obs_raw.shape
        if num_envs > self.num_envs:  # the work buffer is sized for num_envs rows
            raise ValueError(f"RolloutKernel was built for {self.num_envs} envs, got {num_envs}")
        # the C side reads raw float32 / bool memory: no-ops for what the rollout passes
        obs_raw, h_in, c_in, noise = (x.to(torch.float32).contiguous() for x in (obs_raw, lstm_state[0], lstm_state[1], noise))
        episode_start, attack_mask = episode_start.to(torch.float32).contiguous(), attack_mask.to(torch.bool).contiguous()
        if out is None:
            out = (torch.empty(num_envs, obs_dim), torch.empty(num_envs, obs_dim), torch.empty(num_envs, agent.hidden), torch.empty(num_envs, agent.act_dim))
        norm, clean, features, action = out
        for t, width in zip(out, (obs_dim, obs_dim, agent.hidden, agent.act_dim)):  # the C side writes num_envs * width floats
            if t.dtype != torch.float32 or not t.is_contiguous() or t.numel() != num_envs * width:
                raise ValueError(f"RolloutKernel.step: out needs float32 contiguous tensors of {num_envs} x {width}, got {t.dtype} {tuple(t.shape)}")
        seen, h, c, mean = torch.empty(num_envs, obs_dim), torch.empty(1, num_envs, agent.hidden), torch.empty(1, num_envs, agent.hidden), torch.empty(num_envs, agent.act_dim)
        self.kernel(num_envs, obs_dim, agent.hidden, agent.act_dim, obs_raw.data_ptr(), h_in.data_ptr(), c_in.data_ptr(),
                    episode_start.data_ptr(), attack_mask.data_ptr(), noise.data_ptr(), self.eps, self.normalized, agent.clip_obs,
                    *self.fixed_ptrs, seen.data_ptr(), norm.data_ptr(), clean.data_ptr(), h.data_ptr(), c.data_ptr(),
                    features.data_ptr(), mean.data_ptr(), action.data_ptr(), self.work.data_ptr())
        return seen, norm, clean, features, (h, c), mean, action


class LSTMSequence(torch.autograd.Function):
    """nn.LSTM's output over a whole sequence, with the two recurrences (forward, and backward through time) in
    kernels/lstm_sequence.c and the rest as large matmuls in torch: the input projection before, the weight and
    input gradients after. Equal to nn.LSTM to float tolerance, output and every gradient (tests/test_kernel.py).
    x (T, B, D), h0 and c0 (1, B, H); returns the output (T, B, H), not the final state (the update never reads it)."""

    @staticmethod
    def forward(ctx, kernels, x, h0, c0, w_ih, w_hh, b_ih, b_hh):
        T, B, D = x.shape
        H = w_hh.shape[1]
        if any(t.dtype != torch.float32 for t in (x, h0, c0, w_ih, w_hh, b_ih, b_hh)):  # the C side reads raw float32 memory
            raise TypeError("LSTMSequence works in float32 only")
        x, h0, c0 = x.contiguous(), h0.contiguous(), c0.contiguous()
        x_proj = torch.addmm(b_ih + b_hh, x.view(T * B, D), w_ih.t())  # (T*B, 4H): x W_ih^T + b for every step at once
        h, c, tanh_c, gates = torch.empty(T, B, H), torch.empty(T, B, H), torch.empty(T, B, H), torch.empty(T, B, 4 * H)
        w_hh_t = pack_panels(w_hh.t())
        kernels.lstm_sequence_forward(T, B, H, x_proj.data_ptr(), h0.data_ptr(), c0.data_ptr(), w_hh_t.data_ptr(),
                                      h.data_ptr(), c.data_ptr(), tanh_c.data_ptr(), gates.data_ptr())
        ctx.kernels = kernels
        ctx.save_for_backward(x, h0, c0, w_ih, w_hh, h, c, tanh_c, gates)
        return h

    @staticmethod
    def backward(ctx, dh):
        x, h0, c0, w_ih, w_hh, h, c, tanh_c, gates = ctx.saved_tensors
        T, B, D = x.shape
        H = w_hh.shape[1]
        dh, w_hh_packed = dh.contiguous(), pack_panels(w_hh)
        dgates, dh0, dc0, work = torch.empty(T, B, 4 * H), torch.empty(1, B, H), torch.empty(1, B, H), torch.empty(2 * B * H)
        ctx.kernels.lstm_sequence_backward(T, B, H, dh.data_ptr(), c0.data_ptr(), c.data_ptr(), tanh_c.data_ptr(), gates.data_ptr(),
                                           w_hh_packed.data_ptr(), dgates.data_ptr(), dh0.data_ptr(), dc0.data_ptr(), work.data_ptr())
        dgates = dgates.view(T * B, 4 * H)
        h_prev = torch.cat([h0, h[:-1]]).view(T * B, H)  # h_{t-1} for every step
        d_bias = dgates.sum(0)
        dx = dgates.mm(w_ih).view(T, B, D) if ctx.needs_input_grad[1] else None
        return None, dx, dh0, dc0, dgates.t().mm(x.view(T * B, D)), dgates.t().mm(h_prev), d_bias, d_bias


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


def evaluate_sequences(agent, obs_norm, starts, actions, init_state=None):
    """The update's forward over whole TBPTT sequences (T, B, ...): used for the old log-probs and values
    after the rollout and for the new ones in each minibatch, so the first ratio is exactly 1."""
    features = agent.unroll(obs_norm, starts, init_state)
    dist = agent.action_dist(features)
    return features, dist.log_prob(actions).sum(-1), dist.entropy().sum(-1), agent.get_value(features)


def save_checkpoint(path, agent, args, global_step, iteration):
    """Atomic: write a temp file then rename, so a crash leaves the last good checkpoint."""
    import mujoco

    checkpoint = {
        "algo": ALGO,
        "args": asdict(args),
        "state_dict": agent.state_dict(),
        "obs_rms": {"mean": agent.obs_mean, "var": agent.obs_var, "count": agent.obs_count},
        "env_id": args.env_id,
        "obs_dim": agent.obs_dim,
        "act_dim": agent.act_dim,
        "hidden": agent.hidden,
        "versions": {"torch": str(torch.__version__), "gymnasium": str(gym.__version__), "mujoco": str(mujoco.__version__),
                     "numpy": str(np.__version__), "python": sys.version.split()[0]},
        "global_step": global_step,
        "iteration": iteration,
    }
    tmp = f"{path}.tmp"
    torch.save(checkpoint, tmp)
    os.replace(tmp, path)


def load_agent(path):
    """Rebuild an Agent from a checkpoint (data only: weights_only=True). Returns (agent, checkpoint)."""
    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(checkpoint, dict) or checkpoint.get("algo") != ALGO:
        raise ValueError(f"{path} is not a {ALGO} checkpoint")
    agent = Agent(checkpoint["obs_dim"], checkpoint["act_dim"], checkpoint["hidden"], checkpoint["args"]["log_std_init"])
    agent.load_state_dict(checkpoint["state_dict"])
    return agent.eval(), checkpoint


if __name__ == "__main__":
    args = tyro.cli(Args)
    check_args(args)
    check_env(args.env_id)
    kernels = None  # the C kernels, built before anything is written
    if args.rollout_kernel != "torch" or args.update_kernel != "torch":
        try:
            kernels = load_kernels()
        except (OSError, subprocess.CalledProcessError) as e:
            for flag in ("rollout_kernel", "update_kernel"):
                if getattr(args, flag) == "c":
                    fail(f"--{flag.replace('_', '-')} c: kernels/*.c cannot be built or loaded ({type(e).__name__})")
            print(f"C kernels unavailable ({type(e).__name__}); using PyTorch (--rollout-kernel torch --update-kernel torch)", file=sys.stderr)
    args.batch_size = args.num_envs * args.num_steps
    num_sequences = args.batch_size // args.seq_len
    sequences_per_minibatch = num_sequences // args.num_minibatches
    args.minibatch_size = sequences_per_minibatch * args.seq_len
    args.num_iterations = args.total_timesteps // args.batch_size
    run_name = f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join("runs", run_name)
    if args.track or args.save_model:
        os.makedirs(run_dir, exist_ok=True)
    checkpoint_path = os.path.join(run_dir, "trident.pt")
    writer = None
    if args.track:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(run_dir)
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in vars(args).items()))

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.set_num_threads(args.threads)
    torch.distributions.Distribution.set_default_validate_args(False)  # per-step checks cost time, prove nothing here
    attack_rng = np.random.default_rng(args.seed)

    # env setup
    envs = make_envs(args.env_id, args.num_envs, args.gamma)
    obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    action_low, action_high = (torch.as_tensor(b, dtype=torch.float32) for b in (envs.single_action_space.low, envs.single_action_space.high))

    agent = Agent(obs_dim, act_dim, args.hidden, args.log_std_init)  # Alg. 1 l.1
    use_c = {flag: kernels is not None and getattr(args, flag) != "torch" for flag in ("rollout_kernel", "update_kernel")}
    rollout_kernel = RolloutKernel(kernels, agent, args.num_envs, args.eps, args.attack_space) if use_c["rollout_kernel"] else None
    if use_c["update_kernel"]:
        agent.lstm_kernels = kernels  # the update's unroll through LSTMSequence
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5, fused=True)  # fused: one kernel, not one per tensor

    # ALGO Logic: storage setup. Convention: starts[t] = 1 when obs[t] is the first observation of an
    # episode (the previous one ended at t - 1, by termination or by truncation). A truncated episode is
    # not terminal: its step reward gets gamma * V(final_obs) added, so GAE may then cut at the boundary.
    obs = torch.zeros((args.num_steps, args.num_envs, obs_dim))  # normalized, as the agent saw it (Alg. 1 l.12)
    clean_obs = torch.zeros((args.num_steps, args.num_envs, obs_dim))  # normalized clean obs: the predictor's target
    actions = torch.zeros((args.num_steps, args.num_envs, act_dim))
    rewards = torch.zeros((args.num_steps, args.num_envs))
    starts = torch.zeros((args.num_steps, args.num_envs))
    attack_labels = torch.zeros((args.num_steps, args.num_envs))  # y_t
    rollout_features = torch.zeros((args.num_steps, args.num_envs, args.hidden))  # Phi_t with full history
    # (num_steps, num_envs, ...) -> (seq_len, num_sequences, ...): env e's k-th chunk is sequence k * num_envs + e
    def to_sequences(x):
        return x.reshape(args.num_steps // args.seq_len, args.seq_len, args.num_envs, *x.shape[2:]).transpose(0, 1).reshape(
            args.seq_len, num_sequences, *x.shape[2:]
        )

    def from_sequences(x):
        return x.reshape(args.seq_len, args.num_steps // args.seq_len, args.num_envs).transpose(0, 1).reshape(
            args.num_steps, args.num_envs
        )

    num_chunks = args.num_steps // args.seq_len
    chunk_h = torch.zeros((num_chunks, args.num_envs, args.hidden))  # LSTM state entering each sequence's first step
    chunk_c = torch.zeros((num_chunks, args.num_envs, args.hidden))

    # TRY NOT TO MODIFY: start the game
    global_step = 0
    start_time = time.time()
    timer = PhaseTimer()  # env, forward, fgsm, update, logging: the benchmark's breakdown
    next_obs_np, _ = envs.reset(seed=[args.seed + i for i in range(args.num_envs)])
    next_obs = torch.as_tensor(next_obs_np, dtype=torch.float32)
    next_start = torch.ones(args.num_envs)
    lstm_state = agent.zero_state(args.num_envs)  # h_0 = 0 (Alg. 1 l.3)
    prev_features = torch.zeros(args.num_envs, args.hidden)  # Phi_{t-1} at the rollout's first step
    episodic_returns = []

    for iteration in range(1, args.num_iterations + 1):  # Alg. 1 l.2
        if args.anneal_lr:
            frac = 1.0 - (iteration - 1.0) / args.num_iterations
            optimizer.param_groups[0]["lr"] = frac * args.learning_rate
        first_prev_features = prev_features
        with torch.no_grad():  # the weights are fixed during the rollout
            action_std = agent.actor_logstd.exp().expand(args.num_envs, act_dim)  # the PyTorch step's
        if rollout_kernel is not None:
            rollout_kernel.prepare()  # the C step's copy of the weights and the std
        timer.lap("logging")

        # ---- Rollout with FGSM attacks (Alg. 1 l.4-15) ----
        for step in range(args.num_steps):
            global_step += args.num_envs
            if step % args.seq_len == 0:
                chunk_h[step // args.seq_len], chunk_c[step // args.seq_len] = lstm_state[0][0], lstm_state[1][0]
            attack_mask = torch.from_numpy(attack_rng.random(args.num_envs) < args.p_attack)  # Alg. 1 l.6
            timer.lap("forward")
            # l.7-10, 12: FGSM on -V in raw space, then the LSTM step on what the agent sees (fast path of
            # fgsm_attack + normalize + step_lstm), the actor's mean and a_t ~ pi_theta_old(Phi_t), into the storage
            if rollout_kernel is not None:  # the same in one C call, the running statistics' update included
                lstm_state = rollout_kernel.step(next_obs, lstm_state, next_start, attack_mask, torch.randn(args.num_envs, act_dim),
                                                 out=(obs[step], clean_obs[step], rollout_features[step], actions[step]))[4]
            else:
                agent.update_obs_rms(next_obs)  # statistics of clean observations only
                _, obs[step], clean_obs[step], rollout_features[step], lstm_state = attack_and_step(
                    agent, next_obs, lstm_state, next_start, args.eps, attack_mask, args.attack_space
                )
                with torch.no_grad():
                    actions[step] = torch.normal(agent.actor_mean(rollout_features[step]), action_std)  # Normal(mean, std).sample()
            timer.lap("fgsm")  # the statistics, the attack, the LSTM step, the actor's mean and the draw, fused
            starts[step] = next_start
            attack_labels[step] = attack_mask
            timer.lap("forward")

            # TRY NOT TO MODIFY: execute the game and log data (l.11)
            next_obs_np, reward, terminations, truncations, infos = envs.step(torch.clamp(actions[step], action_low, action_high).numpy())
            reward = torch.as_tensor(reward, dtype=torch.float32)
            if truncations.any():  # bootstrap a time-limit cut with V(final_obs) under the episode's own state
                idx = np.nonzero(truncations & ~terminations)[0]
                final_obs = torch.as_tensor(np.stack(infos["final_obs"][idx]), dtype=torch.float32)
                with torch.no_grad():
                    final_features, _ = agent.step_lstm(
                        agent.normalize(final_obs), (lstm_state[0][:, idx], lstm_state[1][:, idx]), torch.zeros(len(idx))
                    )
                    reward[idx] += args.gamma * agent.get_value(final_features)
            rewards[step] = reward
            timer.lap("env")
            next_obs = torch.as_tensor(next_obs_np, dtype=torch.float32)
            next_start = torch.as_tensor(np.logical_or(terminations, truncations), dtype=torch.float32)  # l.13
            if "episode" in infos:
                finished = infos["_episode"]
                for r, l in zip(infos["episode"]["r"][finished], infos["episode"]["l"][finished]):
                    episodic_returns.append(float(r))
                    if writer:
                        writer.add_scalar("charts/episodic_return", r, global_step)
                        writer.add_scalar("charts/episodic_length", l, global_step)
        prev_features = rollout_features[-1].clone()  # the storage is overwritten by the next rollout
        timer.lap("env")

        # ---- Detection during the rollout (logged, never acted on): Phi_{t-1} with full history ----
        with torch.no_grad():
            prev_phi = torch.cat([first_prev_features.unsqueeze(0), rollout_features[:-1]])  # (num_steps, num_envs, d_h)
            _, residual, logits = agent.detect(prev_phi, obs)
            has_prev = starts == 0  # no Phi_{t-1} of the same episode at an episode start
            flagged, truth = (logits > 0)[has_prev], attack_labels[has_prev].bool()
            tp, fp = (flagged & truth).sum().item(), (flagged & ~truth).sum().item()
            tn, fn = (~flagged & ~truth).sum().item(), (~flagged & truth).sum().item()
            residual_norm = residual.norm(dim=-1)[has_prev]
            det_accuracy = (tp + tn) / max(tp + tn + fp + fn, 1)

        # ---- Old log-probs and values, computed as the update computes them (same sequences and states) ----
        b_obs, b_clean_obs, b_actions = to_sequences(obs), to_sequences(clean_obs), to_sequences(actions)
        b_starts, b_labels = to_sequences(starts), to_sequences(attack_labels)
        if args.tbptt_init == "stored":  # (num_chunks, num_envs, d_h) -> (1, num_sequences, d_h), same order
            b_init = (chunk_h.reshape(1, num_sequences, args.hidden), chunk_c.reshape(1, num_sequences, args.hidden))
        else:
            b_init = agent.zero_state(num_sequences)
        with torch.no_grad():
            _, b_logprobs, _, b_values = evaluate_sequences(agent, b_obs, b_starts, b_actions, b_init)
            values = from_sequences(b_values)
            next_features, _ = agent.step_lstm(agent.normalize(next_obs), lstm_state, next_start)
            next_value = agent.get_value(next_features)
            advantages, returns = compute_gae(rewards, values, starts, next_value, next_start, args.gamma, args.gae_lambda)
        b_advantages, b_returns = to_sequences(advantages), to_sequences(returns)
        # the predictor needs Phi_{t-1} of the same episode inside the sequence
        b_has_prev = torch.cat([torch.zeros(1, num_sequences), 1.0 - b_starts[1:]])  # (seq_len, num_sequences)

        # ---- Optimizing the policy, value and detector (Alg. 1 l.17-29) ----
        timer.lap("update")  # detection metrics, old log-probs, GAE
        seq_inds = np.arange(num_sequences)
        clipfracs = []
        for epoch in range(args.update_epochs):
            np.random.shuffle(seq_inds)
            for start in range(0, num_sequences, sequences_per_minibatch):
                mb = seq_inds[start : start + sequences_per_minibatch]  # whole sequences (Alg. 1 l.18)
                mb_init = (b_init[0][:, mb], b_init[1][:, mb])
                features, newlogprob, entropy, newvalue = evaluate_sequences(agent, b_obs[:, mb], b_starts[:, mb], b_actions[:, mb], mb_init)
                # cap: a ratio above e^20 (an action the old policy all but excluded) carries no gradient, not inf * 0 = NaN
                logratio = (newlogprob - b_logprobs[:, mb]).clamp(max=20.0)
                ratio = logratio.exp()
                with torch.no_grad():
                    old_approx_kl = (-logratio).mean()
                    approx_kl = ((ratio - 1) - logratio).mean()
                    clipfracs += [((ratio - 1.0).abs() > args.clip_coef).float().mean().item()]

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
                    v_clipped = b_values[:, mb] + torch.clamp(newvalue - b_values[:, mb], -args.clip_coef, args.clip_coef)
                    v_loss_clipped = (v_clipped - b_returns[:, mb]) ** 2
                    v_loss = 0.5 * torch.max(v_loss_unclipped, v_loss_clipped).mean()
                else:
                    v_loss = 0.5 * ((newvalue - b_returns[:, mb]) ** 2).mean()

                # Detection loss (l.22-25): s_hat_t from detach(Phi_{t-1}), t = 1..T-1 of each sequence
                obs_pred, _, det_logits = agent.detect(features[:-1].detach(), b_obs[1:, mb])
                has_prev = b_has_prev[1:, mb]
                num_valid = has_prev.sum().clamp(min=1)
                focal = (focal_loss(det_logits, b_labels[1:, mb], args.focal_alpha, args.focal_gamma) * has_prev).sum() / num_valid
                pred_loss = (((obs_pred - b_clean_obs[1:, mb]) ** 2).mean(-1) * has_prev).sum() / num_valid
                detect_loss = focal + args.pred_coef * pred_loss

                loss = pg_loss - args.ent_coef * entropy_loss + v_loss * args.vf_coef + args.lambda_d * detect_loss  # l.26
                if not torch.isfinite(loss):
                    print(f"error: non-finite loss at iteration {iteration} (policy {pg_loss.item()}, value {v_loss.item()}, "
                          f"detect {detect_loss.item()}); stopping, the last good checkpoint is kept", file=sys.stderr)
                    sys.exit(1)

                optimizer.zero_grad()  # l.27
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm, foreach=True)
                optimizer.step()

            if args.target_kl is not None and approx_kl > args.target_kl:
                break
        timer.lap("update")

        y_pred, y_true = b_values.flatten().numpy(), b_returns.flatten().numpy()
        var_y = np.var(y_true)
        explained_var = np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y
        sps = int(global_step / (time.time() - start_time))
        recent_return = np.mean(episodic_returns[-10:]) if episodic_returns else float("nan")

        # TRY NOT TO MODIFY: record rewards for plotting purposes
        if writer:
            writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
            writer.add_scalar("losses/value_loss", v_loss.item(), global_step)
            writer.add_scalar("losses/policy_loss", pg_loss.item(), global_step)
            writer.add_scalar("losses/entropy", entropy_loss.item(), global_step)
            writer.add_scalar("losses/old_approx_kl", old_approx_kl.item(), global_step)
            writer.add_scalar("losses/approx_kl", approx_kl.item(), global_step)
            writer.add_scalar("losses/clipfrac", np.mean(clipfracs), global_step)
            writer.add_scalar("losses/explained_variance", explained_var, global_step)
            writer.add_scalar("losses/focal_loss", focal.item(), global_step)
            writer.add_scalar("losses/pred_loss", pred_loss.item(), global_step)
            writer.add_scalar("detection/accuracy", det_accuracy, global_step)
            writer.add_scalar("detection/precision", tp / max(tp + fp, 1), global_step)
            writer.add_scalar("detection/recall", tp / max(tp + fn, 1), global_step)
            writer.add_scalar("detection/false_positive_rate", fp / max(fp + tn, 1), global_step)
            if (~truth).any():
                writer.add_scalar("detection/residual_norm_clean", residual_norm[~truth].mean().item(), global_step)
            if truth.any():
                writer.add_scalar("detection/residual_norm_attacked", residual_norm[truth].mean().item(), global_step)
            writer.add_scalar("charts/SPS", sps, global_step)
            for phase, seconds in timer.seconds.items():
                writer.add_scalar(f"time/{phase}_seconds", seconds, global_step)
        print(f"iter {iteration}/{args.num_iterations} step {global_step} return {recent_return:.1f} "
              f"det_acc {det_accuracy:.3f} SPS {sps}", flush=True)

        if args.save_model and args.checkpoint_every and iteration % args.checkpoint_every == 0:
            save_checkpoint(checkpoint_path, agent, args, global_step, iteration)

    if args.save_model:
        save_checkpoint(checkpoint_path, agent, args, global_step, args.num_iterations)
        print(f"model saved to {checkpoint_path}")
    timer.lap("logging")
    print("phase seconds: " + " ".join(f"{phase} {seconds:.2f}" for phase, seconds in timer.seconds.items())
          + f" total {time.time() - start_time:.2f}")
    envs.close()
    if writer:
        writer.close()
