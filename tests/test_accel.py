"""accel/: each piece equals the script's readable code, and attach() refuses what it does not match."""
import copy
import shutil
import subprocess
import sys

import pytest
import torch
import torch.nn as nn

import accel
from conftest import ROOT
from trident_ppo_lstm import Agent, focal_loss, rollout_step

OBS_DIM, ACT_DIM, NUM_ENVS, EPS = 17, 6, 8, 0.15
needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="the C rollout step needs gcc")


def make_agent(hidden=32):
    torch.manual_seed(0)
    agent = Agent(OBS_DIM, ACT_DIM, hidden=hidden)
    agent.update_obs_rms(torch.randn(500, OBS_DIM) * 3 + 1)
    with torch.no_grad():  # weights away from their initial values (zero biases, orthogonal matrices)
        for p in agent.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return agent


def step_inputs(hidden=32):
    obs = torch.randn(NUM_ENVS, OBS_DIM) * 3
    obs[0, 0] = 1e3  # beyond the normalization clip: no gradient flows there, so no perturbation
    state = (torch.randn(1, NUM_ENVS, hidden), torch.randn(1, NUM_ENVS, hidden))
    start = torch.tensor([0, 1, 0, 0, 0, 1, 0, 0], dtype=torch.float32)
    mask = torch.tensor([True, True, False, True, False, False, True, True])
    return obs, state, start, mask


def both_steps(agent, attack_space, inputs, seed=7):
    """The script's rollout_step and the C step on copies of agent, from the same noise."""
    reference, fast = copy.deepcopy(agent), copy.deepcopy(agent)
    step = accel.RolloutStep(accel.load_library(), fast, NUM_ENVS, EPS, attack_space)
    torch.manual_seed(seed)
    expected = rollout_step(reference, *inputs, EPS, attack_space)
    torch.manual_seed(seed)
    got = step(fast, *inputs, EPS, attack_space)
    return got, expected, fast, reference


@needs_gcc
@pytest.mark.parametrize("attack_space", ["raw", "normalized"])
@pytest.mark.parametrize("hidden", [32, 256])
def test_c_rollout_step_equals_the_scripts_rollout_step(attack_space, hidden):
    agent = make_agent(hidden)
    for mask in (step_inputs(hidden)[3], torch.zeros(NUM_ENVS, dtype=torch.bool)):
        inputs = (*step_inputs(hidden)[:3], mask)
        fast_step, expected, fast, reference = both_steps(agent, attack_space, inputs)
        norm, clean, features, (h, c), action, labels = fast_step
        torch.testing.assert_close(norm - clean, expected[0] - expected[1], rtol=0, atol=1e-5)  # the same perturbation
        assert torch.equal(labels, expected[5]) and torch.equal(labels, mask) and norm[0, 0] == clean[0, 0]
        for got, ref in ((norm, expected[0]), (clean, expected[1]), (features, expected[2]), (h, expected[3][0]),
                         (c, expected[3][1]), (action, expected[4])):
            torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-5)
        for name in ("obs_mean", "obs_var", "obs_count"):  # the statistics merged in place
            torch.testing.assert_close(getattr(fast, name), getattr(reference, name), rtol=1e-5, atol=1e-6)


@needs_gcc
def test_c_rollout_step_gives_the_same_result_on_any_number_of_threads():
    threads, results = torch.get_num_threads(), []
    try:
        for n in (1, 2, 3):
            torch.set_num_threads(n)
            got, *_ = both_steps(make_agent(), "raw", step_inputs())
            results.append([got[0], got[2], got[3][1], got[4]])
    finally:
        torch.set_num_threads(threads)
    for other in results[1:]:
        for a, b in zip(other, results[0]):
            torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)


