import torch

from trident_ppo_lstm import Agent, fgsm_attack, rollout_step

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
    every_env = torch.ones(NUM_ENVS, dtype=torch.bool)
    fgsm_attack(agent, torch.randn(NUM_ENVS, OBS_DIM), state, torch.zeros(NUM_ENVS), EPS, every_env)
    assert torch.equal(state[0], before[0]) and torch.equal(state[1], before[1])
    assert all(p.grad is None for p in agent.parameters())  # no weight gradients left behind either


def test_batched_fgsm_equals_per_env_fgsm():
    agent = make_agent()
    obs, state = torch.randn(NUM_ENVS, OBS_DIM), random_state(NUM_ENVS)
    start = torch.tensor([0, 1, 0, 0, 1, 0, 0, 0], dtype=torch.float32)
    mask = torch.tensor([True, True, False, True, True, False, True, True])
    batched = fgsm_attack(agent, obs, state, start, EPS, mask)
    for e in range(NUM_ENVS):
        env_state = (state[0][:, e : e + 1], state[1][:, e : e + 1])
        single = fgsm_attack(agent, obs[e : e + 1], env_state, start[e : e + 1], EPS, mask[e : e + 1])
        torch.testing.assert_close(batched[e : e + 1], single)


def test_rollout_step_labels_attacked_only_where_a_perturbation_reached_the_agent():
    agent = make_agent()
    obs, state, start = torch.randn(NUM_ENVS, OBS_DIM), random_state(NUM_ENVS), torch.zeros(NUM_ENVS)
    mask = torch.tensor([True, False, True, True, False, False, True, False])
    obs_norm, clean_norm, *_, labels = rollout_step(agent, obs, state, start, mask, EPS, "raw")
    assert torch.equal(labels, mask) and torch.equal(labels, (obs_norm != clean_norm).any(1))
    assert not rollout_step(agent, obs, state, start, mask, 0.0, "raw")[-1].any()  # eps 0: nothing applied, y = 0
    agent.obs_count.fill_(1e9)  # statistics that this batch barely moves
    # every dimension past the clip: no gradient, no perturbation
    far = agent.obs_mean + 1e3 * torch.sqrt(agent.obs_var)
    *_, labels = rollout_step(agent, far.expand(NUM_ENVS, OBS_DIM), state, start, mask, EPS, "raw")
    assert not labels.any()


def test_rollout_step_is_fgsm_then_the_lstm_step_and_a_draw_of_the_policy():
    agent = make_agent()
    obs, state = torch.randn(NUM_ENVS, OBS_DIM) * 3, random_state(NUM_ENVS)
    start, mask = torch.tensor([0, 1, 0, 0, 0, 1, 0, 0], dtype=torch.float32), torch.ones(NUM_ENVS, dtype=torch.bool)
    reference = make_agent()
    reference.load_state_dict(agent.state_dict())
    torch.manual_seed(5)
    obs_norm, clean_norm, features, (h, c), action, _ = rollout_step(agent, obs, state, start, mask, EPS, "raw")
    reference.update_obs_rms(obs)  # the statistics take the clean observation first
    attacked = fgsm_attack(reference, obs, state, start, EPS, mask)
    with torch.no_grad():
        expected_features, (expected_h, _) = reference.step_lstm(reference.normalize(attacked), state, start)
        torch.manual_seed(5)
        expected_action = reference.action_dist(expected_features).sample()
    torch.testing.assert_close(obs_norm, reference.normalize(attacked))
    torch.testing.assert_close(clean_norm, reference.normalize(obs))
    torch.testing.assert_close(features, expected_features)
    torch.testing.assert_close(h[0], expected_h[0])
    torch.testing.assert_close(action, expected_action)
