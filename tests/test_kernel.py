import copy
import shutil

import pytest
import torch

from trident_ppo_lstm import Agent, LSTMSequence, RolloutKernel, attack_and_step, load_kernels

OBS_DIM, ACT_DIM, NUM_ENVS, EPS = 17, 6, 8, 0.15

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="the C rollout kernel needs gcc")


def make_agent(hidden):
    torch.manual_seed(0)
    agent = Agent(OBS_DIM, ACT_DIM, hidden=hidden)
    agent.update_obs_rms(torch.randn(500, OBS_DIM) * 3 + 1)
    with torch.no_grad():  # weights away from their initial values (zero biases, orthogonal matrices)
        for p in agent.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return agent


def prepared_kernel(agent, attack_space="raw"):
    kernel = RolloutKernel(load_kernels(), agent, NUM_ENVS, EPS, attack_space)
    kernel.prepare()
    return kernel


def reference_step(agent, obs, state, start, mask, attack_space, seed):
    """The PyTorch rollout step the kernel replaces: statistics, attack_and_step, actor mean, torch.normal."""
    agent.update_obs_rms(obs)
    seen, obs_norm, clean_norm, features, (h, c) = attack_and_step(agent, obs, state, start, EPS, mask, attack_space)  # h, c: (1, B, d_h)
    with torch.no_grad():
        mean = agent.actor_mean(features)
        torch.manual_seed(seed)
        action = torch.normal(mean, agent.actor_logstd.exp().expand_as(mean))
    return seen, obs_norm, clean_norm, features, h[0], c[0], mean, action


@pytest.mark.parametrize("attack_space", ["raw", "normalized"])
@pytest.mark.parametrize("hidden", [32, 256])
def test_c_rollout_kernel_equals_the_pytorch_step_actor_mean_and_draw(attack_space, hidden):
    obs = torch.randn(NUM_ENVS, OBS_DIM) * 3
    obs[0, 0] = 1e3  # beyond the normalization clip: no gradient flows there, so no perturbation
    state = (torch.randn(1, NUM_ENVS, hidden), torch.randn(1, NUM_ENVS, hidden))
    start = torch.tensor([0, 1, 0, 0, 0, 1, 0, 0], dtype=torch.float32)
    for mask in (torch.tensor([True, True, False, True, False, False, True, True]), torch.zeros(NUM_ENVS, dtype=torch.bool)):
        agent = make_agent(hidden)
        reference_agent = copy.deepcopy(agent)
        kernel = prepared_kernel(agent, attack_space)
        seen, *expected = reference_step(reference_agent, obs, state, start, mask, attack_space, seed=7)
        torch.manual_seed(7)
        c_seen, c_norm, c_clean, c_features, (c_h, c_c), c_mean, c_action = kernel.step(obs, state, start, mask, torch.randn(NUM_ENVS, ACT_DIM))
        torch.testing.assert_close(c_seen, seen)  # the same sign of dV/ds in every attacked dimension
        assert torch.all(c_seen[~mask] == obs[~mask]) and c_seen[0, 0] == obs[0, 0]
        for fast, ref in zip((c_norm, c_clean, c_features, c_h[0], c_c[0], c_mean, c_action), expected):
            torch.testing.assert_close(fast, ref, rtol=1e-4, atol=1e-5)
        for name in ("obs_mean", "obs_var", "obs_count"):  # the statistics merged in place, as update_obs_rms
            torch.testing.assert_close(getattr(agent, name), getattr(reference_agent, name), rtol=1e-5, atol=1e-6)


