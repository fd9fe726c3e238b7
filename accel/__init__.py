"""Optional speed for trident_ppo_lstm.py and its copies: the rollout step in C and a fused TBPTT unroll.

    step_fn, unroll_fn = accel.attach(agent, rollout_step, Agent.unroll, num_envs, eps, attack_space)

attach() returns the two functions the training loop will run, with the signatures of the script's own
`rollout_step(agent, obs_raw, lstm_state, episode_start, attack_mask, eps, attack_space)` and
`Agent.unroll(agent, obs_norm, starts, init_state)`. Each piece is used only after it proved itself on the
live agent: the script's own function and the piece run on the same inputs (some envs attacked, some at an
episode start, both attack spaces; sequences with episode starts inside) and must agree to float
tolerance in the perturbation, the statistics, the features, the state and the action (the unroll: the
features and every LSTM gradient). A piece whose check fails, or that does not know the agent's layout
(another critic depth, another activation, another LSTM), is refused with one line on stderr and the
script's own function runs instead. The accelerator is CPU-only: on CUDA it steps aside.

The pieces:
- rollout step (rollout_step.c, linear.h): statistics, FGSM with dV/ds written out, the LSTM step, the
  actor's mean and the draw (mean + std * torch.randn noise, the draw Normal.sample() makes) in one C call.
  Built with gcc on first use, cached in ~/.cache/trident; without gcc it is refused with one line.
- unroll: the TBPTT unroll as one nn.LSTM call over the minibatch's sequences cut at episode starts,
  instead of the script's step loop.

The environment variable TRIDENT_ACCEL_PIECES (default "rollout_step,unroll") selects pieces; the
benchmark uses it to measure each piece's worth (docs/speed.md).
"""
import copy
import ctypes
import hashlib
import os
import subprocess
import sys
import tempfile

import torch
import torch.nn as nn
from torch.optim.optimizer import register_optimizer_step_post_hook

HERE = os.path.dirname(os.path.abspath(__file__))
SOURCES = ("linear.h", "rollout_step.c")
# -ffast-math for the vectorized expf/tanhf, at compile time only: linked with it, GCC < 13 would set flush-to-zero
# for the whole process. -fno-semantic-interposition: -fPIC alone made the loops ~1.7x slower here (GCC 12).
# -fopenmp: the envs are split over torch's OpenMP threads.
CFLAGS = ("-O3", "-march=native", "-ffast-math", "-fPIC", "-fno-semantic-interposition", "-fopenmp")
TOLERANCE = dict(rtol=1e-4, atol=1e-5)
RECHECK_EVERY = 256  # calls of the C step between two checks against the script's step on the live inputs
optimizer_steps = 0  # every optimizer.step() anywhere: fused Adam changes weights without bumping their versions


def _count_optimizer_step(optimizer, args, kwargs):
    global optimizer_steps
    optimizer_steps += 1


register_optimizer_step_post_hook(_count_optimizer_step)


def say(message):
    print(f"accel: {message}", file=sys.stderr)


def load_library():
    """Compile the C sources with gcc once (cached by source, flags and CPU) and load them with ctypes.
    Raises OSError or subprocess.CalledProcessError when it cannot be built."""
    key = hashlib.sha256(" ".join(CFLAGS).encode())
    for name in SOURCES:
        with open(os.path.join(HERE, name), "rb") as f:
            key.update(f.read())
    if os.path.exists("/proc/cpuinfo"):  # -march=native: a cached build is only good for the CPU it was made on
        with open("/proc/cpuinfo") as f:
            key.update(next((line for line in f if line.startswith("flags")), "").encode())
    cache = os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "trident")
    library = os.path.join(cache, f"accel_{key.hexdigest()[:16]}.so")
    if not os.path.exists(library):
        os.makedirs(cache, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=cache) as tmp:
            source = os.path.join(HERE, "rollout_step.c")
            command = ["gcc", *CFLAGS, "-shared", source, "-o", f"{tmp}/k.so", "-lm"]
            subprocess.run(command, check=True, capture_output=True)
            os.replace(f"{tmp}/k.so", library)  # atomic: a concurrent run sees no half-written library
    lib = ctypes.CDLL(library)
    lib.rollout_step.restype = None
    scalars = [ctypes.c_float, ctypes.c_int, ctypes.c_float]  # eps, normalized space, clip
    lib.rollout_step.argtypes = [ctypes.c_int] * 4 + [ctypes.c_void_p] * 6 + scalars + [ctypes.c_void_p] * 25
    lib.accel_threads.restype, lib.accel_threads.argtypes = ctypes.c_int, []
    return lib


