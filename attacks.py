"""The observation attacks, in one place: each perturbs a block of lanes (B, obs_dim) of raw observations within an
eps ball, |delta_i| <= radius_i, and never advances the victim's LSTM state.

- gradient attacks on the victim itself: fgsm (the paper's, Alg. 1 l.7-8), pgd (Madry's, best iterate), critic (the
  robust-RL suite's PGD on V), mad (SA-PPO's KL attack), adaptive and adaptive-mad (pgd and mad that also keep the
  detector quiet);
- random (uniform in the ball) and gaussian (sensor noise, clipped to the ball, labelled clean);
- learned attacks: the inference of adversary.py's checkpoints (SA-RL's policy, PA-AD's director with its FGSM actor,
  robust Sarsa's Q with its PGD), loaded by load_adversary.

eval.py's rows and adversary.py's training both call these. The training scripts keep their own attack code, as the
algorithm they train with (trident_mixture.py's perturb is the mixture's, not eval's pgd).
"""
import math
from typing import Literal, get_args

import torch
import torch.nn as nn
import torch.nn.functional as F

import plumbing

Attack = Literal["fgsm", "pgd", "critic", "mad", "random", "gaussian", "adaptive", "adaptive-mad", "adversary", "none"]
ATTACKS = get_args(Attack)  # eval.py's --attack names
SPECS = {  # each name, what it is (k: --attack-steps)
    "fgsm": "one signed step of eps on -V (the paper's training attack, Alg. 1 l.7-8)",
    "pgd": "Madry's PGD on -V: k steps of step_scale * eps / k from s (restarts from uniform starts), best iterate",
    "critic": "the robust-RL suite's PGD on -V: k steps of eps / k from a U(+-eps/10) start, last iterate",
    "mad": "SA-PPO's attack: PGD on KL(pi(s) || pi(s_hat)) from s +- (eps/10) sign(noise), best iterate",
    "random": "uniform in the eps ball",
    "gaussian": "sensor noise N(0, noise_std), clipped to the ball, at every step, labelled clean",
    "adaptive": "pgd minus kappa * max(0, logit - threshold): the best iterate the detector does not flag",
    "adaptive-mad": "mad with adaptive's detector penalty",
    "adversary": "a learned attack (adversary.py's checkpoint: SA-RL's policy, PA-AD's director, robust Sarsa's Q)",
    "none": "no attack",
}
ITERATIVE = ("pgd", "critic", "mad", "adaptive", "adaptive-mad")  # the signed-gradient ascents of iterative_attack
KINDS = ("sa-rl", "pa-ad", "rs")  # the learned attacks adversary.py trains
ADVERSARY_ALGO = "adversary"  # the algo an adversary.py checkpoint records


def attack_scale(agent, eps, noise_std, attack_space):
    """The eps ball's radius and the gaussian noise's std per raw dimension: eps and noise_std are both in the
    units of the attack space (raw, or running-normalized: times sqrt(Var[s]))."""
    unit = torch.sqrt(agent.obs_var + 1e-8) if attack_space == "normalized" else torch.ones(agent.obs_dim)
    return eps * unit, None if noise_std is None else noise_std * unit



# ---- attacks on a block of lanes: each returns obs_raw + delta with |delta_i| <= radius_i where attacked ----
# radius is eps per dimension (raw space) or eps * sqrt(Var[s]) (normalized space). obs_raw (B, obs_dim); the
# LSTM state is read, never advanced. Every lane is computed, attacked or not, so the matmuls always have the
# block's shape; a lane's random draws come from its own episode's generator, only where it is attacked.


def _features(agent, obs_raw, state, start):
    return agent.step_lstm(agent.normalize(obs_raw), state, start)[0]


