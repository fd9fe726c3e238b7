"""plumbing.py, tested once for every script that imports it: flag ranges, checkpoints, resume state."""
import random
from dataclasses import dataclass

import numpy as np
import pytest
import torch

import plumbing
from trident_ppo_lstm import ALGO, Agent, Args, make_envs


def refusal(args, capsys):
    with pytest.raises(SystemExit) as e:
        plumbing.check_args(args)
    err = capsys.readouterr().err
    assert e.value.code == 2 and len(err.strip().splitlines()) == 1, err
    return err


@pytest.mark.parametrize("changes, message", [
    ({"threads": 0}, "--threads must be >= 1, got 0"),
    ({"clip_coef": 0.0}, "--clip-coef must be a finite number > 0, got 0.0"),
    ({"vf_coef": float("nan")}, "--vf-coef must be a finite number >= 0, got nan"),
    ({"gae_lambda": 1.5}, "--gae-lambda must be in [0, 1], got 1.5"),
    ({"log_std_init": float("inf")}, "--log-std-init must be finite"),
    ({"target_kl": 0.0}, "--target-kl must be a finite number > 0"),
    ({"checkpoint_every": -1}, "--checkpoint-every must be >= 0"),
    ({"num_envs": 3, "num_steps": 32, "seq_len": 16, "num_minibatches": 4}, "--num-minibatches 4 must divide the 6"),
])
def test_each_flag_out_of_range_is_refused_in_one_line_naming_it(changes, message, capsys):
    assert message in refusal(Args(**changes), capsys)


def test_only_the_flags_a_script_has_are_checked(capsys):
    @dataclass
    class Few:  # a script without --seq-len minibatches single steps
        num_envs: int = 3
        num_steps: int = 4
        num_minibatches: int = 5
        total_timesteps: int = 100

    assert "must divide the batch of 12 steps" in refusal(Few(), capsys)
    plumbing.check_args(Few(num_minibatches=4))  # and passes when they fit
    plumbing.check_args(Args())


def test_a_checkpoint_write_that_fails_keeps_the_previous_one(tmp_path, monkeypatch):
    path = str(tmp_path / "trident.pt")
    plumbing.save_checkpoint(path, ALGO, Agent(17, 6, 16), Args(hidden=16), global_step=1, iteration=1)

    def disk_full(obj, f, *a, **k):
        open(f, "wb").write(b"partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", disk_full)
    with pytest.raises(OSError):
        plumbing.save_checkpoint(path, ALGO, Agent(17, 6, 16), Args(hidden=16), global_step=2, iteration=2)
    assert torch.load(path, weights_only=True)["global_step"] == 1  # the last good one is intact


def test_resume_state_round_trips_every_random_stream_and_the_reward_scaling(tmp_path):
    envs = make_envs("HalfCheetah-v5", 2, 0.99)
    envs.reset(seed=0)
    for _ in range(5):
        envs.step(envs.action_space.sample())
    agent = Agent(17, 6, 16)
    optimizer = torch.optim.Adam(agent.parameters())
    attack_rng = np.random.default_rng(3)
    path = str(tmp_path / "trident.pt")
    plumbing.save_checkpoint(path, ALGO, agent, Args(hidden=16), 10, 1, plumbing.resume_state(optimizer, envs,
                                                                                              attack_rng))
    expected = (torch.rand(3), random.random(), np.random.rand(), attack_rng.random(), envs.env.return_rms.var)
    torch.manual_seed(99), random.seed(99), np.random.seed(99)
    other_envs = make_envs("HalfCheetah-v5", 2, 0.99)
    resumed = plumbing.load_resume(path, ALGO, Args)
    step, iteration = plumbing.restore_training(path, resumed, agent, optimizer, other_envs, attack_rng)
    assert (step, iteration) == (10, 2)
    got = (torch.rand(3), random.random(), np.random.rand(), attack_rng.random(), other_envs.env.return_rms.var)
    assert torch.equal(got[0], expected[0]) and got[1:] == expected[1:]
    envs.close(), other_envs.close()


def test_a_checkpoint_of_another_script_or_shape_is_refused_in_one_line(tmp_path, capsys):
    path = str(tmp_path / "trident.pt")
    plumbing.save_checkpoint(path, ALGO, Agent(17, 6, 16), Args(hidden=16), 1, 1, {"optimizer": {}})
    with pytest.raises(SystemExit):
        plumbing.load_resume(path, "ff_ablation", Args)
    assert "not a resumable ff_ablation checkpoint" in capsys.readouterr().err
    with pytest.raises(ValueError, match="is not a ff_ablation checkpoint"):
        plumbing.load_checkpoint(path, "ff_ablation")
    resumed = plumbing.load_resume(path, ALGO, Args)
    wider = Agent(17, 6, 32)
    with pytest.raises(SystemExit):
        plumbing.restore_training(path, resumed, wider, torch.optim.Adam(wider.parameters()), None, None)
    assert "does not fit this agent" in capsys.readouterr().err


def test_a_non_finite_loss_stops_the_run_naming_its_parts(capsys):
    plumbing.stop_if_not_finite(torch.tensor(1.0), 3, policy=torch.tensor(1.0))
    with pytest.raises(SystemExit) as e:
        plumbing.stop_if_not_finite(torch.tensor(float("nan")), 3, policy=torch.tensor(0.5),
                                    value=torch.tensor(float("nan")))
    assert e.value.code == 1
    assert "non-finite loss at iteration 3 (policy 0.5, value nan)" in capsys.readouterr().err


def test_accel_off_runs_the_scripts_own_functions():
    def step():
        pass

    assert plumbing.accelerate(Args(accel="off"), None, Agent.unroll, step) == (step, Agent.unroll)


def test_a_non_box_action_space_is_refused(capsys):
    with pytest.raises(SystemExit):
        plumbing.check_env("CartPole-v1")
    assert "is not a Box" in capsys.readouterr().err