def layout_problem(agent):
    """None if the agent has the layout the C step reads (trident_ppo_lstm.Agent's), else what differs."""
    lstm, critic = getattr(agent, "lstm", None), getattr(agent, "critic", None)
    actor = getattr(agent, "actor_mean", None)
    if not (type(lstm) is nn.LSTM and lstm.num_layers == 1 and not lstm.bidirectional and lstm.bias
            and not lstm.batch_first and lstm.proj_size == 0):
        return "agent.lstm is not a one-layer nn.LSTM with biases"
    kinds = lambda seq: [type(m) for m in seq] if isinstance(seq, nn.Sequential) else None  # noqa: E731
    if kinds(critic) != [nn.Linear, nn.Tanh, nn.Linear]:
        return f"agent.critic is not Linear-Tanh-Linear ({kinds(critic) and [k.__name__ for k in kinds(critic)]})"
    if kinds(actor) != [nn.Linear, nn.Tanh, nn.Linear, nn.Tanh]:
        names = kinds(actor) and [k.__name__ for k in kinds(actor)]
        return f"agent.actor_mean is not Linear-Tanh-Linear-Tanh ({names})"
    if any(p.dtype != torch.float32 for p in agent.parameters()) or agent.obs_mean.dtype != torch.float32:
        return "the agent is not float32"
    return None


