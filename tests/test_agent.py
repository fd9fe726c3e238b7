import math

import numpy as np
import pytest
import torch

from plumbing import save_checkpoint
from trident_ppo_lstm import ALGO, Agent, Args, evaluate_sequences, focal_loss, load_agent

OBS_DIM, ACT_DIM, HIDDEN, T, B = 17, 6, 32, 16, 6


def sequences_with_boundaries():
    obs = torch.randn(T, B, OBS_DIM)
    starts = torch.zeros(T, B)
    starts[0] = 1
    starts[5, 1] = 1  # sequence 1: a new episode begins at step 5
    starts[3, 4] = starts[11, 4] = 1  # sequence 4: two boundaries
    return obs, starts


def test_focal_loss_matches_its_formula():
    logits = torch.tensor([2.0, -1.0, 0.3, -3.0])
    labels = torch.tensor([1.0, 1.0, 0.0, 0.0])
    alpha, gamma = 0.25, 2.0
    expected = []
    for z, y in zip(logits.tolist(), labels.tolist()):
        p = 1 / (1 + math.exp(-z))
        p_t = p if y == 1 else 1 - p
        alpha_t = alpha if y == 1 else 1 - alpha
        expected.append(-alpha_t * (1 - p_t) ** gamma * math.log(p_t))
    torch.testing.assert_close(focal_loss(logits, labels, alpha, gamma), torch.tensor(expected))


def test_focal_loss_with_gamma_zero_and_alpha_half_is_half_bce():
    logits, labels = torch.randn(50), (torch.rand(50) > 0.5).float()
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, labels, reduction="none")
    torch.testing.assert_close(focal_loss(logits, labels, 0.5, 0.0), 0.5 * bce)


def test_rollout_step_resets_the_lstm_state_at_an_episode_start():
    agent = Agent(OBS_DIM, ACT_DIM, HIDDEN)
    x = torch.randn(3, OBS_DIM)
    stale = (torch.randn(1, 3, HIDDEN), torch.randn(1, 3, HIDDEN))
    phi_reset, _ = agent.step_lstm(x, stale, torch.tensor([1.0, 0.0, 1.0]))
    phi_fresh, _ = agent.step_lstm(x, agent.zero_state(3), torch.zeros(3))
    phi_stale, _ = agent.step_lstm(x, stale, torch.zeros(3))
    torch.testing.assert_close(phi_reset[[0, 2]], phi_fresh[[0, 2]])
    torch.testing.assert_close(phi_reset[1], phi_stale[1])
    assert not torch.allclose(phi_reset[1], phi_fresh[1])


def test_tbptt_unroll_resets_the_state_inside_a_sequence():
    agent = Agent(OBS_DIM, ACT_DIM, HIDDEN)
    obs, starts = sequences_with_boundaries()
    with torch.no_grad():
        for init in (agent.zero_state(B), stored_state()):
            features = agent.unroll(obs, starts, init)
            after_boundary = agent.lstm(obs[5:, 1:2])[0]  # episode that starts at step 5, from a zero state
            torch.testing.assert_close(features[5:, 1:2], after_boundary)
            # starts[0] = 1: the stored state is dropped
            torch.testing.assert_close(features[:, 0:1], agent.lstm(obs[:, 0:1])[0])


def stored_state():
    return torch.randn(1, B, HIDDEN), torch.randn(1, B, HIDDEN)


@pytest.mark.parametrize("init", ["stored", "zero"])
def test_ratio_is_one_at_the_first_minibatch(init):
    """log pi_old comes from the rollout (one step_lstm per step, the state carried through, as the acting policy
    ran); the update's comes from the TBPTT unroll of minibatches of whole sequences. With the stored state the
    ratio is 1; with a zero state (Alg. 1 l.19 as written) it is 1 only on sequences that open an episode."""
    agent = Agent(OBS_DIM, ACT_DIM, HIDDEN)
    obs = torch.randn(3 * T, 2, OBS_DIM)  # 2 envs, 3 sequences each
    starts = torch.zeros(3 * T, 2)
    starts[0] = 1
    starts[T, 1] = 1  # env 1's second sequence opens an episode
    starts[2 * T + 5, 0] = 1  # env 0: a boundary inside its third sequence
    state, features, chunk_states = agent.zero_state(2), [], []
    with torch.no_grad():
        for t in range(3 * T):
            if t % T == 0:
                chunk_states.append(state)
            phi, state = agent.step_lstm(obs[t], state, starts[t])
            features.append(phi)
        dist = agent.action_dist(torch.stack(features))
        actions = dist.sample()
        old_logprob = dist.log_prob(actions).sum(-1)  # (3T, 2)
    seq = lambda x: x.reshape(3, T, 2, *x.shape[2:]).transpose(0, 1).reshape(T, 6, *x.shape[2:])  # noqa: E731
    b_init = (torch.cat([s[0] for s in chunk_states], 1), torch.cat([s[1] for s in chunk_states], 1))
    if init == "zero":
        b_init = agent.zero_state(6)
    for mb in (np.array([4, 0, 2]), np.array([1, 3, 5])):
        mb_init = (b_init[0][:, mb], b_init[1][:, mb])
        _, new_logprob, _, _ = evaluate_sequences(agent, Agent.unroll, seq(obs)[:, mb], seq(starts)[:, mb],
                                                  seq(actions)[:, mb], mb_init)
        ratio = (new_logprob - seq(old_logprob)[:, mb]).exp()
        for column, sequence in enumerate(mb):
            opens_episode = bool(seq(starts)[0, sequence])
            if init == "stored" or opens_episode:
                torch.testing.assert_close(ratio[:, column], torch.ones(T), rtol=0, atol=1e-5)
            else:
                assert (ratio[:, column] - 1).abs().max() > 1e-3, sequence


