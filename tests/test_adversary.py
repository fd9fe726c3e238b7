"""The learned attacks (adversary.py) and the robust-RL protocol (eval.py --protocol robust-rl), on the real envs."""
import glob
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from conftest import run_eval_in_process, script

import adversary
import attacks
import episodes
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
        (paths[kind],) = adversary.main(*adversary.setup(["--victim", victim, "--kind", kind, *TINY,
                                                          "--total-timesteps", "256", *extra, "--output-dir", out]))
        assert os.path.isfile(os.path.join(os.path.dirname(paths[kind]), "curve.png"))
    torch.set_num_threads(1)
    return paths


def victim_and_state(checkpoint, lanes=4):
    victim, _ = episodes.load(checkpoint)
    obs = torch.as_tensor(np.random.default_rng(0).normal(size=(lanes, victim.obs_dim)), dtype=torch.float32)
    return victim, obs, victim.zero_state(lanes), torch.ones(lanes)


@pytest.mark.parametrize("kind", ["random", "critic", "pgd", "mad", "sa-rl", "pa-ad", "rs"])
def test_each_protocol_attack_stays_in_the_normalized_eps_ball(kind, tiny_checkpoints, tiny_adversaries):
    victim, obs, state, start = victim_and_state(tiny_checkpoints["trident_ppo_lstm"])
    radius, _ = attacks.attack_scale(victim, 0.15, None, "normalized")
    learned = attacks.load_adversary(tiny_adversaries[kind])[0] if kind in attacks.KINDS else None
    seen = attacks.attack_observation("adversary" if learned else kind, victim, obs, state, start, radius,
                                      adversary=learned)
    in_normalized_units = (seen - obs) / torch.sqrt(victim.obs_var + 1e-8)
    assert in_normalized_units.abs().max() <= 0.15 * (1 + 1e-5) and (seen != obs).any()


def members(**per_config):
    """VictimEnvs' members: one dict per configuration, kappa 0 and sampled victim actions unless given."""
    count = max(len(v) for v in per_config.values())
    return [{"kappa": 0.0, "victim_actions": "sample", "seed": 0,
             **{name: values[k] for name, values in per_config.items()}} for k in range(count)]


def victim_envs(victim, kappas, threshold=0.0, n=2, episode=7, eps=0.15, kind="sa-rl", env_step="auto"):
    generators = [torch.Generator().manual_seed(3) for _ in kappas]  # the same draws: the same episodes
    return adversary.VictimEnvs(victim, "HalfCheetah-v5", kind, adversary.normalized_ball(victim, eps),
                                members(kappa=kappas, seed=[3] * len(kappas)), threshold, generators, n, episode,
                                env_step)


@pytest.mark.parametrize("kind", ["sa-rl", "pa-ad"])
def test_the_batched_cheetah_step_gives_gymnasium_s_numbers_to_the_bit(kind, tiny_checkpoints):
    """The adversaries' envs stepped all at once (step_cheetahs) and each by its own env.step, through two episode
    ends: the same observations, rewards, dones, cuts and final observations, to the bit."""
    victim, _, _, _ = victim_and_state(tiny_checkpoints["trident_ppo_lstm"])
    runs = []
    for env_step in ["auto", "gymnasium"]:
        envs = victim_envs(victim, [0.0, 1.0], threshold=-1e9, episode=5, kind=kind, env_step=env_step)
        assert envs.batched == (env_step == "auto")
        rng, out = np.random.default_rng(2), [envs.reset()]
        width = victim.obs_dim if kind == "sa-rl" else victim.act_dim
        for _ in range(10):  # two episodes of 5
            out += envs.step(torch.as_tensor(rng.uniform(-1.5, 1.5, (2, 2, width)), dtype=torch.float32))
        runs.append(out)
        envs.close()
    assert runs[1][-3].all()  # the second episode ended at the last step
    for batched, gymnasium in zip(*runs):
        assert torch.equal(batched, gymnasium)


def test_the_batched_step_is_not_used_where_it_would_differ(monkeypatch, tiny_checkpoints):
    """Another env, or a batched step one ulp off gymnasium's reward: the check at start refuses it."""
    assert not adversary.cheetah_step_agrees("Hopper-v5")
    step = adversary.step_cheetahs
    monkeypatch.setattr(adversary, "step_cheetahs", lambda envs, actions, obs: np.nextafter(step(envs, actions, obs),
                                                                                            np.inf))
    assert not adversary.cheetah_step_agrees("HalfCheetah-v5")
    victim, _, _, _ = victim_and_state(tiny_checkpoints["trident_ppo_lstm"])
    assert not victim_envs(victim, [0.0]).batched


