"""The learned attacks (adversary.py) and the robust-RL protocol (eval.py --protocol robust-rl), on the real envs."""
import glob
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from conftest import run_eval_in_process, script

import adversary
import eval as eval_py

TINY = ["--num-envs", "2", "--num-steps", "64", "--num-minibatches", "2", "--update-epochs", "1",
        "--calibration-episodes", "1", "--threads", "1"]


@pytest.fixture(scope="module")
def tiny_adversaries(tiny_checkpoints, tmp_path_factory):
    """One tiny adversary of each kind against the tiny TRIDENT run, trained in this process: {kind: adversary.pt}
    (the command line is tested by the kill-and-resume test below)."""
    victim = tiny_checkpoints["trident_ppo_lstm"]
    flags = {"sa-rl": ["--kappa", "0.5"], "pa-ad": ["--calibration-episodes", "0"],
             "rs": ["--rs-iterations", "12", "--num-steps", "32"]}
    paths = {}
    for kind, extra in flags.items():
        out = str(tmp_path_factory.mktemp(kind))
        paths[kind] = adversary.main(*adversary.setup(["--victim", victim, "--kind", kind, *TINY, "--total-timesteps",
                                                       "256", *extra, "--output-dir", out]))
        assert os.path.isfile(os.path.join(os.path.dirname(paths[kind]), "curve.png"))
    torch.set_num_threads(1)
    return paths


def victim_and_state(checkpoint, lanes=4):
    victim, _ = eval_py.load(checkpoint)
    obs = torch.as_tensor(np.random.default_rng(0).normal(size=(lanes, victim.obs_dim)), dtype=torch.float32)
    return victim, obs, victim.zero_state(lanes), torch.ones(lanes)


@pytest.mark.parametrize("kind", ["random", "critic", "pgd", "mad", "sa-rl", "pa-ad", "rs"])
def test_each_protocol_attack_stays_in_the_normalized_eps_ball(kind, tiny_checkpoints, tiny_adversaries):
    victim, obs, state, start = victim_and_state(tiny_checkpoints["trident_ppo_lstm"])
    radius, _ = eval_py.attack_scale(victim, 0.15, None, "normalized")
    learned = adversary.load_adversary(tiny_adversaries[kind])[0] if kind in adversary.KINDS else None
    seen = eval_py.attack_observation("adversary" if learned else kind, victim, obs, state, start, radius,
                                      adversary=learned)
    in_normalized_units = (seen - obs) / torch.sqrt(victim.obs_var + 1e-8)
    assert in_normalized_units.abs().max() <= 0.15 * (1 + 1e-5) and (seen != obs).any()


def test_the_adversarys_reward_is_minus_the_victims(tiny_checkpoints):
    victim, _, _, _ = victim_and_state(tiny_checkpoints["trident_ppo_lstm"])
    radius = adversary.normalized_ball(victim, 0.15)
    for kappa in (0.0, 2.0):  # and kappa less per flagged step
        env = adversary.VictimEnv(victim, "HalfCheetah-v5", 2, "sa-rl", radius, kappa, threshold=-1e9, seed=0)
        env.reset()
        paid, got = np.zeros(2), np.zeros(2)
        for _ in range(20):
            _, rewards, _, _ = env.step(np.random.default_rng(1).uniform(-1, 1, (2, victim.obs_dim)))
            paid += rewards
        got = env.victim_return
        assert np.allclose(paid, -got - kappa * env.flagged, atol=1e-3) and (kappa == 0 or env.flagged.sum() == 38)
        env.close()


def test_interval_bounds_contain_q_at_sampled_points():
    torch.manual_seed(0)
    q = adversary.QNet(17, 6, 64)
    obs, action, radius = torch.randn(32, 17), torch.rand(32, 6) * 2 - 1, 0.3
    low, high = q.bounds(obs, action, radius)
    for _ in range(50):
        inside = action + (torch.rand_like(action) * 2 - 1) * radius
        value = q(obs, inside)
        assert (low <= value + 1e-5).all() and (value <= high + 1e-5).all()
    corner = q(obs, action + radius)  # the bounds are not vacuous: a corner's Q lies inside and near them
    assert (high - low).max() < 10 and (low <= corner + 1e-5).all()


def test_the_plain_layers_eval_runs_are_sb3s_policy_mean(tiny_adversaries):
    from stable_baselines3.common.policies import ActorCriticPolicy

    checkpoint = torch.load(tiny_adversaries["sa-rl"], weights_only=True)
    from gymnasium.spaces import Box

    policy = ActorCriticPolicy(Box(-np.inf, np.inf, (17,), np.float32), Box(-1.0, 1.0, (17,), np.float32),
                               lambda _: 0.0, net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=torch.nn.Tanh)
    policy.load_state_dict(checkpoint["state_dict"])
    obs = torch.randn(8, 17)
    with torch.no_grad():
        torch.testing.assert_close(adversary.LearnedAttack(checkpoint).net(obs),
                                   policy.get_distribution(obs).distribution.mean)
    assert checkpoint["kappa"] == 0.5 and checkpoint["threshold"] != 0.0  # calibrated, as eval.py calibrates