def test_c_rollout_kernel_writes_into_the_storage_it_is_given():
    agent = make_agent(32)
    kernel = prepared_kernel(agent)
    obs, state, start = torch.randn(NUM_ENVS, OBS_DIM), (torch.randn(1, NUM_ENVS, 32), torch.randn(1, NUM_ENVS, 32)), torch.zeros(NUM_ENVS)
    mask, noise = torch.ones(NUM_ENVS, dtype=torch.bool), torch.randn(NUM_ENVS, ACT_DIM)
    storage = [torch.zeros(4, NUM_ENVS, width) for width in (OBS_DIM, OBS_DIM, 32, ACT_DIM)]  # (num_steps, num_envs, ...)
    returned = kernel.step(obs, state, start, mask, noise, out=[x[2] for x in storage])
    for x, r in zip(storage, (returned[1], returned[2], returned[3], returned[6])):
        assert torch.equal(x[2], r) and x[2].abs().sum() > 0 and torch.all(x[[0, 1, 3]] == 0)  # that step only
    assert torch.equal(returned[3], returned[4][0][0])  # Phi_t is the new h
    with pytest.raises(ValueError, match="float32 contiguous"):
        kernel.step(obs, state, start, mask, noise, out=[x[:, 0] for x in storage])  # a strided slice: refused


def test_c_rollout_kernel_gives_the_same_result_on_any_number_of_threads():
    """The envs are split over torch's OpenMP threads, each thread its own block of rows (up to the last bit of
    libm's vectorized tanh against its scalar one on a block's leftover elements)."""
    obs, state = torch.randn(NUM_ENVS, OBS_DIM) * 3, (torch.randn(1, NUM_ENVS, 32), torch.randn(1, NUM_ENVS, 32))
    start, mask, noise = torch.zeros(NUM_ENVS), torch.tensor([True, False, True, True, False, False, True, False]), torch.randn(NUM_ENVS, ACT_DIM)
    threads, results = torch.get_num_threads(), []
    try:
        for n in (1, 2, 3):
            torch.set_num_threads(n)
            agent = make_agent(32)  # the same agent each time: make_agent draws from a fixed seed
            kernel = prepared_kernel(agent)
            out = kernel.step(obs, state, start, mask, noise)
            results.append([out[0], out[1], out[3], out[4][1], out[6], agent.obs_var.clone()])
    finally:
        torch.set_num_threads(threads)
    for other in results[1:]:
        assert torch.equal(other[0], results[0][0])  # the perturbation: the same sign of dV/ds everywhere
        for a, b in zip(other[1:], results[0][1:]):
            torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)


def test_randn_draw_is_the_draw_of_torch_normal():
    """The kernel turns torch.randn's noise into mean + std * noise: the same actions as torch.normal(mean, std)."""
    mean, std = torch.randn(NUM_ENVS, ACT_DIM), torch.rand(1, ACT_DIM).expand(NUM_ENVS, ACT_DIM) + 0.1
    torch.manual_seed(3)
    expected = torch.normal(mean, std)
    torch.manual_seed(3)
    torch.testing.assert_close(mean + std * torch.randn(NUM_ENVS, ACT_DIM), expected)


def test_c_rollout_kernel_reads_the_running_statistics_and_weights_it_was_prepared_with():
    agent = make_agent(32)
    kernel = prepared_kernel(agent)
    obs, state, start = torch.randn(NUM_ENVS, OBS_DIM), (torch.zeros(1, NUM_ENVS, 32), torch.zeros(1, NUM_ENVS, 32)), torch.ones(NUM_ENVS)
    mask, noise = torch.ones(NUM_ENVS, dtype=torch.bool), torch.zeros(NUM_ENVS, ACT_DIM)
    agent.update_obs_rms(torch.randn(64, OBS_DIM) * 5 - 2)  # the statistics also move outside the kernel: read in place
    reference_agent = copy.deepcopy(agent)
    torch.testing.assert_close(kernel.step(obs, state, start, mask, noise)[1], reference_step(reference_agent, obs, state, start, mask, "raw", 0)[1])
    with torch.no_grad():
        agent.actor_mean[2].bias.add_(1.0)  # an update changes the weights: the kernel sees it after prepare()
        reference_agent.actor_mean[2].bias.add_(1.0)
    kernel.prepare()
    expected = reference_step(reference_agent, obs, state, start, mask, "raw", 0)[6]
    torch.testing.assert_close(kernel.step(obs, state, start, mask, noise)[5], expected, rtol=1e-4, atol=1e-5)


