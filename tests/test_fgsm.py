import pytest
import torch

from trident_ppo_lstm import Agent, attack_and_step, fgsm_attack

OBS_DIM, ACT_DIM, NUM_ENVS, EPS = 17, 6, 8, 0.15


def make_agent():
    agent = Agent(OBS_DIM, ACT_DIM, hidden=32)
    agent.update_obs_rms(torch.randn(500, OBS_DIM) * 3 + 1)  # non-trivial normalization statistics
    return agent


def random_state(batch, hidden=32):
    return torch.randn(1, batch, hidden), torch.randn(1, batch, hidden)


def test_fgsm_perturbation_is_eps_on_attacked_envs_and_zero_elsewhere():
    agent = make_agent()
    obs = torch.randn(NUM_ENVS, OBS_DIM)
    mask = torch.tensor([True, False, True, True, False, False, True, False])
    attacked = fgsm_attack(agent, obs, random_state(NUM_ENVS), torch.zeros(NUM_ENVS), EPS, mask)
    delta = (attacked - obs).abs().amax(dim=1)
    torch.testing.assert_close(delta[mask], torch.full((int(mask.sum()),), EPS))
    assert torch.all(delta[~mask] == 0)
    assert torch.all((attacked - obs).abs() <= EPS + 1e-6)


def test_fgsm_in_normalized_space_is_eps_after_normalization():
    agent = make_agent()
    obs = torch.randn(NUM_ENVS, OBS_DIM)
    mask = torch.ones(NUM_ENVS, dtype=torch.bool)
    attacked = fgsm_attack(agent, obs, agent.zero_state(NUM_ENVS), torch.ones(NUM_ENVS), EPS, mask, "normalized")
    delta_norm = (agent.normalize(attacked) - agent.normalize(obs)).abs().amax(dim=1)
    torch.testing.assert_close(delta_norm, torch.full((NUM_ENVS,), EPS))


def test_fgsm_lowers_the_value_of_a_random_agent():
    agent = make_agent()
    obs, state, start = torch.randn(NUM_ENVS, OBS_DIM), random_state(NUM_ENVS), torch.zeros(NUM_ENVS)
    mask = torch.ones(NUM_ENVS, dtype=torch.bool)
    attacked = fgsm_attack(agent, obs, state, start, EPS, mask)
    with torch.no_grad():
        v_clean = agent.get_value(agent.step_lstm(agent.normalize(obs), state, start)[0])
        v_attacked = agent.get_value(agent.step_lstm(agent.normalize(attacked), state, start)[0])
    assert torch.all(v_attacked < v_clean)


def test_fgsm_does_not_advance_the_lstm_state():
    agent = make_agent()
    state = random_state(NUM_ENVS)
    before = (state[0].clone(), state[1].clone())
    fgsm_attack(agent, torch.randn(NUM_ENVS, OBS_DIM), state, torch.zeros(NUM_ENVS), EPS, torch.ones(NUM_ENVS, dtype=torch.bool))
    assert torch.equal(state[0], before[0]) and torch.equal(state[1], before[1])
    assert all(p.grad is None for p in agent.parameters())  # no weight gradients left behind either


def test_batched_fgsm_equals_per_env_fgsm():
    agent = make_agent()
    obs, state = torch.randn(NUM_ENVS, OBS_DIM), random_state(NUM_ENVS)
    start = torch.tensor([0, 1, 0, 0, 1, 0, 0, 0], dtype=torch.float32)
    mask = torch.tensor([True, True, False, True, True, False, True, True])
    batched = fgsm_attack(agent, obs, state, start, EPS, mask)
    for e in range(NUM_ENVS):
        single = fgsm_attack(agent, obs[e : e + 1], (state[0][:, e : e + 1], state[1][:, e : e + 1]), start[e : e + 1], EPS, mask[e : e + 1])
        torch.testing.assert_close(batched[e : e + 1], single)


@pytest.mark.parametrize("attack_space", ["raw", "normalized"])
def test_fast_rollout_step_equals_fgsm_then_lstm_step(attack_space):
    """attack_and_step (gradient written out) == fgsm_attack (autograd) + normalize + step_lstm."""
    agent = make_agent()
    obs = torch.randn(NUM_ENVS, OBS_DIM) * 3
    obs[0, 0] = 1e3  # a dimension beyond the normalization clip: no gradient flows there
    state = random_state(NUM_ENVS)
    start = torch.tensor([0, 1, 0, 0, 0, 1, 0, 0], dtype=torch.float32)
    mask = torch.tensor([True, True, False, True, False, False, True, True])
    attacked = fgsm_attack(agent, obs, state, start, EPS, mask, attack_space)
    with torch.no_grad():
        features, (h, c) = agent.step_lstm(agent.normalize(attacked), state, start)
    seen, obs_norm, clean_norm, fast_features, (fast_h, fast_c) = attack_and_step(agent, obs, state, start, EPS, mask, attack_space)
    torch.testing.assert_close(seen, attacked)
    assert torch.all((seen - obs)[0, 0] == 0)
    torch.testing.assert_close(obs_norm, agent.normalize(attacked))
    torch.testing.assert_close(clean_norm, agent.normalize(obs))
    for fast, ref in ((fast_features, features), (fast_h, h), (fast_c, c)):
        torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-6)
    unattacked = attack_and_step(agent, obs, state, start, EPS, torch.zeros(NUM_ENVS, dtype=torch.bool))
    assert torch.equal(unattacked[0], obs)