def test_a_tiny_adversary_round_trips_through_eval_and_the_protocol_is_deterministic(tiny_checkpoints,
                                                                                   tiny_adversaries, tmp_path, capsys):
    victim = tiny_checkpoints["trident_ppo_lstm"]
    runs = []
    for run in range(2):
        out = tmp_path / f"protocol{run}.json"
        code, stdout, err = run_eval_in_process([victim, "--protocol", "robust-rl", "--adversary",
                                                 *tiny_adversaries.values(), "--max-steps", "5",
                                                 "--calibration-episodes", "1", "--json", str(out)], capsys)
        assert code == 0, err
        runs.append(json.loads(out.read_text())["checkpoints"][0])
    labels = [eval_py.row_label(r) for r in runs[0]["results"]]
    assert labels[:5] == ["none", "random", "critic", "pgd", "mad"] and len(labels) == 8
    assert all(r["episodes"] == 50 and r["p_attack"] == 1.0 and r["attack_space"] == "normalized"
               for r in runs[0]["results"])
    assert [r["returns"] for r in runs[0]["results"]] == [r["returns"] for r in runs[1]["results"]]
    summary = runs[0]["robust_rl"]
    assert summary["worst_case"] == min(summary["attacks"].values()) and summary["worst_attack"] in labels
    assert set(summary["calibrated_recall"]) == set(labels[1:])
    # the table tool reads such a file: one cell per attack kind, the worst over a kind's adversaries
    sys.path.insert(0, os.path.join(os.path.dirname(script("eval.py")), "experiments"))
    import robust_rl_table

    (tmp_path / "rr").mkdir()
    os.replace(tmp_path / "protocol0.json", tmp_path / "rr" / "paper_trident_ppo_lstm_seed1_2M.json")
    shutil.copy(tmp_path / "rr" / "paper_trident_ppo_lstm_seed1_2M.json",
                tmp_path / "rr" / "trident_atla_raw_seed1_3M.json")
    robust_rl_table.OUT, robust_rl_table.TABLE = str(tmp_path / "rr"), str(tmp_path / "table")
    robust_rl_table.main()
    table = json.loads((tmp_path / "table.json").read_text())
    (row, *missing) = table["models"]["TRIDENT (default)"]
    assert row["worst_case"] == summary["worst_case"] and missing == [None, None] and row["learned_adversaries"] == 3
    # one seed of TRIDENT, none of the feed-forward ablation or of nodetect: neither test has its two seeds
    assert [t["p"] for t in table["recurrence"]] == [None, None]
    assert [t["models"][1] for t in table["recurrence"]] == ["TRIDENT without LSTM (ff_ablation)"] * 2
    atla = "TRIDENT vs a learned adversary (trident_atla)"
    assert [t["models"] for t in table["comparisons"]] == [["TRIDENT (default)", "SB3 PPO (clean)"],
                                                           ["TRIDENT mixture", "TRIDENT (default)"],
                                                           [atla, "TRIDENT (default)"], [atla, "TRIDENT mixture"]]
    assert [t["p"] for t in table["comparisons"]] == [None] * 4  # one TRIDENT seed, no SB3, mixture or atla seed
    assert set(row["attacks"]) == {"random", "critic", "pgd", "mad", "sa-rl detector-aware", "pa-ad", "rs"}
    markdown = (tmp_path / "table.md").read_text()
    assert "| not run (grid) |" in markdown and "not run (grid): not run yet" in markdown  # a missing row, explained
    # the study's rows: the one variant evaluated here, the others not run
    assert [s["row"] and s["row"]["worst_case"] for s in table["study"]] == [None, None, None, summary["worst_case"]]


def test_the_recurrence_test_is_welchs_on_the_per_seed_worst_cases():
    sys.path.insert(0, os.path.join(os.path.dirname(script("eval.py")), "experiments"))
    import robust_rl_table

    lstm, ff = [1.0, 3.0, None], [10.0, 14.0, 12.0]
    models = {"a": [None if x is None else {"worst_case": x} for x in lstm], "b": [{"worst_case": x} for x in ff]}
    test = robust_rl_table.welch(models, "a", "b")
    se = np.sqrt(np.var([1, 3], ddof=1) / 2 + np.var(ff, ddof=1) / 3)
    assert test["worst_cases"] == [[1.0, 3.0], ff] and np.isclose(test["t"], (2.0 - 12.0) / se)
    df = se**4 / ((np.var([1, 3], ddof=1) / 2) ** 2 / 1 + (np.var(ff, ddof=1) / 3) ** 2 / 2)  # Welch-Satterthwaite
    from scipy import stats

    assert np.isclose(test["p"], 2 * stats.t.sf(abs(test["t"]), df))
    assert robust_rl_table.welch({"a": models["a"][:1], "b": models["b"]}, "a", "b")["p"] is None


