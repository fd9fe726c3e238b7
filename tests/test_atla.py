"""trident_atla.py: TRIDENT trained against a co-trained learned adversary as well as the mixture."""
import glob
import os
import sys

import numpy as np
import pytest
import torch

import trident_atla as atla
from conftest import TINY_FLAGS, parse_and_check, run_in_process, script

OBS_DIM, ACT_DIM, NUM_ENVS = 17, 6, 8


def agent_params(checkpoint):
    """The agent's learned weights (its observation statistics go on counting clean observations in every phase)."""
    return {k: v for k, v in checkpoint["state_dict"].items() if not k.startswith("obs_")}


def run(flags, cwd):
    return run_in_process([sys.executable, script("trident_atla.py"), *flags, "--threads", "1"], cwd)


def test_with_the_adversary_removed_it_trains_the_mixture_step_for_step(tiny_checkpoints, tmp_path):
    """No learned adversary, no eps warm-up, the mixture's raw eps range: trident_mixture.py's checkpoint, bit for
    bit (the adversary's weights and action noise come from its own random streams)."""
    flags = [*TINY_FLAGS["trident_mixture"], "--adv-share", "0", "--adversary-iterations", "0", "--eps-warmup", "0",
             "--attack-space", "raw", "--eps-range", "0.1", "0.2"]
    result = run(flags, tmp_path)
    assert result.returncode == 0, result.stderr
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "trident.pt"))
    mine, mixture = (torch.load(p, weights_only=True) for p in (path, tiny_checkpoints["trident_mixture"]))
    assert mine["algo"] == "trident_atla" and mixture["algo"] == "trident_mixture"
    assert all(torch.equal(mine["state_dict"][k], mixture["state_dict"][k]) for k in mixture["state_dict"])


def test_the_learned_adversary_perturbs_its_envs_by_eps_hardtanh_a_and_they_are_labelled_attacked():
    torch.manual_seed(0)
    agent = atla.Agent(OBS_DIM, ACT_DIM, hidden=32)
    agent.update_obs_rms(torch.randn(500, OBS_DIM) * 3 + 1)
    args = atla.Args()
    obs, state, start = torch.randn(NUM_ENVS, OBS_DIM), agent.zero_state(NUM_ENVS), torch.zeros(NUM_ENVS)
    learned = torch.tensor([True, False] * (NUM_ENVS // 2))
    attack_mask = torch.tensor([True, True, False, False] * (NUM_ENVS // 4))  # the mixture's, ignored where learned
    direction = torch.rand(NUM_ENVS, OBS_DIM) * 2 - 1
    rng = np.random.default_rng(0)
    seen_norm, clean_norm, _, _, _, labels = atla.rollout_step(
        agent, obs, state, start, attack_mask, np.zeros(NUM_ENVS, dtype=np.int64), torch.full((NUM_ENVS,), 0.15),
        torch.ones(NUM_ENVS, dtype=torch.bool), args, rng, torch.zeros(NUM_ENVS, 32), learned, direction)
    in_normalized_units = seen_norm - clean_norm  # the ball is eps in normalized units (no clipping at these obs)
    torch.testing.assert_close(in_normalized_units[learned], 0.15 * direction[learned], atol=1e-4, rtol=0)
    assert labels[learned].all() and torch.equal(labels[~learned], attack_mask[~learned])
    assert in_normalized_units[~learned & ~attack_mask].abs().amax() > 0  # sensor noise only off the attacked envs


def test_each_phase_trains_its_own_side_and_resume_restores_the_adversary(tiny_checkpoints, tmp_path):
    """The tiny run ended on an adversary phase. Going on for one iteration (an agent phase) moves the agent and
    keeps the adversary it restored; one more (an adversary phase) moves the adversary and keeps the agent."""
    done = torch.load(tiny_checkpoints["trident_atla"], weights_only=True)
    assert done["iteration"] == 4 and done["resume"]["adversary"]
    previous = done
    for iteration in (5, 6):
        (tmp_path / str(iteration)).mkdir()
        longer = dict(previous, args=dict(previous["args"], total_timesteps=iteration * 128, accel="off"))
        torch.save(longer, tmp_path / str(iteration) / "start.pt")
        result = run(["--resume", str(tmp_path / str(iteration) / "start.pt")], tmp_path)
        assert result.returncode == 0, result.stderr
        now = torch.load(tmp_path / str(iteration) / "start.pt", weights_only=True)  # a resumed run writes there
        assert now["iteration"] == iteration
        agent_moved = any(not torch.equal(v, agent_params(previous)[k]) for k, v in agent_params(now).items())
        adversary_moved = any(not torch.equal(v, previous["resume"]["adversary"][k])
                              for k, v in now["resume"]["adversary"].items())
        assert (agent_moved, adversary_moved) == ((True, False) if iteration == 5 else (False, True))
        previous = now
    del previous["resume"]["adversary"]
    torch.save(previous, tmp_path / "no_adversary.pt")
    result = run(["--resume", str(tmp_path / "no_adversary.pt")], tmp_path)
    assert result.returncode == 2 and "holds no adversary that fits" in result.stderr
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("flags, message", [
    (["--adv-share", "1.5"], "--adv-share must be in [0, 1]"),
    (["--eps-warmup", "-0.1"], "--eps-warmup must be in [0, 1]"),
    (["--agent-iterations", "0"], "--agent-iterations must be >= 1"),
    (["--adversary-iterations", "-1"], "--adversary-iterations must be a finite number >= 0"),
    (["--adv-learning-rate", "0"], "--adv-learning-rate must be a finite number > 0"),
    (["--adv-num-minibatches", "3"], "--adv-num-minibatches 3 must divide the batch of 2048 steps"),
    (["--adv-log-std-init", "nan"], "--adv-log-std-init must be finite"),
])
def test_bad_adversary_flags_are_refused_in_one_line(flags, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, err = parse_and_check(atla, flags, capsys, monkeypatch)
    assert code == 2 and message in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not os.path.exists(tmp_path / "runs")