def pack_panels(w):
    """A matrix (k, n) for the C matmuls: with n a multiple of 32, reordered into panels of 32 columns
    (n / 32, k, 32), each read front to back; otherwise (and vectors) as it is, contiguous."""
    if w.dim() == 2 and w.shape[1] % 32 == 0:
        return w.reshape(w.shape[0], w.shape[1] // 32, 32).transpose(0, 1).contiguous()
    return w.contiguous()


class RolloutStep:
    """The script's rollout_step for one agent, in one C call. The weights are packed again whenever they may
    have changed: after any optimizer step (a global post-step hook counts them; fused Adam does not bump the
    tensors' version counters) or any in-place edit that bumps a version counter. The running statistics are
    read and merged in place. With readable_step given, every RECHECK_EVERY calls the call is also run through
    the script's own step on copies of the agent; if the two differ, one line says so and the script's step
    runs from then on (a weight change neither signal saw, say through .data, cannot go unnoticed)."""

    def __init__(self, lib, agent, num_envs, eps, attack_space, readable_step=None):
        self.lib, self.agent, self.num_envs = lib, agent, num_envs
        self.eps, self.attack_space = float(eps), attack_space
        self.work = torch.empty(num_envs * (20 * agent.hidden + 2 * agent.obs_dim))
        self.params, self.versions, self.prepared_at = list(agent.parameters()), None, None
        self.readable_step, self.calls, self.fallen_back = readable_step, 0, False

    @torch.no_grad()
    def prepare(self):
        agent, lstm = self.agent, self.agent.lstm
        critic1, critic2, actor1, actor2 = agent.critic[0], agent.critic[2], agent.actor_mean[0], agent.actor_mean[2]
        self.weights = [pack_panels(w.detach()) for w in (  # the order of the C signature; (in, out) for the matmuls
            lstm.weight_ih_l0, lstm.weight_ih_l0.t(), lstm.weight_hh_l0.t(), lstm.bias_ih_l0 + lstm.bias_hh_l0,
            critic1.weight, critic1.weight.t(), critic1.bias, critic2.weight, actor1.weight.t(), actor1.bias,
            actor2.weight.t(), actor2.bias, agent.actor_logstd.exp())]
        self.fixed_ptrs = [agent.obs_mean.data_ptr(), agent.obs_var.data_ptr(), agent.obs_count.data_ptr(),
                           *(w.data_ptr() for w in self.weights)]
        self.versions, self.prepared_at = [p._version for p in self.params], optimizer_steps

    def __call__(self, agent, obs_raw, lstm_state, episode_start, attack_mask, eps, attack_space):
        if agent is not self.agent or float(eps) != self.eps or attack_space != self.attack_space:
            raise ValueError("accel.RolloutStep was built for another agent, eps or attack space")
        finite = all(torch.isfinite(x).all() for x in (obs_raw, *lstm_state))
        if self.fallen_back or (not finite and self.readable_step is not None):
            # the C step clamps a NaN to the clip (fminf/fmaxf): non-finite inputs take the script's step, which
            # carries them on to the non-finite-loss stop
            return self.readable_step(agent, obs_raw, lstm_state, episode_start, attack_mask, eps, attack_space)
        self.calls += 1
        if self.readable_step is not None and self.calls % RECHECK_EVERY == 1:
            difference = self.difference(obs_raw, lstm_state, episode_start, attack_mask)
            if difference:
                say(f"the C rollout step drifted from the script's rollout_step ({difference}); running the readable "
                    "one from now on")
                self.fallen_back = True
                return self.readable_step(agent, obs_raw, lstm_state, episode_start, attack_mask, eps, attack_space)
        return self.step(obs_raw, lstm_state, episode_start, attack_mask)

    def difference(self, obs_raw, lstm_state, episode_start, attack_mask):
        """None if this step (with the packed weights it would use now) and the script's give the same outputs
        on these inputs, each on its own copy of the agent's statistics."""
        reference, fast = copy.deepcopy(self.agent), copy.deepcopy(self.agent)
        if self.stale():
            self.prepare()
        pointers = [fast.obs_mean.data_ptr(), fast.obs_var.data_ptr(), fast.obs_count.data_ptr(), *self.fixed_ptrs[3:]]
        with torch.random.fork_rng():
            torch.manual_seed(1)
            expected = self.readable_step(reference, obs_raw, lstm_state, episode_start, attack_mask, self.eps,
                                          self.attack_space)
            torch.manual_seed(1)
            got = self.step(obs_raw, lstm_state, episode_start, attack_mask, pointers)
        return outputs_difference(got, expected, fast, reference)

    def stale(self):
        """True before the first prepare(), after any optimizer step since, or after an in-place weight edit."""
        return self.prepared_at != optimizer_steps or [p._version for p in self.params] != self.versions

    @torch.no_grad()
    def step(self, obs_raw, lstm_state, episode_start, attack_mask, fixed_ptrs=None):
        """The C call. fixed_ptrs: the addresses of the statistics and the packed weights (default: this step's
        own, packed again first where they may be stale)."""
        agent = self.agent
        if fixed_ptrs is None:
            if self.stale():
                self.prepare()
            fixed_ptrs = self.fixed_ptrs
        num_envs, obs_dim = obs_raw.shape
        if num_envs > self.num_envs:
            raise ValueError(f"accel.RolloutStep was built for {self.num_envs} envs, got {num_envs}")
        h_in, c_in = (x.to(torch.float32).contiguous() for x in lstm_state)  # the C side reads raw float32 memory
        obs_raw, episode_start = obs_raw.to(torch.float32).contiguous(), episode_start.to(torch.float32).contiguous()
        attack_mask = attack_mask.to(torch.bool).contiguous()
        noise = torch.randn(num_envs, agent.act_dim)  # the stream Normal(mean, std).sample() draws from
        hidden, act_dim = agent.hidden, agent.act_dim
        seen, norm, clean = (torch.empty(num_envs, obs_dim) for _ in range(3))
        h, c = torch.empty(1, num_envs, hidden), torch.empty(1, num_envs, hidden)
        features = torch.empty(num_envs, hidden)
        mean, action = torch.empty(num_envs, act_dim), torch.empty(num_envs, act_dim)
        self.lib.rollout_step(num_envs, obs_dim, hidden, act_dim, obs_raw.data_ptr(), h_in.data_ptr(), c_in.data_ptr(),
                              episode_start.data_ptr(), attack_mask.data_ptr(), noise.data_ptr(), self.eps,
                              int(self.attack_space == "normalized"), agent.clip_obs, *fixed_ptrs, seen.data_ptr(),
                              norm.data_ptr(), clean.data_ptr(), h.data_ptr(), c.data_ptr(), features.data_ptr(),
                              mean.data_ptr(), action.data_ptr(), self.work.data_ptr())
        return norm, clean, features, (h, c), action, (norm != clean).any(1)


def fused_unroll(agent, obs_norm, starts, init_state):
    """Agent.unroll in one nn.LSTM call. obs_norm (T, B, obs_dim), starts (T, B); returns Phi (T, B, d_h).
    Episode starts inside the sequences cut them into segments; the S segments are left-aligned in a (T, S)
    batch (the first segment of each sequence keeps its initial state, the others start at zero). The LSTM is
    causal: the padding after a segment's end never reaches that segment's outputs, and nothing reads it."""
    T, B = starts.shape
    keep = (1.0 - starts[0]).view(1, -1, 1)  # a sequence that opens an episode starts from zero
    h0, c0 = init_state[0] * keep, init_state[1] * keep
    if not starts[1:].any():
        return agent.lstm(obs_norm, (h0, c0))[0]
    begins = starts.t().reshape(-1).clone()  # (B*T,), sequence-major: 1 where a segment begins
    begins[::T] = 1
    b_idx, t_idx = torch.arange(B).repeat_interleave(T), torch.arange(T).repeat(B)
    segment = begins.cumsum(0).long() - 1  # the segment of each (b, t)
    first_t = t_idx[begins.bool()]  # (S,) where each segment begins
    pos = t_idx - first_t[segment]  # position of (b, t) inside its segment
    padded = obs_norm.new_zeros(T, len(first_t), obs_norm.shape[2])
    padded[pos, segment] = obs_norm[t_idx, b_idx]
    opens = (first_t == 0).nonzero().squeeze(1)  # the first segment of each sequence, in order of b
    h_init = h0.new_zeros(1, len(first_t), agent.hidden).index_copy(1, opens, h0)
    c_init = c0.new_zeros(1, len(first_t), agent.hidden).index_copy(1, opens, c0)
    out = agent.lstm(padded, (h_init, c_init))[0]
    return out[pos, segment].reshape(B, T, agent.hidden).transpose(0, 1)


PROBE_ENVS = 8  # rows of the start-up check, whatever the run's env count: every case below needs a row


def probe_inputs(agent, num_envs, generator):
    """Observations around the agent's statistics (one dimension past the clip), a random state, and the
    masks the check needs: envs at an episode start or not, attacked or not, in all four combinations."""
    std = torch.sqrt(agent.obs_var + 1e-8)
    obs = agent.obs_mean + 1.5 * std * torch.randn(num_envs, agent.obs_dim, generator=generator)
    obs[0, 0] = agent.obs_mean[0] + 2 * agent.clip_obs * std[0]  # beyond the clip: no gradient, no perturbation
    state = tuple(0.5 * torch.randn(1, num_envs, agent.hidden, generator=generator) for _ in range(2))
    start = (torch.arange(num_envs) % 3 == 1).float()
    mask = torch.arange(num_envs) % 2 == 0
    mask[1] = True  # attacked at an episode start (rows 1 and 4); 7: a start, unattacked; 3, 5: neither
    return obs, state, start, mask


def outputs_difference(got, expected, fast, reference):
    """None if two rollout-step results (and the statistics they left in two agent copies) agree to float
    tolerance, else the name of the first output that differs."""
    names = ("normalized observation (the perturbation)", "clean observation", "features", "state", "action")
    for name, a, b in zip(names, got, expected):
        for x, y in zip(a, b) if name == "state" else [(a, b)]:
            if x.shape != y.shape or not torch.allclose(x, y, **TOLERANCE):
                return f"{name} differs"
    if not torch.equal(got[5], expected[5].bool()):
        return "the attack labels differ"
    for name in ("obs_mean", "obs_var", "obs_count"):
        if not torch.allclose(getattr(fast, name), getattr(reference, name), **TOLERANCE):
            return f"the running statistics ({name}) differ"
    return None


def step_difference(agent, readable_step, lib, num_envs, eps):
    """None if the script's rollout_step and the C step agree on copies of the live agent in both attack spaces,
    else a string naming the first output that differs beyond float tolerance."""
    generator = torch.Generator().manual_seed(0)
    for attack_space in ("raw", "normalized"):
        reference, fast = copy.deepcopy(agent), copy.deepcopy(agent)
        obs, state, start, mask = probe_inputs(agent, PROBE_ENVS, generator)  # the run's num_envs may be 1
        with torch.random.fork_rng():  # the same action noise for both, and the run's own stream untouched
            torch.manual_seed(1)
            expected = readable_step(reference, obs, state, start, mask, eps, attack_space)
            torch.manual_seed(1)
            got = RolloutStep(lib, fast, PROBE_ENVS, eps, attack_space)(fast, obs, state, start, mask, eps,
                                                                        attack_space)
        difference = outputs_difference(got, expected, fast, reference)
        if difference:
            return f"{difference} in attack space {attack_space}"
    return None


def unroll_difference(agent, readable_unroll):
    """None if fused_unroll gives the script's unroll's features and LSTM gradients on the live agent."""
    generator = torch.Generator().manual_seed(0)
    T, B = 12, 5
    obs = torch.randn(T, B, agent.obs_dim, generator=generator)
    starts = torch.zeros(T, B)
    starts[0, 1] = starts[4, 2] = starts[0, 3] = starts[7, 3] = starts[11, 4] = 1  # boundaries at, inside, at the end
    init = tuple(0.5 * torch.randn(1, B, agent.hidden, generator=generator) for _ in range(2))
    weight = torch.randn(T, B, agent.hidden, generator=generator)
    params = list(agent.lstm.parameters())
    results = []
    for unroll in (readable_unroll, fused_unroll):
        features = unroll(agent, obs, starts, init)
        results.append([features.detach(), *torch.autograd.grad((features * weight).sum(), params)])
    for name, a, b in zip(("features", "weight_ih", "weight_hh", "bias_ih", "bias_hh"), *results):
        if a.shape != b.shape or not torch.allclose(a, b, rtol=1e-4, atol=1e-5):
            return f"{name} differ"
    return None


def attach(agent, rollout_step, unroll, num_envs, eps, attack_space):
    """The (step, unroll) pair for the training loop: accel's pieces where they match the script's functions on
    this agent, the script's own elsewhere. One line on stderr says which pieces run."""
    pieces = os.environ.get("TRIDENT_ACCEL_PIECES", "rollout_step,unroll").split(",")
    step_fn, unroll_fn = rollout_step, unroll
    if agent.obs_mean.device.type != "cpu":
        say(f"CPU only, the agent is on {agent.obs_mean.device.type}: running the readable PyTorch path")
        return step_fn, unroll_fn
    problem = layout_problem(agent)
    if problem:
        say(f"refused: {problem}; running the readable PyTorch path")
        return step_fn, unroll_fn
    used = []
    if "rollout_step" in pieces:
        try:
            lib = load_library()
        except (OSError, subprocess.CalledProcessError) as e:
            say(f"the C rollout step cannot be built or loaded ({type(e).__name__}); running the readable rollout_step")
        else:
            difference = step_difference(agent, rollout_step, lib, num_envs, eps if eps > 0 else 0.15)
            if difference:
                say(f"refused the C rollout step: {difference} from the script's rollout_step; running the readable "
                    "one")
            else:
                step_fn = RolloutStep(lib, agent, num_envs, eps, attack_space, readable_step=rollout_step)
                used.append("the C rollout step")
    if "unroll" in pieces:
        difference = unroll_difference(agent, unroll)
        if difference:
            say(f"refused the fused unroll: {difference} from the script's unroll; running the readable one")
        else:
            unroll_fn = fused_unroll
            used.append("the fused unroll")
    if used:
        say(f"using {' and '.join(used)}, checked equal to the script's code on this agent (--accel off: never)")
    return step_fn, unroll_fn


def attach_unroll(agent, unroll):
    """The unroll alone, for a script whose rollout step the C step does not implement (trident_mixture.py): the
    fused unroll where it matches the script's on this agent, the script's own elsewhere. One line on stderr."""
    if agent.obs_mean.device.type != "cpu" or layout_problem(agent):
        say("the fused unroll does not fit this agent: running the readable unroll")
        return unroll
    difference = unroll_difference(agent, unroll)
    if difference:
        say(f"refused the fused unroll: {difference} from the script's unroll; running the readable one")
        return unroll
    say("using the fused unroll, checked equal to the script's on this agent (--accel off: never)")
    return fused_unroll