def test_checkpoint_round_trip_gives_the_same_actions(tmp_path):
    agent = Agent(OBS_DIM, ACT_DIM, HIDDEN)
    agent.update_obs_rms(torch.randn(100, OBS_DIM) * 2 + 3)
    path = tmp_path / "trident.pt"
    save_checkpoint(str(path), ALGO, agent, Args(hidden=HIDDEN), global_step=123, iteration=4)
    assert not (tmp_path / "trident.pt.tmp").exists()
    raw = torch.load(path, weights_only=True)  # plain data, no code
    assert raw["algo"] == "trident_ppo_lstm" and raw["global_step"] == 123 and raw["env_id"] == "HalfCheetah-v5"
    assert {"torch", "gymnasium", "mujoco", "numpy"} <= set(raw["versions"])
    rebuilt, _ = load_agent(str(path))
    obs_raw = torch.randn(T, 4, OBS_DIM) * 2 + 3
    starts = torch.zeros(T, 4)
    with torch.no_grad():
        for net in (agent, rebuilt):
            net.eval()
        f1, f2 = (net.unroll(net.normalize(obs_raw), starts, net.zero_state(4)) for net in (agent, rebuilt))
        a1, a2 = agent.action_dist(f1).mean, rebuilt.action_dist(f2).mean
        logit1 = agent.detect(f1[:-1], agent.normalize(obs_raw)[1:])[2]
        logit2 = rebuilt.detect(f2[:-1], rebuilt.normalize(obs_raw)[1:])[2]
    assert torch.equal(a1, a2) and torch.equal(logit1, logit2)


def test_stored_state_unroll_reproduces_the_rollout_features():
    """--tbptt-init stored: each sequence restarts from the rollout's state, so the update sees the
    features the acting policy saw (a zero state mid-episode does not)."""
    agent = Agent(OBS_DIM, ACT_DIM, HIDDEN)
    obs = torch.randn(2 * T, 3, OBS_DIM)
    starts = torch.zeros(2 * T, 3)
    starts[0] = 1
    starts[T + 4, 0] = 1  # env 0: an episode boundary inside the second sequence
    state, rollout, stored = agent.zero_state(3), [], []
    with torch.no_grad():
        for t in range(2 * T):
            if t % T == 0:
                stored.append(state)
            phi, state = agent.step_lstm(obs[t], state, starts[t])
            rollout.append(phi)
        rollout = torch.stack(rollout)
        for k in range(2):
            chunk = slice(k * T, (k + 1) * T)
            unrolled = agent.unroll(obs[chunk], starts[chunk], stored[k])
            torch.testing.assert_close(unrolled, rollout[chunk], rtol=1e-5, atol=1e-6)
        zero_start = agent.unroll(obs[T:], starts[T:], agent.zero_state(3))
    assert not torch.allclose(zero_start[:, 1:], rollout[T:, 1:], atol=1e-3)


