import shutil

import pytest
import torch

from trident_ppo_lstm import Agent, RolloutKernel, attack_and_step, load_rollout_kernel

OBS_DIM, ACT_DIM, NUM_ENVS, EPS = 17, 6, 8, 0.15

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="the C rollout kernel needs gcc")


def make_agent(hidden):
    agent = Agent(OBS_DIM, ACT_DIM, hidden=hidden)
    agent.update_obs_rms(torch.randn(500, OBS_DIM) * 3 + 1)
    with torch.no_grad():  # weights away from their initial values (zero biases, orthogonal matrices)
        for p in agent.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return agent


@pytest.mark.parametrize("attack_space", ["raw", "normalized"])
@pytest.mark.parametrize("hidden", [32, 256])
def test_c_rollout_kernel_equals_the_pytorch_step_and_actor_mean(attack_space, hidden):
    agent = make_agent(hidden)
    kernel = RolloutKernel(load_rollout_kernel(), agent, NUM_ENVS, EPS, attack_space)
    kernel.prepare()
    obs = torch.randn(NUM_ENVS, OBS_DIM) * 3
    obs[0, 0] = 1e3  # beyond the normalization clip: no gradient flows there, so no perturbation
    state = (torch.randn(1, NUM_ENVS, hidden), torch.randn(1, NUM_ENVS, hidden))
    start = torch.tensor([0, 1, 0, 0, 0, 1, 0, 0], dtype=torch.float32)
    for mask in (torch.tensor([True, True, False, True, False, False, True, True]), torch.zeros(NUM_ENVS, dtype=torch.bool)):
        seen, obs_norm, clean_norm, features, (h, c) = attack_and_step(agent, obs, state, start, EPS, mask, attack_space)
        with torch.no_grad():
            mean = agent.actor_mean(features)
        c_seen, c_norm, c_clean, c_features, (c_h, c_c), c_mean = kernel.step(obs, state, start, mask)
        torch.testing.assert_close(c_seen, seen)  # the same sign of dV/ds in every attacked dimension
        assert torch.all(c_seen[~mask] == obs[~mask]) and c_seen[0, 0] == obs[0, 0]
        for fast, ref in ((c_norm, obs_norm), (c_clean, clean_norm), (c_features, features), (c_h, h), (c_c, c), (c_mean, mean)):
            torch.testing.assert_close(fast, ref, rtol=1e-4, atol=1e-5)


def test_c_rollout_kernel_reads_the_running_statistics_and_weights_it_was_prepared_with():
    agent = make_agent(32)
    kernel = RolloutKernel(load_rollout_kernel(), agent, NUM_ENVS, EPS, "raw")
    kernel.prepare()
    obs, state, start = torch.randn(NUM_ENVS, OBS_DIM), (torch.zeros(1, NUM_ENVS, 32), torch.zeros(1, NUM_ENVS, 32)), torch.ones(NUM_ENVS)
    mask = torch.ones(NUM_ENVS, dtype=torch.bool)
    agent.update_obs_rms(torch.randn(64, OBS_DIM) * 5 - 2)  # statistics move every step: read in place, not copied
    _, obs_norm, *_ = attack_and_step(agent, obs, state, start, EPS, mask)
    torch.testing.assert_close(kernel.step(obs, state, start, mask)[1], obs_norm)
    with torch.no_grad():
        agent.actor_mean[2].bias.add_(1.0)  # an update changes the weights: the kernel sees it after prepare()
    kernel.prepare()
    with torch.no_grad():
        expected = agent.actor_mean(attack_and_step(agent, obs, state, start, EPS, mask)[3])
    torch.testing.assert_close(kernel.step(obs, state, start, mask)[5], expected, rtol=1e-4, atol=1e-5)
