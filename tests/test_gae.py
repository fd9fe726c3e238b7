import torch

from trident_ppo_lstm import compute_gae

GAMMA, LAM = 0.99, 0.95


def reference_gae(episodes, gamma, lam):
    """Plain Python GAE, one episode at a time. Each episode: (rewards, values, bootstrap value), where
    the bootstrap is V(last obs) for a truncated or unfinished episode and 0 for a terminated one."""
    advantages = []
    for rewards, values, bootstrap in episodes:
        adv, next_adv = [0.0] * len(rewards), 0.0
        for t in reversed(range(len(rewards))):
            next_value = bootstrap if t == len(rewards) - 1 else values[t + 1]
            delta = rewards[t] + gamma * next_value - values[t]
            next_adv = adv[t] = delta + gamma * lam * next_adv
        advantages += adv
    return advantages


def test_gae_matches_python_loop_with_truncated_and_terminated_episodes():
    torch.manual_seed(1)
    num_steps = 12
    rewards, values = torch.randn(num_steps, 2), torch.randn(num_steps, 2)
    next_value = torch.randn(2)
    # env 0: an episode truncated after step 4 (V(final_obs) = 0.7), then one still running at the end
    # env 1: an episode terminated after step 7, then one still running
    v_final = 0.7
    starts = torch.zeros(num_steps, 2)
    starts[5, 0] = 1
    starts[8, 1] = 1
    rewards_with_bootstrap = rewards.clone()
    rewards_with_bootstrap[4, 0] += GAMMA * v_final  # what the rollout does on truncation
    adv, ret = compute_gae(rewards_with_bootstrap, values, starts, next_value, torch.zeros(2), GAMMA, LAM)

    r0, v0, r1, v1 = rewards[:, 0].tolist(), values[:, 0].tolist(), rewards[:, 1].tolist(), values[:, 1].tolist()
    expected0 = reference_gae([(r0[:5], v0[:5], v_final), (r0[5:], v0[5:], next_value[0].item())], GAMMA, LAM)
    expected1 = reference_gae([(r1[:8], v1[:8], 0.0), (r1[8:], v1[8:], next_value[1].item())], GAMMA, LAM)
    torch.testing.assert_close(adv[:, 0], torch.tensor(expected0))
    torch.testing.assert_close(adv[:, 1], torch.tensor(expected1))
    torch.testing.assert_close(ret, adv + values)


def test_gae_does_not_bootstrap_across_an_episode_that_starts_at_the_next_rollout():
    rewards, values = torch.ones(3, 1), torch.zeros(3, 1)
    adv, _ = compute_gae(rewards, values, torch.zeros(3, 1), torch.tensor([100.0]), torch.tensor([1.0]), GAMMA, LAM)
    torch.testing.assert_close(adv[-1], torch.tensor([1.0]))  # next obs begins a new episode: no 100 leaks in