def lstm_and_grads(run, lstm, x, h0, c0, weight):
    """Output of run(x, (h0, c0)) and the gradients of sum(output * weight) for the inputs and lstm's parameters."""
    for t in (x, h0, c0, *lstm.parameters()):
        t.grad = None
    out = run(x, (h0, c0))
    (out * weight).sum().backward()
    return [out.detach()] + [t.grad.clone() for t in (x, h0, c0, lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0)]


@pytest.mark.parametrize("T,B,D,H", [(32, 16, 17, 256), (32, 5, 17, 32), (7, 3, 4, 20)])  # 20: no 32-column panels
def test_lstm_sequence_equals_nn_lstm_output_and_every_gradient(T, B, D, H):
    torch.manual_seed(0)
    lstm = torch.nn.LSTM(D, H)
    x, h0, c0 = (torch.randn(*shape, requires_grad=True) for shape in ((T, B, D), (1, B, H), (1, B, H)))
    weight = torch.randn(T, B, H)  # a gradient that differs at every step and unit
    kernels = load_kernels()

    def c_lstm(x, state):
        return LSTMSequence.apply(kernels, x, state[0], state[1], lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0)

    expected = lstm_and_grads(lambda x, state: lstm(x, state)[0], lstm, x, h0, c0, weight)
    for got, ref in zip(lstm_and_grads(c_lstm, lstm, x, h0, c0, weight), expected):
        torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-5)


def test_lstm_sequence_gives_the_same_numbers_on_any_number_of_threads():
    """The rows are split over torch's OpenMP threads; each row's arithmetic is the same on every split."""
    torch.manual_seed(0)
    lstm, kernels = torch.nn.LSTM(OBS_DIM, 64), load_kernels()
    x, h0, c0 = (torch.randn(*shape, requires_grad=True) for shape in ((16, 13, OBS_DIM), (1, 13, 64), (1, 13, 64)))

    def c_lstm(x, state):
        return LSTMSequence.apply(kernels, x, state[0], state[1], lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0)

    threads = torch.get_num_threads()
    try:
        results = []
        for n in (1, 2, 3):
            torch.set_num_threads(n)
            results.append(lstm_and_grads(c_lstm, lstm, x, h0, c0, torch.ones(16, 13, 64))[:4])  # the kernel's outputs: h, dx, dh0, dc0
    finally:
        torch.set_num_threads(threads)
    for other in results[1:]:
        assert all(torch.equal(a, b) for a, b in zip(other, results[0]))


def test_unroll_through_the_c_lstm_equals_nn_lstm_with_episode_boundaries():
    """The update's unroll (fused, segments cut at episode starts) with agent.lstm_kernels set and without."""
    agent = make_agent(32)
    obs, starts = torch.randn(16, 6, OBS_DIM), torch.zeros(16, 6)
    starts[5, 1] = starts[0, 2] = starts[9, 2] = starts[15, 4] = 1
    init = (torch.randn(1, 6, 32), torch.randn(1, 6, 32))
    results = []
    for kernels in (None, load_kernels()):
        agent.lstm_kernels = kernels
        agent.zero_grad()
        features = agent.unroll(obs, starts, init)
        agent.get_value(features).pow(2).sum().backward()
        results.append([features.detach()] + [p.grad.clone() for p in agent.lstm.parameters()])
    for got, ref in zip(results[1], results[0]):
        torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-5)


def test_lstm_sequence_refuses_other_dtypes():
    lstm = torch.nn.LSTM(OBS_DIM, 32).double()
    x, h0 = torch.zeros(4, 2, OBS_DIM, dtype=torch.float64), torch.zeros(1, 2, 32, dtype=torch.float64)
    with pytest.raises(TypeError, match="float32"):
        LSTMSequence.apply(load_kernels(), x, h0, h0, lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0)
