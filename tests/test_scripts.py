"""What every experiment script must keep the same (their code is duplicated on purpose), on the real envs."""
import glob
import importlib
import json
import shutil
import sys

import pytest
import torch
from conftest import TINY_FLAGS, parse_and_check, run_eval_in_process, run_in_process, script

TRIDENT_FAMILY = ["trident_ppo_lstm", "nodetect_ablation", "ff_ablation"]
SCRIPTS = TRIDENT_FAMILY + ["trident_mixture", "trident_atla", "sb3_baseline"]
OBS_DIM, ACT_DIM, NUM_ENVS, EPS = 17, 6, 8, 0.15


def agent_of(name):
    module = importlib.import_module(name)
    torch.manual_seed(0)
    agent = module.Agent(OBS_DIM, ACT_DIM, hidden=32)
    agent.update_obs_rms(torch.randn(500, OBS_DIM) * 3 + 1)
    return module, agent


@pytest.mark.parametrize("name", TRIDENT_FAMILY)
def test_fgsm_stays_in_the_eps_ball_and_lowers_the_value(name):
    module, agent = agent_of(name)
    obs, state = torch.randn(NUM_ENVS, OBS_DIM), agent.zero_state(NUM_ENVS)
    state = (state[0] + 0.3 * torch.randn_like(state[0]), state[1] + 0.3 * torch.randn_like(state[1]))
    start, mask = torch.zeros(NUM_ENVS), torch.tensor([True, False] * (NUM_ENVS // 2))
    attacked = module.fgsm_attack(agent, obs, state, start, EPS, mask)
    delta = (attacked - obs).abs()
    assert torch.all(delta <= EPS + 1e-6) and torch.all(delta[~mask] == 0)
    torch.testing.assert_close(delta[mask].amax(1), torch.full((int(mask.sum()),), EPS))
    with torch.no_grad():
        value = lambda x: agent.get_value(agent.step_lstm(agent.normalize(x), state, start)[0])  # noqa: E731
        assert torch.all(value(attacked)[mask] < value(obs)[mask])


@pytest.mark.parametrize("name", TRIDENT_FAMILY[1:])
def test_gae_is_the_main_scripts(name):
    from trident_ppo_lstm import compute_gae

    torch.manual_seed(2)
    rewards, values, starts = torch.randn(16, 3), torch.randn(16, 3), (torch.rand(16, 3) < 0.2).float()
    next_value, next_start = torch.randn(3), torch.tensor([0.0, 1.0, 0.0])
    expected = compute_gae(rewards, values, starts, next_value, next_start, 0.99, 0.95)
    got = importlib.import_module(name).compute_gae(rewards, values, starts, next_value, next_start, 0.99, 0.95)
    for a, b in zip(got, expected):
        assert torch.equal(a, b)


@pytest.mark.parametrize("name", SCRIPTS)
def test_a_tiny_run_writes_a_checkpoint_that_eval_evaluates(name, tiny_runs, tmp_path, capsys):
    checkpoint, stderr, run_dir = tiny_runs[name]
    raw = torch.load(checkpoint, weights_only=True)  # data, never code
    assert raw["algo"] == name and raw["env_id"] == "HalfCheetah-v5" and raw["global_step"] >= 512
    accel_lines = [line for line in stderr.splitlines() if line.startswith("accel:")]
    if name in ("trident_ppo_lstm", "nodetect_ablation"):  # the accelerator's check passes on both
        expected = ("accel: using the C rollout step and the fused unroll, checked equal to the script's code on "
                    "this agent (--accel off: never)") if shutil.which("gcc") else "cannot be built"
        assert len(accel_lines) == 1 and expected in accel_lines[0], accel_lines
    elif name in ("trident_mixture", "trident_atla"):  # their rollout step is their own: the fused unroll at most
        assert accel_lines == ["accel: using the fused unroll, checked equal to the script's on this agent (--accel "
                               "off: never)"]
    else:
        assert not accel_lines
    out = tmp_path / "eval.json"
    code, _, err = run_eval_in_process([checkpoint, "--episodes", "1", "--max-steps", "50", "--attack", "fgsm", "none",
                                        "--calibration-episodes", "1", "--json", str(out)], capsys)
    assert code == 0, err
    (entry,) = json.loads(out.read_text())["checkpoints"]
    assert entry["algo"] == name and [r["lengths"] for r in entry["results"]] == [[50], [50]]
    has_detector = name in ("trident_ppo_lstm", "ff_ablation", "trident_mixture", "trident_atla")
    assert all((r["detection"] is not None) == has_detector for r in entry["results"])
    assert (entry["calibrated_threshold"] is not None) == has_detector
    if has_detector:
        assert entry["results"][0]["detection"]["attacked_steps"] > 0
    if name == "sb3_baseline":  # SB3's own files beside ours, for SB3 users
        assert glob.glob(run_dir + "/model.zip") and glob.glob(run_dir + "/vecnormalize.pkl")
        assert glob.glob(run_dir + "/events.out.tfevents.*")


def test_the_sb3_agent_acts_as_sb3_predicts(tiny_runs):
    """eval.py's view of the SB3 policy (normalization, mean action, value) is SB3's own."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    import gymnasium as gym
    from sb3_baseline import load_agent

    checkpoint, _, run_dir = tiny_runs["sb3_baseline"]
    agent, _ = load_agent(checkpoint)
    model = PPO.load(run_dir + "/model.zip", device="cpu")
    vec = VecNormalize.load(run_dir + "/vecnormalize.pkl", DummyVecEnv([lambda: gym.make("HalfCheetah-v5")]))
    obs = torch.randn(5, OBS_DIM) * 2
    expected_action, _ = model.predict(vec.normalize_obs(obs.numpy()), deterministic=True)
    with torch.no_grad():
        features, _ = agent.step_lstm(agent.normalize(obs), agent.zero_state(5), torch.zeros(5))
        action = agent.action_dist(features).mean.clamp(-1, 1)
        value = agent.get_value(features)
        expected_value = model.policy.predict_values(torch.as_tensor(vec.normalize_obs(obs.numpy()))).squeeze(-1)
    torch.testing.assert_close(action, torch.as_tensor(expected_action), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(value, expected_value, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", SCRIPTS)
@pytest.mark.parametrize("flags, message", [
    (["--total-timesteps", "10"], "--total-timesteps 10 is less than one rollout"),
    (["--env-id", "CartPole-v1"], "is not a Box"),
    (["--env-id", "NoSuchEnv-v0"], "cannot be made"),
])
def test_bad_flags_are_refused_in_one_line(name, flags, message, tmp_path, capsys, monkeypatch):
    """In this process, the start of each script's __main__ (parse, check flags, check env); the command line
    itself is tested once per script below."""
    monkeypatch.chdir(tmp_path)
    code, err = parse_and_check(importlib.import_module(name), flags, capsys, monkeypatch)
    assert code == 2 and message in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "runs").exists()


def test_the_copies_share_the_plumbing_and_keep_the_main_scripts_gae_and_bootstrap():
    """The kill-and-resume tests run on the main script and SB3: that covers the copies as long as their checkpoint
    and resume code is plumbing.py's (none defines its own) and their GAE and bootstrap are the main script's, byte
    for byte."""
    import inspect

    import plumbing

    main = importlib.import_module("trident_ppo_lstm")
    shared = ("fail", "parse_args", "check_env", "check_render", "save_checkpoint", "resume_state", "restore_state",
              "load_resume")
    for name in SCRIPTS:
        module = importlib.import_module(name)
        own = [f for f in shared if hasattr(module, f)]
        if name == "sb3_baseline":  # an SB3 model's checkpoint is its own; its writing and resuming are plumbing's
            assert module.plumbing is plumbing and own == ["save_checkpoint"], own
            continue
        assert module.plumbing is plumbing and not own, (name, own)
        for function in ("compute_gae", "truncation_bootstrap"):
            assert inspect.getsource(getattr(module, function)) == inspect.getsource(getattr(main, function))


@pytest.mark.parametrize("name", TRIDENT_FAMILY + ["trident_mixture", "trident_atla"])
def test_eps_out_of_range_is_refused_on_the_command_line(name, tmp_path):
    result = run_in_process([sys.executable, script(f"{name}.py"), "--eps", "inf"], tmp_path)
    assert result.returncode == 2 and "--eps must be a finite number >= 0" in result.stderr


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Walker2d-v5", "Ant-v5"])
def test_a_terminating_mujoco_task_trains_and_evaluates_episodes_that_end_early(env_id, tmp_path, capsys):
    """Hopper, Walker2d and Ant end an episode when the body falls: the rollout then starts the next episode with
    no bootstrap (test_gae.py), and eval.py scores each episode to its own end."""
    result = run_in_process([sys.executable, script("trident_ppo_lstm.py"), *TINY_FLAGS["trident_ppo_lstm"], "--env-id",
                             env_id, "--threads", "1"], tmp_path)
    assert result.returncode == 0, result.stderr
    (checkpoint,) = glob.glob(str(tmp_path / "runs" / "*" / "trident.pt"))
    out = tmp_path / "eval.json"
    max_steps = 1000 if env_id != "Ant-v5" else 100  # an untrained Ant rarely falls: cut it short
    code, _, err = run_eval_in_process([checkpoint, "--episodes", "4", "--attack", "none", "--calibration-episodes",
                                        "1", "--max-steps", str(max_steps), "--json", str(out)], capsys)
    assert code == 0, err
    (row,) = json.loads(out.read_text())["checkpoints"][0]["results"]
    assert row["episodes"] == 4 and all(1 <= n <= max_steps for n in row["lengths"])
    if env_id != "Ant-v5":  # an untrained hopper or walker falls within the first few hundred steps
        assert max(row["lengths"]) < 1000
    assert sum(row["lengths"]) - 4 == row["detection"]["steps"]  # every step but each episode's first is scored