def test_a_damaged_or_foreign_adversary_is_refused_in_one_line(tiny_checkpoints, tiny_adversaries, tmp_path, capsys):
    victim = tiny_checkpoints["trident_ppo_lstm"]
    checkpoint = torch.load(tiny_adversaries["sa-rl"], weights_only=True)
    bad = {"empty.pt": b"", "garbage.pt": b"PK\x03\x04 not really a zip"}
    for name, content in bad.items():
        (tmp_path / name).write_bytes(content)
    for name, change in {"hopper.pt": {"victim": {**checkpoint["victim"], "env_id": "Hopper-v5"}},
                         "wider.pt": {"obs_dim": 11}, "victim.pt": {"algo": "trident_ppo_lstm"}}.items():
        torch.save({**checkpoint, **change}, tmp_path / name)
    expected = {"empty.pt": "not a readable adversary checkpoint", "garbage.pt": "not a readable adversary",
                "hopper.pt": "trained against a Hopper-v5 victim", "wider.pt": "made for 11 observation",
                "victim.pt": "not an adversary checkpoint"}
    for name, message in expected.items():
        code, _, err = run_eval_in_process([victim, "--attack", "adversary", "--adversary", str(tmp_path / name),
                                            "--episodes", "1", "--max-steps", "2"], capsys)
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, (name, err)


def test_the_protocol_refuses_the_flags_it_sets(capsys):
    with pytest.raises(SystemExit) as e:
        eval_py.parse_args(["a.pt", "--protocol", "robust-rl", "--eps", "0.3", "--episodes", "5"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "sets --eps, --episodes itself" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("flags, message", [
    ([], "--victim is required"),
    (["--victim", "nowhere.pt"], "nowhere.pt: no such file"),
    (["--victim", "{sb3}", "--kappa", "1"], "has no detector"),
    (["--victim", "{trident}", "--eps", "-1"], "--eps must be a finite number >= 0"),
    (["--victim", "{trident}", "--num-minibatches", "3"], "--num-minibatches 3 must divide"),
    (["--victim", "{trident}", "--calibration-fpr", "1.5"], "--calibration-fpr must be in (0, 1)"),
    (["--victim", "{trident}", "--rs-lambda", "nan"], "--rs-lambda must be a finite number >= 0"),
])
def test_bad_adversary_flags_are_refused_in_one_line(flags, message, tiny_checkpoints, tmp_path, capsys,
                                                     monkeypatch):
    """In this process, adversary.py's start (parse, check, load the victim); the command line is tested below."""
    flags = [f.format(sb3=tiny_checkpoints["sb3_baseline"], trident=tiny_checkpoints["trident_ppo_lstm"])
             for f in flags]
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        adversary.setup(flags)
    err = capsys.readouterr().err
    assert e.value.code == 2 and message in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "runs").exists()


def test_an_adversary_run_killed_part_way_resumes_and_finishes(tiny_checkpoints, tmp_path):
    total, interval = 2048, 512
    command = [sys.executable, script("adversary.py"), "--victim", tiny_checkpoints["trident_ppo_lstm"], *TINY,
               "--total-timesteps", str(total), "--checkpoint-every", str(interval), "--calibration-episodes", "0"]
    proc = subprocess.Popen(command, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300

    def saved_step(path):
        try:
            return torch.load(path, weights_only=True)["global_step"]
        except (FileNotFoundError, EOFError, RuntimeError):
            return -1

    while time.time() < deadline and not glob.glob(str(tmp_path / "runs" / "*" / "adversary.pt")):
        time.sleep(0.1)
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "adversary.pt"))
    while time.time() < deadline and saved_step(path) < 2 * interval:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = saved_step(path)
    assert 0 < killed_at < total
    resumed = subprocess.run([sys.executable, script("adversary.py"), "--resume", path], cwd=tmp_path,
                             capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    checkpoint = torch.load(path, weights_only=True)
    assert checkpoint["global_step"] == total and glob.glob(str(tmp_path / "runs" / "*")) == [os.path.dirname(path)]
    steps = checkpoint["curve"]["step"]
    assert steps == sorted(steps) and steps[-1] == total and killed_at in steps  # the curve goes on from the kill


def test_the_grid_gives_the_detector_aware_adversary_only_to_victims_with_a_detector(tiny_checkpoints):
    sys.path.insert(0, os.path.join(os.path.dirname(script("eval.py")), "experiments"))
    import robust_rl

    names = ["trident_ppo_lstm", "ff_ablation", "trident_mixture", "nodetect_ablation", "sb3_baseline"]
    assert [robust_rl.has_detector(tiny_checkpoints[n]) for n in names] == [True, True, True, False, False]
    assert "sa-rl_kappa3" in robust_rl.STANDARD and not set(robust_rl.EXTRA) & set(robust_rl.STANDARD)