def _cell_features_fn(agent, state, start):
    """Phi_t of step_lstm as a function of the observation alone, written out as the LSTM cell's equations on the
    agent's own nn.LSTM weights, for the inner steps of the gradient attacks: the state's part of the gates
    (W_hh h + b_hh, the largest matmul) is the same for every iterate and computed once, and the one-step backward
    is a few matmuls, several times cheaper than nn.LSTM's. None for an agent without a one-layer nn.LSTM
    (feed-forward, SB3)."""
    lstm = getattr(agent, "lstm", None)
    if not isinstance(lstm, torch.nn.LSTM) or lstm.num_layers != 1 or lstm.proj_size or lstm.bidirectional or \
            not lstm.bias or lstm.batch_first:
        return None
    keep = (1.0 - start).view(-1, 1)
    h, c = state[0][0] * keep, state[1][0] * keep
    with torch.no_grad():
        from_state = torch.nn.functional.linear(h, lstm.weight_hh_l0, lstm.bias_hh_l0)

    def features_of(obs_raw):
        gates = torch.nn.functional.linear(agent.normalize(obs_raw), lstm.weight_ih_l0, lstm.bias_ih_l0) + from_state
        i, f, g, o = gates.chunk(4, dim=1)  # PyTorch's gate order
        return torch.sigmoid(o) * torch.tanh(torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g))

    return features_of


def _inner_step_features(agent, obs_raw, state, start, clean_features):
    """The features function (of the observation) of a gradient attack: the cell equations where they give what the
    agent's own step_lstm gives on this very step (checked on the clean observation, so an edited Agent is never
    attacked through equations it no longer has), else step_lstm itself."""
    cell = _cell_features_fn(agent, state, start)
    if cell is not None:
        with torch.no_grad():
            features = cell(obs_raw)
        if features.shape == clean_features.shape and torch.allclose(features, clean_features, atol=1e-5):
            return cell
    return lambda x: _features(agent, x, state, start)


def _grad(objective, obs):
    return torch.autograd.grad(objective.sum(), obs)[0]


def _draw(draw, shape, attacked, generators):
    """(B, obs_dim): lane l's draw(shape (1, obs_dim), its generator) where attacked, 0 elsewhere."""
    rows = [draw((1, shape[1]), generator=generators[lane]) if attacked[lane] else torch.zeros(1, shape[1])
            for lane in range(shape[0])]
    return torch.cat(rows)


def _uniform(shape, attacked, generators):
    """(B, obs_dim): U(-1, 1) per coordinate from each attacked lane's own generator, 0 elsewhere."""
    return _draw(lambda size, generator: torch.rand(size, generator=generator) * 2 - 1, shape, attacked, generators)


def _detector_excess(agent, x, prev_features, has_prev, threshold):
    """max(0, logit - threshold) of each lane's detector on x, 0 at an episode's first step (no Phi_{t-1})."""
    logit = agent.detect(prev_features, agent.normalize(x))[2]
    return torch.relu(logit - threshold) * has_prev


def iterative_attack(kind, agent, obs_raw, state, start, radius, attacked, generators, *, steps=10, step_scale=2.5,
                     restarts=1, prev_features=None, has_prev=None, threshold=0.0, kappa=1.0):
    """Signed-gradient ascent in the eps box, projected after every step, on an objective per lane:
    pgd (Madry et al. 2018): -V, steps of step_scale * eps / steps, the first restart from s itself and any further
    ones from a uniform start, the best iterate of all kept; critic (the robust-RL suite's, as published): -V,
    `steps` steps of eps / steps from a U(+-eps/10) start, the last iterate; mad (SA-PPO's): KL(pi(s) || pi(s_hat))
    from s +- (eps/10) sign(noise), best iterate; adaptive and adaptive-mad: pgd's and mad's objective minus
    kappa * max(0, logit - threshold), keeping the best iterate the detector does not flag (the best by the
    penalized objective where none is quiet)."""
    mad, detector_aware = kind in ("mad", "adaptive-mad"), kind in ("adaptive", "adaptive-mad")
    with torch.no_grad():
        clean_features = _features(agent, obs_raw, state, start)
        clean_dist = agent.action_dist(clean_features)
        features_of = _inner_step_features(agent, obs_raw, state, start, clean_features)
    watch = detector_aware and prev_features is not None and hasattr(agent, "detect")
    if watch:
        has_prev = torch.ones(obs_raw.shape[0]) if has_prev is None else has_prev

    def objective(x):  # (B,): what the attack raises; and, for the detector-aware ones, whether x goes unflagged
        features = features_of(x)
        if mad:
            gain = torch.distributions.kl_divergence(clean_dist, agent.action_dist(features)).sum(-1)
        else:
            gain = -agent.get_value(features)
        if not watch:
            return gain, None
        excess = _detector_excess(agent, x, prev_features, has_prev, threshold)
        return gain - kappa * excess, gain.detach().where(excess.detach() == 0, -math.inf)

    step = radius / steps if kind == "critic" else step_scale * radius / steps
    best = torch.zeros_like(obs_raw)
    best_score = torch.full((obs_raw.shape[0],), -math.inf)
    best_quiet, best_quiet_score = torch.zeros_like(obs_raw), torch.full((obs_raw.shape[0],), -math.inf)
    for restart in range(1 if kind == "critic" else restarts):
        if kind == "critic":
            delta = _uniform(obs_raw.shape, attacked, generators) * radius / 10
        elif mad:
            delta = (radius / 10) * torch.sign(_uniform(obs_raw.shape, attacked, generators))
        elif restart == 0:
            delta = torch.zeros_like(obs_raw)
        else:
            delta = _uniform(obs_raw.shape, attacked, generators) * radius
        for i in range(steps + 1):  # the objective of iterate i; its gradient gives iterate i + 1
            with torch.enable_grad():
                x = (obs_raw + delta).requires_grad_(True)
                score, quiet_score = objective(x)
                grad = _grad(score, x) if i < steps else None
            with torch.no_grad():
                better = score.detach() > best_score
                best, best_score = torch.where(better[:, None], delta, best), torch.where(better, score.detach(),
                                                                                          best_score)
                if quiet_score is not None:
                    better = quiet_score > best_quiet_score
                    best_quiet = torch.where(better[:, None], delta, best_quiet)
                    best_quiet_score = torch.where(better, quiet_score, best_quiet_score)
                if grad is not None:
                    delta = torch.max(torch.min(delta + step * grad.sign(), radius), -radius)  # project back
    if kind == "critic":
        return delta
    if watch:
        return torch.where((best_quiet_score > -math.inf)[:, None], best_quiet, best)
    return best