def test_running_normalization_tracks_the_mean_and_variance_of_every_observation_seen():
    agent = Agent(OBS_DIM, ACT_DIM, HIDDEN)
    data = torch.randn(40, 8, OBS_DIM, dtype=torch.float64) * torch.linspace(0.5, 4, OBS_DIM, dtype=torch.float64) + 2
    for batch in data.float():  # one rollout step of 8 envs at a time, as in training
        agent.update_obs_rms(batch)
    flat = data.reshape(-1, OBS_DIM)
    assert agent.obs_count.item() == pytest.approx(320, abs=1e-3)
    torch.testing.assert_close(agent.obs_mean.double(), flat.mean(0), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(agent.obs_var.double(), flat.var(0, correction=0), rtol=1e-4, atol=1e-4)


def test_checkpoint_keeps_the_normalization_clip(tmp_path):
    agent = Agent(OBS_DIM, ACT_DIM, HIDDEN, clip_obs=5.0)
    save_checkpoint(str(tmp_path / "a.pt"), ALGO, agent, Args(hidden=HIDDEN), global_step=1, iteration=1)
    rebuilt, checkpoint = load_agent(str(tmp_path / "a.pt"))
    assert checkpoint["clip_obs"] == 5.0 and rebuilt.clip_obs == 5.0
    far = torch.full((1, OBS_DIM), 1e3)
    assert torch.all(rebuilt.normalize(far) == 5.0)


def test_the_detection_loss_sets_the_previous_steps_features_against_this_steps_observation():
    """l.22: s_hat_t = g_phi(Phi_{t-1}); written out step by step, the loss the update takes is this one (and it
    would not be, were Phi_t fed instead of Phi_{t-1})."""
    from trident_ppo_lstm import detection_loss

    torch.manual_seed(4)
    agent, args = Agent(OBS_DIM, ACT_DIM, HIDDEN), Args()
    features = torch.randn(T, B, HIDDEN, requires_grad=True)
    seen, clean = torch.randn(T, B, OBS_DIM), torch.randn(T, B, OBS_DIM)
    labels, has_prev = (torch.rand(T, B) < 0.3).float(), (torch.rand(T, B) < 0.9).float()
    loss, focal, pred = detection_loss(agent, features, seen, clean, labels, has_prev, args)
    focal_sum = pred_sum = count = 0.0
    for t in range(1, T):
        for b in range(B):
            if has_prev[t, b]:
                s_hat = agent.predictor(features[t - 1, b])
                logit = agent.residual_analyzer(seen[t, b] - s_hat)[0]
                focal_sum += focal_loss(logit, labels[t, b], args.focal_alpha, args.focal_gamma)
                pred_sum += ((s_hat - clean[t, b]) ** 2).mean()
                count += 1
    torch.testing.assert_close(focal, focal_sum / count)
    torch.testing.assert_close(pred, pred_sum / count)
    torch.testing.assert_close(loss, focal + args.pred_coef * pred)
    loss.backward()
    assert features.grad is None or not features.grad.any()  # detach(Phi): the detector never pulls the backbone


def test_a_truncated_episode_is_bootstrapped_under_its_own_lstm_state():
    from trident_ppo_lstm import truncation_bootstrap

    agent = Agent(OBS_DIM, ACT_DIM, HIDDEN)
    state = (torch.randn(1, 4, HIDDEN), torch.randn(1, 4, HIDDEN))
    final_obs = torch.randn(2, OBS_DIM)
    idx = np.array([3, 1])
    bonus = truncation_bootstrap(agent, final_obs, state, idx, 0.99)
    with torch.no_grad():
        for row, env in enumerate(idx):
            own = (state[0][:, env : env + 1], state[1][:, env : env + 1])
            features, _ = agent.step_lstm(agent.normalize(final_obs[row : row + 1]), own, torch.zeros(1))
            torch.testing.assert_close(bonus[row], 0.99 * agent.get_value(features)[0])
        fresh, _ = agent.step_lstm(agent.normalize(final_obs), agent.zero_state(2), torch.zeros(2))
    assert not torch.allclose(bonus, 0.99 * agent.get_value(fresh))  # a reset state would give other values


@pytest.mark.parametrize("name", ["trident_ppo_lstm", "trident_mixture", "ff_ablation"])
def test_the_detectors_gradients_do_not_scale_the_rl_step(name):
    """l.27's clip applies to the RL parameters and the detector's apart: a huge detector gradient (a large
    lambda_d) leaves the RL gradient as it was, and is itself clipped to max_grad_norm."""
    import importlib

    module = importlib.import_module(name)
    agent = module.Agent(OBS_DIM, ACT_DIM, HIDDEN)
    detector = list(agent.detector.parameters()) if name == "ff_ablation" else \
        [*agent.predictor.parameters(), *agent.residual_analyzer.parameters()]
    for p in agent.parameters():
        p.grad = torch.full_like(p, 1e-4)
    for p in detector:
        p.grad = torch.full_like(p, 10.0)
    rl_before = [p.grad.clone() for p in agent.parameters() if all(p is not q for q in detector)]
    rl_norm, detector_norm = module.clip_grad_norms(agent, 0.5)
    assert detector_norm > 0.5 > rl_norm
    rl_after = [p.grad for p in agent.parameters() if all(p is not q for q in detector)]
    assert all(torch.equal(a, b) for a, b in zip(rl_before, rl_after))
    torch.testing.assert_close(torch.cat([p.grad.flatten() for p in detector]).norm(), torch.tensor(0.5))
