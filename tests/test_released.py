"""released.py: the robust-RL line's released agents read as data (synthetic files in their format, MLP and LSTM),
their policies against a hand computation, and files that ask for more refused without running anything."""
import json
import os
import sys
import types

import numpy as np
import pytest
import torch
from conftest import run_eval_in_process

import adversary
import episodes
import released

HIDDEN, OBS, ACT = 64, 17, 6


def foreign_modules():
    """Modules named as the authors' code and gym, with plain classes, only while a synthetic file is written."""
    modules = {}
    for name in released.FOREIGN:
        module_name, class_name = name.rsplit(".", 1)
        for i in range(1, module_name.count(".") + 2):
            part = ".".join(module_name.split(".")[:i])
            modules.setdefault(part, types.ModuleType(part))
        cls = type(class_name, (), {"__module__": module_name})
        setattr(modules[module_name], class_name, cls)
    return modules


def write_released(path, recurrent, seed=0, extra_env=None, change=None):
    """A file in the released format: policy_model and val_model state dicts under the authors' names, envs a list
    holding the authors' Env with its ZFilter's RunningStat (n, M, S as numpy), an optimizer state; change: what
    to replace (None: delete) in that dict."""
    g = torch.Generator().manual_seed(seed)
    rand = lambda *shape: torch.randn(*shape, generator=g) * 0.3  # noqa: E731
    policy = {"log_stdev": rand(ACT), "affine_layers.0.weight": rand(HIDDEN, OBS), "affine_layers.0.bias": rand(HIDDEN),
              "affine_layers.1.weight": rand(HIDDEN, HIDDEN), "affine_layers.1.bias": rand(HIDDEN),
              "final_mean.weight": rand(ACT, HIDDEN), "final_mean.bias": rand(ACT)}
    value = {k.replace("final_mean", "final"): v for k, v in policy.items() if k != "log_stdev"}
    value.update({"final.weight": rand(1, HIDDEN), "final.bias": rand(1)})
    if recurrent:
        for net in (policy, value):
            net.update({"embedding_layer.weight": rand(HIDDEN, OBS), "embedding_layer.bias": rand(HIDDEN),
                        "lstm.weight_ih_l0": rand(4 * HIDDEN, HIDDEN), "lstm.weight_hh_l0": rand(4 * HIDDEN, HIDDEN),
                        "lstm.bias_ih_l0": rand(4 * HIDDEN), "lstm.bias_hh_l0": rand(4 * HIDDEN)})
        policy.update({"output_layer.weight": rand(ACT, HIDDEN), "output_layer.bias": rand(ACT)})
    modules = foreign_modules()
    sys.modules.update(modules)
    try:
        tu, ce = modules["policy_gradients.torch_utils"], modules["policy_gradients.custom_env"]
        stat = tu.RunningStat()
        stat.__dict__.update(_n=1000, _M=np.linspace(-1, 1, OBS), _S=np.linspace(10, 500, OBS))
        zfilter = tu.ZFilter()
        zfilter.__dict__.update(center=True, scale=True, clip=10.0, rs=stat, prev_filter=tu.Identity())
        env = ce.Env()
        env.__dict__.update(state_filter=zfilter, reward_filter=tu.RewardFilter(),
                            env=modules["gym.wrappers.time_limit"].TimeLimit(), **(extra_env or {}))
        saved = {"policy_model": policy, "val_model": value, "envs": [env], "policy_opt": {"state": {}}}
        for key, part in (change or {}).items():
            saved[key] = part
            if part is None:
                del saved[key]
        torch.save(saved, path)
    finally:
        for name in modules:
            del sys.modules[name]
    return policy, value


def normalized(x):
    mean, var = np.linspace(-1, 1, OBS), np.linspace(10, 500, OBS) / 999
    return np.clip((x - mean) / (np.sqrt(var) + 1e-8), -10, 10)