def attack_observation(kind, agent, obs_raw, state, start, radius, attacked=None, generators=None, *, steps=10,
                       step_scale=2.5, restarts=1, noise_std=None, prev_features=None, has_prev=None, threshold=0.0,
                       kappa=1.0, adversary=None):
    """Alg. 1 l.7-8 (fgsm) and eval's other attacks on a block obs_raw (B, obs_dim), perturbed where attacked (B,)
    bool (default: every lane). generators: one torch.Generator per lane. noise_std is in raw units (per dimension).
    The detector-aware attacks need prev_features (Phi_{t-1}, (B, d_h)), has_prev (B,) (0 at an episode's first
    step) and the logit threshold they must stay under."""
    lanes = obs_raw.shape[0]
    attacked = torch.ones(lanes, dtype=torch.bool) if attacked is None else torch.as_tensor(attacked, dtype=torch.bool)
    if kind == "none" or not attacked.any():
        return obs_raw
    generators = generators or [torch.Generator().manual_seed(lane) for lane in range(lanes)]
    if kind == "random":
        delta = _uniform(obs_raw.shape, attacked, generators) * radius
    elif kind == "gaussian":
        noise = _draw(torch.randn, obs_raw.shape, attacked, generators) * noise_std
        delta = torch.max(torch.min(noise, radius), -radius)
    elif kind == "fgsm":  # Alg. 1 l.7-8
        with torch.no_grad():
            features_of = _inner_step_features(agent, obs_raw, state, start, _features(agent, obs_raw, state, start))
        with torch.enable_grad():
            x = obs_raw.clone().requires_grad_(True)
            delta = radius * _grad(-agent.get_value(features_of(x)), x).sign()
    elif kind == "adversary":  # adversary.py's learned attacks; the random starts from each lane's generator
        delta = adversary.delta(agent, obs_raw, state, start, radius, _uniform(obs_raw.shape, attacked, generators),
                                steps)
    elif kind in ITERATIVE:
        delta = iterative_attack(kind, agent, obs_raw, state, start, radius, attacked, generators, steps=steps,
                                 step_scale=step_scale, restarts=restarts, prev_features=prev_features,
                                 has_prev=has_prev, threshold=threshold, kappa=kappa)
    else:
        raise ValueError(f"unknown attack {kind!r}")
    return torch.where(attacked[:, None], obs_raw + delta, obs_raw)


# ---- learned attacks: the inference of adversary.py's checkpoints ----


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
    if not isinstance(checkpoint, dict) or checkpoint.get("algo") != ADVERSARY_ALGO or \
            checkpoint.get("kind") not in KINDS:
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