@needs_gcc
@pytest.mark.parametrize("fused", [False, True])  # fused Adam changes the weights without bumping their versions
def test_c_rollout_step_sees_the_weights_after_an_optimizer_step(fused):
    agent = make_agent()
    step = accel.RolloutStep(accel.load_library(), agent, NUM_ENVS, EPS, "raw")
    inputs = step_inputs()
    step(agent, *inputs, EPS, "raw")
    optimizer = torch.optim.Adam(agent.parameters(), lr=0.1, fused=fused)
    agent.get_value(agent.step_lstm(torch.randn(4, OBS_DIM), agent.zero_state(4), torch.zeros(4))[0]).sum().backward()
    optimizer.step()  # changes the weights in place, as the update does
    reference = copy.deepcopy(agent)
    torch.manual_seed(3)
    got = step(agent, *inputs, EPS, "raw")
    torch.manual_seed(3)
    expected = rollout_step(reference, *inputs, EPS, "raw")
    torch.testing.assert_close(got[2], expected[2], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(got[4], expected[4], rtol=1e-4, atol=1e-5)


@needs_gcc
def test_a_weight_change_no_signal_sees_is_caught_by_the_recheck_and_the_readable_step_takes_over(monkeypatch, capsys):
    monkeypatch.setattr(accel, "RECHECK_EVERY", 3)
    agent = make_agent()
    step = accel.RolloutStep(accel.load_library(), agent, NUM_ENVS, EPS, "raw", readable_step=rollout_step)
    inputs = step_inputs()
    for _ in range(3):
        step(agent, *inputs, EPS, "raw")
    assert not step.fallen_back and capsys.readouterr().err == ""
    agent.actor_mean[0].weight.data.mul_(2.0)  # through .data: no version bump, no optimizer step
    step(agent, *inputs, EPS, "raw")  # call 4: checked against the script's step
    assert step.fallen_back
    assert "the C rollout step drifted from the script's rollout_step (action differs)" in capsys.readouterr().err
    reference = copy.deepcopy(agent)
    torch.manual_seed(4)
    got = step(agent, *inputs, EPS, "raw")
    torch.manual_seed(4)
    assert torch.equal(got[4], rollout_step(reference, *inputs, EPS, "raw")[4])  # the readable step, exactly


@needs_gcc
def test_threads_flag_governs_the_threads_of_the_c_step():
    """The library is loaded after torch, so it runs on torch's libgomp: torch.set_num_threads (--threads) sets
    how many threads its parallel region gets, and the process holds one OpenMP runtime, not two."""
    code = ("import sys, torch; sys.path.insert(0, sys.argv[1]); import accel; lib = accel.load_library(); seen = []\n"
            "for n in (1, 2, 3):\n    torch.set_num_threads(n); seen.append(lib.accel_threads())\n"
            "gomp = {line.split()[-1] for line in open('/proc/self/maps') if 'gomp' in line}\nprint(seen, len(gomp))")
    out = subprocess.run([sys.executable, "-c", code, ROOT], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[1, 2, 3] 1"


def sequences_with_boundaries(T=16, B=6):
    obs, starts = torch.randn(T, B, OBS_DIM), torch.zeros(T, B)
    starts[0, 0] = starts[5, 1] = starts[3, 4] = starts[11, 4] = starts[T - 1, 5] = 1
    return obs, starts


def loss_of(agent, features, obs, actions, advantages, returns, labels):
    """A whole minibatch loss: policy, value, entropy and the detection terms."""
    dist = agent.action_dist(features)
    logprob, entropy, value = dist.log_prob(actions).sum(-1), dist.entropy().sum(-1), agent.get_value(features)
    obs_pred, _, logits = agent.detect(features[:-1].detach(), obs[1:])
    return ((-advantages * logprob.exp()).mean() + 0.5 * ((value - returns) ** 2).mean() - 0.01 * entropy.mean()
            + focal_loss(logits, labels[1:]).mean() + 0.1 * ((obs_pred - obs[1:]) ** 2).mean())


def test_fused_unroll_equals_the_scripts_unroll_in_the_loss_and_every_gradient():
    agent = make_agent()
    T, B = 16, 6
    targets = torch.randn(T, B, ACT_DIM), torch.randn(T, B), torch.randn(T, B), (torch.rand(T, B) < 0.3).float()
    for obs, starts in (sequences_with_boundaries(), (torch.randn(T, B, OBS_DIM), torch.zeros(T, B))):
        for init in (agent.zero_state(B), (torch.randn(1, B, 32), torch.randn(1, B, 32))):
            fast_features, slow_features = accel.fused_unroll(agent, obs, starts, init), agent.unroll(obs, starts, init)
            torch.testing.assert_close(fast_features, slow_features, rtol=1e-5, atol=1e-6)
            fast_loss = loss_of(agent, fast_features, obs, *targets)
            slow_loss = loss_of(agent, slow_features, obs, *targets)
            torch.testing.assert_close(fast_loss, slow_loss, rtol=1e-5, atol=1e-6)
            params = list(agent.parameters())
            for gf, gs in zip(torch.autograd.grad(fast_loss, params), torch.autograd.grad(slow_loss, params)):
                torch.testing.assert_close(gf, gs, rtol=1e-4, atol=1e-5)


def attach(agent, step=rollout_step, unroll=Agent.unroll, eps=EPS):
    return accel.attach(agent, step, unroll, NUM_ENVS, eps, "raw")


@needs_gcc
def test_attach_uses_both_pieces_on_the_scripts_agent_and_leaves_the_random_stream_alone(capsys):
    agent = make_agent()
    state = torch.get_rng_state()
    step_fn, unroll_fn = attach(agent)
    assert isinstance(step_fn, accel.RolloutStep) and step_fn.agent is agent and unroll_fn is accel.fused_unroll
    assert torch.equal(torch.get_rng_state(), state)
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["accel: using the C rollout step and the fused unroll, checked equal to the script's code on this "
                   "agent (--accel off: never)"]


@pytest.mark.parametrize("edit, message", [
    (lambda a: setattr(a, "critic", nn.Sequential(nn.Linear(32, 32), nn.ReLU(), nn.Linear(32, 1))),
     "agent.critic is not"),
    (lambda a: setattr(a, "critic", nn.Sequential(nn.Linear(32, 32), nn.Tanh(), nn.Linear(32, 32), nn.Tanh(),
                                                  nn.Linear(32, 1))), "agent.critic is not"),
    (lambda a: setattr(a, "actor_mean", nn.Sequential(nn.Linear(32, ACT_DIM))), "agent.actor_mean is not"),
    (lambda a: setattr(a, "lstm", nn.LSTM(OBS_DIM, 32, num_layers=2)), "agent.lstm is not"),
])
def test_attach_refuses_an_agent_whose_layout_it_does_not_know(capsys, edit, message):
    agent = make_agent()
    edit(agent)
    assert attach(agent) == (rollout_step, Agent.unroll)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and "running the readable PyTorch path" in err[0]


@needs_gcc
def test_attach_refuses_a_piece_that_does_not_match_the_scripts_function(capsys):
    def edited_step(agent, obs_raw, lstm_state, episode_start, attack_mask, eps, attack_space):  # twice the eps
        return rollout_step(agent, obs_raw, lstm_state, episode_start, attack_mask, 2 * eps, attack_space)

    def edited_unroll(agent, obs_norm, starts, init_state):  # never resets the state
        return agent.lstm(obs_norm, init_state)[0]

    agent = make_agent()
    step_fn, unroll_fn = attach(agent, step=edited_step)
    assert step_fn is edited_step and unroll_fn is accel.fused_unroll
    assert "refused the C rollout step: normalized observation (the perturbation) differs" in capsys.readouterr().err
    step_fn, unroll_fn = attach(agent, unroll=edited_unroll)
    assert isinstance(step_fn, accel.RolloutStep) and unroll_fn is edited_unroll
    assert "refused the fused unroll: features differ" in capsys.readouterr().err


def test_attach_without_a_compiler_keeps_the_readable_step(capsys, monkeypatch):
    def no_gcc():
        raise OSError("gcc not found")

    monkeypatch.setattr(accel, "load_library", no_gcc)
    step_fn, unroll_fn = attach(make_agent())
    assert step_fn is rollout_step and unroll_fn is accel.fused_unroll
    assert "the C rollout step cannot be built or loaded (OSError)" in capsys.readouterr().err


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no GPU here")
def test_attach_steps_aside_on_cuda(capsys):
    agent = make_agent().cuda()
    assert attach(agent) == (rollout_step, Agent.unroll)
    assert "CPU only" in capsys.readouterr().err


def test_attach_unroll_gives_the_fused_unroll_only_where_it_matches(capsys):
    """trident_mixture.py's rollout step is its own, so it asks for the unroll alone."""
    def edited_unroll(agent, obs_norm, starts, init_state):  # never resets the state
        return agent.lstm(obs_norm, init_state)[0]

    agent = make_agent()
    assert accel.attach_unroll(agent, Agent.unroll) is accel.fused_unroll
    assert accel.attach_unroll(agent, edited_unroll) is edited_unroll
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith("accel: using the fused unroll") and "refused the fused unroll: features differ" in err[1]
    agent.critic = nn.Sequential(nn.Linear(32, 32), nn.ReLU(), nn.Linear(32, 1))
    assert accel.attach_unroll(agent, Agent.unroll) is Agent.unroll
    assert "does not fit this agent" in capsys.readouterr().err


@needs_gcc
@pytest.mark.parametrize("num_envs", [1, 2, 3])
def test_attach_checks_and_runs_the_c_step_with_few_envs(capsys, num_envs):
    """CleanRL's default is one env: the start-up check probes its own rows (attacked or not, at a start or not),
    so a run with 1-3 envs gets the C step, which then gives the script's numbers on the run's own env count."""
    agent = make_agent()
    step_fn, _ = accel.attach(agent, rollout_step, Agent.unroll, num_envs, EPS, "raw")
    assert isinstance(step_fn, accel.RolloutStep), capsys.readouterr().err
    obs, state, start, mask = (x[:num_envs] if torch.is_tensor(x) else tuple(s[:, :num_envs] for s in x)
                               for x in step_inputs())
    reference = copy.deepcopy(agent)
    torch.manual_seed(3)
    expected = rollout_step(reference, obs, state, start, mask, EPS, "raw")
    torch.manual_seed(3)
    got = step_fn(agent, obs, state, start, mask, EPS, "raw")
    assert accel.outputs_difference(got, expected, agent, reference) is None


@needs_gcc
@pytest.mark.parametrize("where", ["observation", "state"])
def test_non_finite_inputs_give_what_the_scripts_step_gives(where, monkeypatch):
    """A NaN observation or state goes through the script's own step (the C code would clamp a NaN to the clip),
    so both paths carry the NaN on to the features, the action and the non-finite-loss stop."""
    monkeypatch.setattr(torch.distributions.Distribution, "_validate_args", False)  # as the scripts run
    agent = make_agent()
    obs, state, start, mask = step_inputs()
    if where == "observation":
        obs[2, 3] = float("nan")
    else:
        state[1][0, 2, 5] = float("nan")
    reference, fast = copy.deepcopy(agent), copy.deepcopy(agent)
    step = accel.RolloutStep(accel.load_library(), fast, NUM_ENVS, EPS, "raw", readable_step=rollout_step)
    clean = step_inputs()
    rollout_step(reference, *clean, EPS, "raw")
    step(fast, *clean, EPS, "raw")  # the first call is also the periodic recheck: the next one is the C step's
    torch.manual_seed(7)
    expected = rollout_step(reference, obs, state, start, mask, EPS, "raw")
    torch.manual_seed(7)
    got = step(fast, obs, state, start, mask, EPS, "raw")
    for a, b in zip(got[:3] + (got[4],), expected[:3] + (expected[4],)):
        torch.testing.assert_close(a, b, equal_nan=True)
    assert not torch.isfinite(got[2][2]).all()  # (a NaN observation also poisons the statistics: every env's)
    assert torch.equal(torch.isfinite(got[2]), torch.isfinite(expected[2]))
    assert torch.equal(torch.isnan(fast.obs_mean), torch.isnan(reference.obs_mean))