def test_the_adversarys_reward_is_minus_the_victims_env_reward(tiny_checkpoints):
    """Replayed on separate envs with the victim's recorded actions, through two episode ends: the adversary is paid
    minus the env's reward, and kappa less at each flagged step (a threshold that flags every step it can)."""
    import gymnasium as gym

    victim, _, _, _ = victim_and_state(tiny_checkpoints["trident_ppo_lstm"])
    kappas, n, episode = [0.0, 2.0], 2, 7
    envs = victim_envs(victim, kappas, threshold=-1e9, n=n, episode=episode)
    obs = envs.reset()
    replay = [gym.make("HalfCheetah-v5").unwrapped for _ in range(len(kappas) * n)]
    replay_obs = [env.reset(seed=seed)[0] for env, seed in zip(replay, envs.seeds)]
    rng = np.random.default_rng(1)
    for step in range(2 * episode + 3):
        torch.testing.assert_close(obs.reshape(len(replay), -1), victim.normalize(
            torch.as_tensor(np.stack(replay_obs), dtype=torch.float32)))
        obs, rewards, dones, cut, _ = envs.step(torch.as_tensor(rng.uniform(-1, 1, (2, n, victim.obs_dim)),
                                                                dtype=torch.float32))
        for j, env in enumerate(replay):
            replay_obs[j], reward, _, _, _ = env.step(np.clip(envs.victim_action[j].numpy(), -1, 1))
            first_step = step % episode == 0  # no Phi_{t-1} yet: never flagged
            expected = -reward - kappas[j // n] * (not first_step)
            assert rewards.flatten()[j].item() == pytest.approx(expected, abs=1e-3), (step, j)
            if (step + 1) % episode == 0:  # the time limit ends the episode, and the env starts the next one
                assert dones.flatten()[j] and cut.flatten()[j]
                replay_obs[j], _ = env.reset()
            else:
                assert not dones.flatten()[j]
    assert [len(f) for f in envs.finished] == [2 * n, 2 * n]
    envs.close()


def test_the_victims_lstm_state_resets_where_an_episode_starts(tiny_checkpoints):
    """Episodes of 3 steps inside the vectorized env: the victim's features at every step are those of its own
    step_lstm run env by env from a zero state at each episode start (carried over, they differ)."""
    victim, _, _, _ = victim_and_state(tiny_checkpoints["trident_ppo_lstm"])
    envs = victim_envs(victim, [0.0, 0.0], n=2, episode=3)
    envs.reset()
    seen, features = [], []
    for _ in range(8):
        envs.step(torch.rand(2, 2, victim.obs_dim) * 2 - 1)
        seen.append(envs.seen_norm.clone())
        features.append(envs.features.clone())
    carried_differs = False
    for j in range(4):
        state = victim.zero_state(1)
        for t in range(8):
            start = torch.ones(1) if t % 3 == 0 else torch.zeros(1)
            carried = victim.step_lstm(seen[t][j:j + 1], state, torch.zeros(1))[0]
            expected, state = victim.step_lstm(seen[t][j:j + 1], state, start)
            torch.testing.assert_close(features[t][j:j + 1], expected)
            carried_differs |= t % 3 == 0 and t > 0 and not torch.allclose(carried, expected, atol=1e-4)
    assert carried_differs  # the reset matters: without it the features would differ
    envs.close()


def test_kappa_penalizes_exactly_the_steps_the_detector_flags_at_its_calibrated_threshold(tiny_checkpoints):
    """Two members on the same episodes and actions, kappa 0 and 3: their rewards differ by 3 exactly where the
    detector's logit on what the victim saw is above the threshold eval.py calibrates (1% FPR), after a step of the
    same episode."""
    victim, _, _, _ = victim_and_state(tiny_checkpoints["trident_ppo_lstm"])
    args = SimpleNamespace(calibration_episodes=2, calibration_fpr=0.01)
    threshold = adversary.calibrated_threshold(victim, "HalfCheetah-v5", args)
    assert threshold == episodes.calibrate(victim, "HalfCheetah-v5", 2, 2_000_000, 0.01, progress=False)
    envs = victim_envs(victim, [0.0, 3.0], threshold=threshold, n=2, episode=6, eps=1.0)
    envs.reset()
    flagged_steps = scored_steps = 0
    rng = np.random.default_rng(0)
    for step in range(14):
        prev = envs.features
        action = torch.as_tensor(rng.uniform(-1, 1, (1, 2, victim.obs_dim)), dtype=torch.float32).expand(2, 2, -1)
        _, rewards, _, _, _ = envs.step(action)
        if prev is None:
            expected = torch.zeros(4, dtype=torch.bool)
        else:
            expected = (victim.detect(prev, envs.seen_norm)[2] > threshold) & torch.tensor([step % 6 != 0] * 4)
        penalty = rewards[0] - rewards[1]  # (n,): member 1's minus member 0's, on the same steps
        torch.testing.assert_close(penalty, 3.0 * expected[2:].float(), atol=1e-4, rtol=0)
        flagged_steps, scored_steps = flagged_steps + int(expected[2:].sum()), scored_steps + (step % 6 != 0) * 2
    assert 0 < flagged_steps < scored_steps  # both kinds of step occurred
    envs.close()


def test_an_adversary_trained_as_one_of_k_has_the_weights_it_has_alone(tiny_checkpoints, tmp_path):
    """Member lr 1e-3 of a run of K = 2 against the same member trained alone with the same seed: the same weights
    up to float rounding (the victim's forward and the matmuls are batched differently), and not the other
    member's."""
    victim = tiny_checkpoints["trident_ppo_lstm"]
    flags = ["--victim", victim, *TINY, "--total-timesteps", "256", "--calibration-episodes", "0",
             "--max-episode-steps", "40", "--checkpoint-every", "0"]
    together = adversary.main(*adversary.setup([*flags, "--learning-rate", "3e-3", "1e-3", "--victim-actions",
                                                "mean", "--output-dir", str(tmp_path / "k2")]))
    (alone,) = adversary.main(*adversary.setup([*flags, "--learning-rate", "1e-3", "--victim-actions", "mean",
                                                "--output-dir", str(tmp_path / "k1")]))
    assert [os.path.basename(os.path.dirname(p)) for p in together] == ["lr3e-3", "lr1e-3"]
    weights = [torch.load(p, weights_only=True)["state_dict"] for p in (*together, alone)]
    start = adversary.StackedPolicies(17, 17, 64, 0.0, [torch.Generator().manual_seed(1)]).state_dict(0)
    for name in weights[2]:
        torch.testing.assert_close(weights[1][name], weights[2][name], atol=1e-5, rtol=1e-4)
    moved = [name for name in weights[2] if not torch.allclose(weights[2][name], start[name])]
    assert moved and any(not torch.allclose(weights[0][name], weights[2][name], atol=1e-4) for name in moved)
    curves = [torch.load(p, weights_only=True)["curve"] for p in (together[1], alone)]
    assert curves[0]["victim_return"] == pytest.approx(curves[1]["victim_return"], rel=1e-4)


def test_an_adversary_started_with_init_begins_at_the_co_trained_adversarys_weights(tiny_checkpoints,
                                                                                     tiny_adversaries, tmp_path,
                                                                                     capsys):
    """--init with trident_atla.py's co-trained adversary: at a learning rate too small to move them, both members
    end with its weights, not a fresh initialization's; a file of another kind is refused in one line."""
    victim = tiny_checkpoints["trident_atla"]
    co_trained = os.path.join(os.path.dirname(victim), "adversary.pt")
    flags = ["--victim", victim, *TINY, "--total-timesteps", "128", "--calibration-episodes", "0",
             "--checkpoint-every", "0", "--output-dir", str(tmp_path)]
    paths = adversary.main(*adversary.setup([*flags, "--init", co_trained, "--learning-rate", "1e-12", "1e-11"]))
    given = torch.load(co_trained, weights_only=True)["state_dict"]
    fresh = adversary.StackedPolicies(17, 17, 64, 0.0, [torch.Generator().manual_seed(1)]).state_dict(0)
    for path in paths:
        weights = torch.load(path, weights_only=True)["state_dict"]
        for name in given:
            torch.testing.assert_close(weights[name], given[name], atol=1e-6, rtol=0)
        assert any(not torch.allclose(weights[n], fresh[n], atol=1e-3) for n in given)
    with pytest.raises(SystemExit) as e:
        adversary.setup([*flags, "--init", tiny_adversaries["pa-ad"]])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "a pa-ad adversary of obs_dim 17, out_dim 6" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_pa_ads_fgsm_step_turns_the_victims_action_toward_the_direction(tiny_checkpoints):
    """PA-AD's actor maximises cos(change, d) + |change| (the published MuJoCo code has the sign flipped): the
    change it causes points along d, and more so than the opposite step's."""
    victim, obs, state, start = victim_and_state(tiny_checkpoints["trident_ppo_lstm"], lanes=64)
    radius = adversary.normalized_ball(victim, 0.15)
    direction = torch.randn(64, victim.act_dim, generator=torch.Generator().manual_seed(0))
    noise = torch.rand(64, victim.obs_dim, generator=torch.Generator().manual_seed(1)) * 2 - 1
    delta = attacks.pa_ad_delta(victim, obs, state, start, radius, direction, noise)
    assert (delta.abs() <= radius * (1 + 1e-6)).all()
    with torch.no_grad():
        clean = attacks.victim_mean_action(victim, obs, state, start)
        change = [attacks.victim_mean_action(victim, obs + d, state, start) - clean for d in (delta, -delta)]
        cos = [torch.nn.functional.cosine_similarity(c, direction, dim=-1) for c in change]
    assert cos[0].mean() > 0.3 and (cos[0] > cos[1]).float().mean() > 0.9


def test_robust_sarsa_pairs_each_step_with_the_next_step_of_the_same_env():
    """Observation 100 t + i for env i at step t: every pair (s, s') is (100 t + i, 100 (t + 1) + i), and a
    time-limit cut is left out (the reference code's flattened shift pairs one env's last step with another's)."""
    T, n = 5, 3
    obs_b = (100 * torch.arange(T + 1)[:, None] + torch.arange(n)[None, :]).float()[..., None].expand(T + 1, n, 2)
    act_b = obs_b[..., :1] + 0.5
    rew_b, terminal_b, cut_b = torch.ones(T, n), torch.zeros(T, n), torch.zeros(T, n)
    cut_b[2, 1] = 1.0
    s, a, r, s_next, a_next, not_done, valid = adversary.sarsa_pairs(obs_b, act_b, rew_b, terminal_b, cut_b, 0.99)
    assert (s_next[:, 0] == s[:, 0] + 100).all() and (a_next[:, 0] == a[:, 0] + 100).all()
    assert s.shape == (T * n, 2) and r == pytest.approx(torch.full((T * n,), 0.01))
    assert valid.tolist() == [0.0 if row == 2 * n + 1 else 1.0 for row in range(T * n)]


def test_a_runs_members_are_the_cross_product_of_the_per_configuration_flags():
    args = adversary.Args(victim="v.pt", learning_rate=[1e-3, 3e-3], victim_actions=["sample", "mean"],
                          kappa=[0.0, 3.0])
    members = adversary.configurations(args)
    assert [label for label, _ in members][:3] == ["lr1e-3_sample_kappa0", "lr1e-3_sample_kappa3",
                                                  "lr1e-3_mean_kappa0"]
    assert len(members) == 8 and all(m["value_learning_rate"] == m["learning_rate"] for _, m in members)
    assert [label for label, _ in adversary.configurations(adversary.Args(victim="v.pt"))] == [""]


def test_interval_bounds_contain_q_at_sampled_points():
    torch.manual_seed(0)
    q = attacks.QNet(17, 6, 64)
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
        torch.testing.assert_close(attacks.LearnedAttack(checkpoint).net(obs),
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
    os.replace(tmp_path / "protocol0.json", tmp_path / "rr" / "trident_ppo_lstm_seed1_2M.json")
    shutil.copy(tmp_path / "rr" / "trident_ppo_lstm_seed1_2M.json",
                tmp_path / "rr" / "trident_atla_raw_seed1_3M.json")
    robust_rl_table.OUT, robust_rl_table.TABLE = str(tmp_path / "rr"), str(tmp_path / "table")
    robust_rl_table.main()
    table = json.loads((tmp_path / "table.json").read_text())
    (row, *missing) = table["models"]["TRIDENT (default)"]
    assert row["worst_case"] == summary["worst_case"] and missing == [None, None] and row["learned_adversaries"] == 3
    # one seed of TRIDENT, none of the feed-forward ablation or of nodetect: neither test has its two seeds
    assert [t["p"] for t in table["recurrence"]] == [None, None]
    assert [t["models"][1] for t in table["recurrence"]] == ["TRIDENT without LSTM (ff_ablation)"] * 2
    atla = "TRIDENT vs a learned adversary (trident_atla at fc153b9)"
    assert [t["models"] for t in table["comparisons"]] == [["TRIDENT (default)", "SB3 PPO (clean)"],
                                                           ["TRIDENT mixture", "TRIDENT (default)"],
                                                           [atla, "TRIDENT (default)"], [atla, "TRIDENT mixture"]]
    assert [t["p"] for t in table["comparisons"]] == [None] * 4  # one TRIDENT seed, no SB3, mixture or atla seed
    assert set(row["attacks"]) == {"random", "critic", "pgd", "mad", "sa-rl detector-aware", "pa-ad", "rs"}
    markdown = (tmp_path / "table.md").read_text()
    assert "| not run (grid) |" in markdown and "not run (grid): not run yet" in markdown  # a missing row, explained
    # the study's rows: the one variant evaluated here, the others not run
    assert [s["row"] and s["row"]["worst_case"] for s in table["study"]] == [None, None, None, summary["worst_case"]]
    # the picture is drawn from the JSON: the blind worst case leaves the detector-aware adversary out
    assert (tmp_path / "table.png").stat().st_size > 10000
    blind = min(a["mean"] for name, a in row["attacks"].items() if name != "sa-rl detector-aware")
    assert robust_rl_table.blind_worst_case(row) == blind >= row["worst_case"]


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


def test_an_adversary_row_runs_at_the_adversarys_own_eps_and_units(tiny_checkpoints, tiny_adversaries, tmp_path,
                                                                    capsys):
    """Outside the protocol too: the tiny TRIDENT trained at raw eps 0.15 on 30% of steps, its adversary at 0.15
    normalized on every step; the row is the adversary's, and a flag that contradicts it is refused in one line."""
    victim, path = tiny_checkpoints["trident_ppo_lstm"], tiny_adversaries["sa-rl"]
    assert torch.load(victim, weights_only=True)["args"]["attack_space"] == "raw"
    out = tmp_path / "row.json"
    code, _, err = run_eval_in_process([victim, "--attack", "fgsm", "adversary", "--adversary", path, "--episodes", "2",
                                        "--max-steps", "3", "--calibration-episodes", "0", "--json", str(out)], capsys)
    assert code == 0, err
    fgsm, learned = json.loads(out.read_text())["checkpoints"][0]["results"]
    assert (fgsm["attack_space"], fgsm["p_attack"]) == ("raw", 0.3)  # the victim's own training setting
    assert (learned["eps"], learned["attack_space"], learned["p_attack"]) == (0.15, "normalized", 1.0)
    for flags, message in [(["--eps", "0.3"], "trained at eps 0.15, not --eps 0.3"),
                           (["--attack-space", "raw"], "trained in normalized units"),
                           (["--p-attack", "0.3"], "trained with every step attacked")]:
        code, _, err = run_eval_in_process([victim, "--attack", "adversary", "--adversary", path, "--episodes", "1",
                                            *flags], capsys)
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err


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
    (["--victim", "{trident}", "--learning-rate", "1e-3", "1e-3"], "--learning-rate gives a value twice"),
    (["--victim", "{trident}", "--learning-rate", "0", "1e-3"], "--learning-rate must be a finite number > 0"),
    (["--victim", "{trident}", "--kind", "rs", "--seed", "1", "2"], "--kind rs trains one Q-function per run"),
    (["--victim", "{trident}", "--value-learning-rate", "-1"], "--value-learning-rate must be finite numbers > 0"),
    (["--victim", "{trident}", "--init", "nowhere.pt"], "--init nowhere.pt: not an adversary.pt"),
    (["--victim", "{trident}", "--init", "{trident}"], "not an adversary.pt that adversary.py or trident_atla.py"),
    (["--victim", "{trident}", "--kind", "rs", "--init", "{trident}"], "--init: rs trains a Q-function"),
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
    """A run of two members killed after a checkpoint: --resume with either member's file finishes both, each curve
    going on from the kill."""
    total, interval = 2048, 512
    command = [sys.executable, script("adversary.py"), "--victim", tiny_checkpoints["trident_ppo_lstm"], *TINY,
               "--total-timesteps", str(total), "--checkpoint-every", str(interval), "--calibration-episodes", "0",
               "--learning-rate", "3e-4", "1e-3"]
    killed_log = tmp_path / "killed.log"
    with open(killed_log, "w") as log:
        proc = subprocess.Popen(command, cwd=tmp_path, stdout=log, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300

    def saved_step(path):
        try:
            return torch.load(path, weights_only=True)["global_step"]
        except (FileNotFoundError, EOFError, RuntimeError):
            return -1

    while time.time() < deadline and len(glob.glob(str(tmp_path / "runs" / "*" / "*" / "adversary.pt"))) < 2:
        time.sleep(0.1)
    paths = sorted(glob.glob(str(tmp_path / "runs" / "*" / "*" / "adversary.pt")))
    run_state = tmp_path / "runs" / os.listdir(tmp_path / "runs")[0] / "run.pt"
    while time.time() < deadline and saved_step(run_state) < 2 * interval:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_at = saved_step(run_state)
    assert 0 < killed_at < total
    resumed = subprocess.run([sys.executable, script("adversary.py"), "--resume", paths[1]], cwd=tmp_path,
                             capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert len(os.listdir(tmp_path / "runs")) == 1  # in its own folder
    for path in paths:
        checkpoint = torch.load(path, weights_only=True)
        assert checkpoint["global_step"] == total
        steps = checkpoint["curve"]["step"]
        assert steps == sorted(steps) and steps[-1] == total and killed_at in steps  # the curve goes on from the kill
        assert len(steps) == len(set(steps)) == total // 128
    # the cost: the killed segment's seconds up to its last checkpoint line count, beside the resumed one's
    sys.path.insert(0, os.path.join(os.path.dirname(script("eval.py")), "experiments"))
    import robust_rl_table

    so_far = [float(x) for x in re.findall(r"steps in ([0-9.]+) s so far", killed_log.read_text())]
    closing = [float(x) for x in re.findall(r"steps in ([0-9.]+) s: SPS", resumed.stdout)]
    assert so_far and len(closing) == 1 and "segment from step" in resumed.stdout
    assert so_far[-1] > 0 and robust_rl_table.training_seconds(killed_log.read_text() + resumed.stdout) == \
        pytest.approx(so_far[-1] + closing[0])


def test_a_group_logs_cost_counts_closed_cut_and_recovered_segments_once_each():
    sys.path.insert(0, os.path.join(os.path.dirname(script("eval.py")), "experiments"))
    import robust_rl_table

    old_format = "a: step 1000 victim return 5.0\n24 adversaries, 24000 steps in 100.0 s: SPS 240\n"
    cut = "segment from step 0: 2 adversaries\ncheckpoint at step 512: 1024 steps in 7.0 s so far\n" \
          "checkpoint at step 1024: 2048 steps in 15.0 s so far\n"
    closed = "segment from step 1024: 2 adversaries\ncheckpoint at step 1536: 1024 steps in 6.0 s so far\n" \
             "2 adversaries, 2048 steps in 13.0 s: SPS 157\n"
    recovered = "segment cut by a stop after 40.0 s at step 900 (recovered from its tensorboard event times)\n"
    assert robust_rl_table.training_seconds(old_format) == 100.0
    assert robust_rl_table.training_seconds(cut + closed) == 15.0 + 13.0  # not 7, not 6
    assert robust_rl_table.training_seconds(old_format + recovered + cut + closed + cut) == 100 + 40 + 28 + 15


def test_the_grid_gives_the_detector_aware_adversaries_only_to_victims_with_a_detector(tiny_checkpoints):
    sys.path.insert(0, os.path.join(os.path.dirname(script("eval.py")), "experiments"))
    import robust_rl

    names = ["trident_ppo_lstm", "ff_ablation", "trident_mixture", "nodetect_ablation", "sb3_baseline"]
    kinds = [robust_rl.victim_kind(tiny_checkpoints[n]) for n in names]
    assert kinds == [("recurrent", True), ("feed-forward", True), ("recurrent", True), ("recurrent", False),
                     ("feed-forward", False)]
    for name, (_, detector) in zip(names, kinds):
        reduced = robust_rl.grid("reduced", tiny_checkpoints[name])
        assert ("sa-rl_kappa3" in reduced) == detector
        even = {group: robust_rl.members(group, flags) for group, flags in
                robust_rl.grid("even", tiny_checkpoints[name]).items()}
        below = next(group for group in even if group.startswith("sa-rl_lr"))
        blind = [c for c in even["sa-rl"] + even[below] if "kappa3" not in c]
        assert len(blind) == 16 and len(even["sa-rl"]) == (24 if detector else 12) and len(even["pa-ad"]) == 4
        assert len(even[below]) == (8 if detector else 4) and below in ("sa-rl_lr3e-4", "sa-rl_lr1e-4")
    # the reduced grid keeps the committed adversaries' names: a group's members are named as they were
    assert robust_rl.members("sa-rl", robust_rl.REDUCED["sa-rl"]) == ["sa-rl_lr3e-4", "sa-rl_lr3e-4_mean",
                                                                      "sa-rl_lr1e-3", "sa-rl_lr1e-3_mean"]
    assert all(os.path.isfile(robust_rl.adversary_path(f"sb3_baseline_seed1_1M.pt", c))
               for c in robust_rl.members("sa-rl", robust_rl.REDUCED["sa-rl"]))


def test_the_grid_trains_a_group_as_one_process_and_writes_each_adversary(tiny_checkpoints, tmp_path, monkeypatch):
    sys.path.insert(0, os.path.join(os.path.dirname(script("eval.py")), "experiments"))
    import robust_rl

    tiny = [*TINY, "--total-timesteps", "256", "--calibration-episodes", "0"]
    monkeypatch.setitem(robust_rl.FOLDERS, "reduced", str(tmp_path / "out"))
    monkeypatch.setattr(robust_rl, "RUNS", str(tmp_path / "runs"))
    monkeypatch.setattr(robust_rl, "grid", lambda name, victim: {
        "sa-rl": ["--kind", "sa-rl", "--learning-rate", "3e-4", "1e-3", "--victim-actions", "sample", "mean", *tiny],
        "rs_e0.1_l1": ["--kind", "rs", "--rs-iterations", "1", "--num-steps", "32", *tiny]})
    victim = tiny_checkpoints["sb3_baseline"]
    robust_rl.train([victim], "reduced", None, jobs=2)
    written = sorted(os.path.basename(p) for p in glob.glob(str(tmp_path / "out" / "adversaries" / "*")))
    name = robust_rl.victim_name(victim)
    configs = ["rs_e0.1_l1", "sa-rl_lr1e-3", "sa-rl_lr1e-3_mean", "sa-rl_lr3e-4", "sa-rl_lr3e-4_mean"]
    assert written == sorted([f"{name}__{c}.{ext}" for c in configs for ext in ("pt", "png")] +
                             [f"{name}__sa-rl.log", f"{name}__rs_e0.1_l1.log"])
    for config in configs:
        checkpoint = torch.load(robust_rl.adversary_path(victim, config, str(tmp_path / "out")), weights_only=True)
        assert checkpoint["resume"] is None and checkpoint["global_step"] >= (256 if config.startswith("sa") else 1)
    mean = torch.load(robust_rl.adversary_path(victim, "sa-rl_lr1e-3_mean", str(tmp_path / "out")), weights_only=True)
    assert (mean["args"]["learning_rate"], mean["args"]["victim_actions"]) == (1e-3, "mean")
    assert len(os.listdir(tmp_path / "runs" / "reduced" / f"{name}__sa-rl")) == 1  # one process for the group


def test_still_falling_compares_the_last_tenth_of_steps_with_the_tenth_before():
    sys.path.insert(0, os.path.join(os.path.dirname(script("eval.py")), "experiments"))
    import robust_rl

    steps = list(range(1, 101))
    flat = {"step": steps, "victim_return": [1000.0] * 100}
    falling = {"step": steps, "victim_return": [1000.0] * 90 + [900.0] * 10}  # 100 below: 10% of a natural 1000
    rising = {"step": steps, "victim_return": [900.0] * 90 + [1000.0] * 10}
    gaps = {"step": steps, "victim_return": [1000.0] * 85 + [None] * 5 + [960.0] * 10}  # updates with no episode
    assert robust_rl.still_falling(flat, 1000.0) == (False, 0.0)
    assert robust_rl.still_falling(falling, 1000.0) == (True, 100.0)
    assert robust_rl.still_falling(falling, 3000.0)[0] is False  # 100 is under 5% of 3000
    assert robust_rl.still_falling(rising, 1000.0)[0] is False
    assert robust_rl.still_falling(gaps, 1000.0) == (False, 40.0)  # 40 is under 50


def test_the_even_table_marks_still_falling_adversaries_and_keeps_the_detector_aware_one_out_of_the_blind_worst(
        tmp_path, monkeypatch):
    sys.path.insert(0, os.path.join(os.path.dirname(script("eval.py")), "experiments"))
    import robust_rl_table

    folder, steps = tmp_path / "even", list(range(1, 101))
    (folder / "adversaries").mkdir(parents=True)
    curves = {"sa-rl_lr1e-3": [1000.0] * 90 + [500.0] * 10, "sa-rl_lr1e-3_kappa3": [1000.0] * 100,  # falling, flat
              "pa-ad_lr3e-4": [1000.0] * 100}
    for config, returns in curves.items():
        torch.save({"curve": {"step": steps, "victim_return": returns}}, folder / "adversaries" / f"v__{config}.pt")

    def row(attack, mean, std, config=None, kind=None, kappa=0.0):
        adversary = config and {"path": f"/elsewhere/v__{config}.pt", "kind": kind, "kappa": kappa,
                                "global_step": 100}
        return {"attack": attack, "mean": mean, "std": std, "episodes": 50, "worst": mean - 1, "adversary": adversary,
                "detection": {"calibrated": {"recall": 0.5}}}

    results = [row("none", 6000.0, 100.0), row("random", 5000.0, 50.0),
               row("adversary", 2000.0, 700.0, "sa-rl_lr1e-3", "sa-rl"),
               row("adversary", 1500.0, 70.0, "sa-rl_lr1e-3_kappa3", "sa-rl", 3.0),
               row("adversary", 3000.0, 10.0, "pa-ad_lr3e-4", "pa-ad")]
    (folder / "v.json").write_text(json.dumps({"checkpoints": [{"path": "v.pt", "calibrated_threshold": 0.1,
                                                                 "results": results}]}))
    built = robust_rl_table.even_row("v", str(folder))
    assert built["blind_worst_case"] == 2000.0 and built["blind_worst_attack"] == "sa-rl"
    assert built["worst_case"] == 1500.0 and built["worst_attack"] == "sa-rl detector-aware"
    assert built["attacks"]["sa-rl"]["se"] == pytest.approx(700.0 / np.sqrt(49)) and built["natural_se"] == \
        pytest.approx(100.0 / np.sqrt(49))  # numpy's population std over 50 episodes, so sqrt(n - 1)
    assert built["still_falling"] == ["sa-rl_lr1e-3"] and built["attacks"]["sa-rl"]["still_falling"]
    assert built["blind_adversaries"] == 2 and built["learned_adversaries"] == 3
    # the whole table: the row under its model, the others not run, the picture drawn from the JSON
    monkeypatch.setattr(robust_rl_table, "EVEN", str(folder))
    monkeypatch.setattr(robust_rl_table, "EVEN_TABLE", str(tmp_path / "table"))
    monkeypatch.setitem(robust_rl_table.EVEN_MODELS, "TRIDENT (default)", ["v", "absent", "absent"])
    robust_rl_table.even_main()
    markdown = (tmp_path / "table.md").read_text()
    assert "| TRIDENT (default) | 1 | 6000 ± 14 |" in markdown and "2000 ± 100 (still falling)" in markdown
    assert "| TRIDENT (default) | 2 | not run |" in markdown and "**2000** (sa-rl_lr1e-3)" in markdown
    assert (tmp_path / "table.png").stat().st_size > 10000
    os.remove(folder / "adversaries" / "v__pa-ad_lr3e-4.pt")  # an evaluated adversary gone: one line, not a traceback
    with pytest.raises(SystemExit, match="names pa-ad_lr3e-4, but .* is missing"):
        robust_rl_table.even_row("v", str(folder))


def test_the_even_grid_trains_a_still_falling_group_on_from_where_it_stopped(tiny_checkpoints, tmp_path, monkeypatch,
                                                                              capsys):
    sys.path.insert(0, os.path.join(os.path.dirname(script("eval.py")), "experiments"))
    import robust_rl

    tiny = [*TINY, "--total-timesteps", "256", "--calibration-episodes", "0"]
    monkeypatch.setitem(robust_rl.FOLDERS, "even", str(tmp_path / "out"))
    monkeypatch.setattr(robust_rl, "RUNS", str(tmp_path / "runs"))
    monkeypatch.setattr(robust_rl, "TRAIN_ON", 512)
    monkeypatch.setattr(robust_rl, "natural_return", lambda victim, folder: 1000.0)
    checked = []
    monkeypatch.setattr(robust_rl, "still_falling", lambda curve, natural: checked.append(curve["step"][-1]) or
                        (True, 100.0))
    monkeypatch.setattr(robust_rl, "grid", lambda name, victim: {
        "sa-rl": ["--kind", "sa-rl", "--learning-rate", "3e-4", "1e-3", *tiny]})
    victim = tiny_checkpoints["sb3_baseline"]
    robust_rl.train([victim], "even", None, jobs=1)
    assert "train on" in capsys.readouterr().out and checked == [256, 256]  # once, at 256; not again at 512
    runs = os.listdir(tmp_path / "runs" / "even" / f"{robust_rl.victim_name(victim)}__sa-rl")
    assert len(runs) == 1  # trained on in its own run folder
    for config in ("sa-rl_lr3e-4", "sa-rl_lr1e-3"):
        checkpoint = torch.load(robust_rl.adversary_path(victim, config, str(tmp_path / "out")), weights_only=True)
        assert checkpoint["global_step"] == 512 and checkpoint["args"]["total_timesteps"] == 512
        assert checkpoint["curve"]["step"] == [128, 256, 384, 512] and checkpoint["resume"] is None
    (member,) = glob.glob(str(tmp_path / "runs" / "even" / "*" / "*" / "lr1e-3" / "adversary.pt"))
    with pytest.raises(SystemExit) as e:
        adversary.setup(["--resume", member, "--total-timesteps", "256"])
    assert e.value.code == 2