def test_a_released_mlp_policy_is_its_weights_by_hand(tmp_path):
    policy, value = write_released(tmp_path / "mlp.model", recurrent=False)
    assert not any(name.startswith(("policy_gradients", "gym.")) for name in sys.modules)  # nothing of theirs loaded
    agent, checkpoint = episodes.load(str(tmp_path / "mlp.model"))
    assert checkpoint["algo"] == "released" and checkpoint["env_id"] == "HalfCheetah-v5" and not agent.recurrent
    x = np.random.default_rng(0).normal(size=(5, OBS)) * 3
    w = {k: v.double().numpy() for k, v in policy.items()}
    h = np.tanh(np.tanh(normalized(x) @ w["affine_layers.0.weight"].T + w["affine_layers.0.bias"])
                @ w["affine_layers.1.weight"].T + w["affine_layers.1.bias"])
    mean = h @ w["final_mean.weight"].T + w["final_mean.bias"]
    obs = torch.as_tensor(x, dtype=torch.float32)
    features, _ = agent.step_lstm(agent.normalize(obs), agent.zero_state(5), torch.ones(5))
    np.testing.assert_allclose(agent.action_dist(features).mean.detach().numpy(), mean, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(agent.action_dist(features).stddev[0].detach().numpy(), np.exp(w["log_stdev"]),
                               rtol=1e-6)
    v = {k: t.double().numpy() for k, t in value.items()}
    hv = np.tanh(np.tanh(normalized(x) @ v["affine_layers.0.weight"].T + v["affine_layers.0.bias"])
                 @ v["affine_layers.1.weight"].T + v["affine_layers.1.bias"])
    np.testing.assert_allclose(agent.get_value(features).detach().numpy(), (hv @ v["final.weight"].T)[:, 0]
                               + v["final.bias"][0], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(agent.obs_var.numpy(), np.linspace(10, 500, OBS) / 999, rtol=1e-6)


def lstm_by_hand(w, prefix, x, h, c):
    e = x @ w["embedding_layer.weight"].T + w["embedding_layer.bias"]
    gates = e @ w["lstm.weight_ih_l0"].T + w["lstm.bias_ih_l0"] + h @ w["lstm.weight_hh_l0"].T + w["lstm.bias_hh_l0"]
    i, f, g, o = np.split(gates, 4, axis=-1)  # PyTorch's gate order
    sigmoid = lambda z: 1 / (1 + np.exp(-z))  # noqa: E731
    c = sigmoid(f) * c + sigmoid(i) * np.tanh(g)
    return sigmoid(o) * np.tanh(c), c


def test_a_released_lstm_policy_is_its_weights_by_hand_and_forgets_at_an_episode_start(tmp_path):
    policy, value = write_released(tmp_path / "lstm.model", recurrent=True)
    agent, _ = episodes.load(str(tmp_path / "lstm.model"))
    assert agent.recurrent
    w = {k: v.double().numpy() for k, v in policy.items()}
    xs = np.random.default_rng(1).normal(size=(3, 4, OBS)) * 3
    starts = [np.ones(4), np.zeros(4), np.array([1.0, 0, 1, 0])]  # lanes 0 and 2 start anew at step 2
    state, h, c = agent.zero_state(4), np.zeros((4, HIDDEN)), np.zeros((4, HIDDEN))
    for x, start in zip(xs, starts):
        h, c = h * (1 - start)[:, None], c * (1 - start)[:, None]
        h, c = lstm_by_hand(w, "policy", normalized(x), h, c)
        obs = torch.as_tensor(x, dtype=torch.float32)
        features, state = agent.step_lstm(agent.normalize(obs), state, torch.as_tensor(start, dtype=torch.float32))
        np.testing.assert_allclose(agent.action_dist(features).mean.detach().numpy(),
                                   h @ w["output_layer.weight"].T + w["output_layer.bias"], rtol=1e-4, atol=1e-5)
    write_released(tmp_path / "mlp.model", recurrent=False)
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments"))
    import robust_rl  # the grid picks the learning rates of the victim's kind

    assert [robust_rl.victim_kind(str(tmp_path / f)) for f in ("lstm.model", "mlp.model")] == [
        ("recurrent", False), ("feed-forward", False)]


def test_a_pickle_that_would_run_code_is_refused_and_runs_nothing(tmp_path, capsys):
    target = tmp_path / "written_by_the_pickle"

    class Payload:
        def __reduce__(self):
            return open, (str(target), "w")

    write_released(tmp_path / "evil.model", recurrent=False, extra_env={"payload": Payload()})
    code, _, err = run_eval_in_process([str(tmp_path / "evil.model"), "--attack", "none", "--episodes", "1"], capsys)
    assert code == 2 and "io.open" in err and "refused" in err and len(err.strip().splitlines()) == 1, err
    assert not target.exists()
    with pytest.raises(SystemExit) as e:
        adversary.setup(["--victim", str(tmp_path / "evil.model")])
    assert e.value.code == 2 and not target.exists()


def test_a_file_in_the_format_without_its_parts_is_refused_in_one_line(tmp_path, capsys):
    write_released(tmp_path / "no_filter.model", recurrent=False, change={"envs": []})
    write_released(tmp_path / "no_value.model", recurrent=False, change={"val_model": None})
    for name, message in {"no_filter.model": "hold no observation filter", "no_value.model": "not a released agent"
                          }.items():
        code, _, err = run_eval_in_process([str(tmp_path / name), "--attack", "none", "--episodes", "1"], capsys)
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("recurrent", [False, True])
def test_released_agents_take_every_attack_and_an_adversary(recurrent, tmp_path, capsys):
    path = str(tmp_path / "agent.model")
    write_released(path, recurrent=recurrent)
    out = tmp_path / "all.json"
    attacks = ["fgsm", "pgd", "critic", "mad", "random", "gaussian", "adaptive", "adaptive-mad", "none"]
    code, _, err = run_eval_in_process([path, "--attack", *attacks, "--episodes", "2", "--max-steps", "3",
                                        "--json", str(out)], capsys)
    assert code == 0, err
    rows = json.loads(out.read_text())["checkpoints"][0]["results"]
    assert [r["attack"] for r in rows] == attacks and all(r["detection"] is None for r in rows)
    assert rows[0]["attack_space"] == "normalized" and rows[0]["p_attack"] == 1.0  # the protocol's, as trained under
    (trained,) = adversary.main(*adversary.setup(["--victim", path, "--num-envs", "2", "--num-steps", "64",
                                                  "--num-minibatches", "2", "--update-epochs", "1",
                                                  "--total-timesteps", "128", "--output-dir", str(tmp_path / "adv")]))
    code, _, err = run_eval_in_process([path, "--protocol", "robust-rl", "--adversary", trained, "--max-steps", "3"],
                                       capsys)
    assert code == 0 and "worst case" in _, err


def test_a_released_agent_renders_a_video_of_its_episode(tmp_path):
    import subprocess

    import imageio.v2 as imageio

    path = str(tmp_path / "lstm.model")
    write_released(path, recurrent=True)
    out = tmp_path / "episode.gif"
    command = [sys.executable, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "eval.py"),
               path, "--attack", "random", "--episodes", "1", "--max-steps", "3", "--workers", "1", "--no-progress",
               "--video", str(out)]
    result = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=300,
                            env={**os.environ, "MUJOCO_GL": "egl"})
    assert result.returncode == 0, result.stderr
    frames = imageio.mimread(out)
    assert len(frames) == 3 and frames[0].shape[:2] == (320, 480) and frames[1][100:300].std() > 20
