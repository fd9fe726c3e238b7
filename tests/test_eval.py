import json
import os
import sys

import numpy as np
import pytest
import torch

from conftest import run_eval_in_process, run_in_process, script
import attacks
import episodes
import eval as eval_py
from attacks import attack_observation, attack_scale
from episodes import detection_metrics, run_episodes
from trident_ppo_lstm import Agent, fgsm_attack

OBS_DIM, ACT_DIM, B, EPS = 17, 6, 8, 0.15
run_eval = run_eval_in_process  # eval.py's main in this process: (exit code, stdout, stderr)


# ---- metrics against hand-computed cases ----

def test_detection_metrics_hand_computed():
    labels = [0, 0, 1, 1, 0, 1]
    logits = [-2.0, 0.4, 0.8, -0.4, -1.4, 2.2]  # flags (logit > 0): 0 1 1 0 0 1 -> tp 2, fp 1, tn 2, fn 1
    m = detection_metrics(labels, logits)
    assert (m["tp"], m["fp"], m["tn"], m["fn"]) == (2, 1, 2, 1)
    assert m["accuracy"] == pytest.approx(4 / 6)
    assert m["precision"] == pytest.approx(2 / 3) and m["recall"] == pytest.approx(2 / 3)
    assert m["f1"] == pytest.approx(2 / 3)
    assert m["false_positive_rate"] == pytest.approx(1 / 3)
    assert m["roc_auc"] == pytest.approx(8 / 9)  # 8 of the 9 (attacked, clean) pairs ranked right
    assert m["oracle_tpr_at_1pct_fpr"] == pytest.approx(2 / 3) and m["oracle_tpr_at_5pct_fpr"] == pytest.approx(2 / 3)
    assert m["attack_runs"] == 2 and m["mean_detection_delay"] == 0 and m["missed_attack_runs"] == 0


def test_detection_delay_counts_steps_to_the_first_flag_and_splits_runs_at_episode_starts():
    labels = [0, 1, 1, 1, 0, 1, 1, 1, 1]
    logits = [-5, -5, -5, 3, -5, -5, -5, -5, 3]
    starts = [1, 0, 0, 0, 0, 0, 1, 0, 0]  # a new episode begins at index 6, inside the second run
    m = detection_metrics(labels, logits, starts)
    # runs: [1..3] flagged after 2 steps; [5] never flagged; [6..8] flagged after 2 steps
    assert m["attack_runs"] == 3 and m["missed_attack_runs"] == 1
    assert m["mean_detection_delay"] == pytest.approx(2.0)


def test_detection_metrics_undefined_cases_are_none_not_zero():
    clean_quiet = detection_metrics([0, 0, 0], [-2.0, -1.0, -0.5])  # clean run, never fires
    assert clean_quiet["accuracy"] == 1.0 and clean_quiet["false_positive_rate"] == 0.0
    for key in ("precision", "recall", "f1", "roc_auc", "oracle_tpr_at_1pct_fpr", "oracle_tpr_at_5pct_fpr",
                "mean_detection_delay"):
        assert clean_quiet[key] is None, key
    clean_noisy = detection_metrics([0, 0], [2.0, -2.0])  # fires on clean steps: precision is 0, defined
    assert clean_noisy["precision"] == 0.0 and clean_noisy["false_positive_rate"] == 0.5
    assert clean_noisy["recall"] is None
    all_attacked = detection_metrics([1, 1], [2.0, -2.0])
    assert all_attacked["false_positive_rate"] is None and all_attacked["roc_auc"] is None
    assert all_attacked["recall"] == 0.5
    empty = detection_metrics([], [])
    assert empty["accuracy"] is None and empty["steps"] == 0


def test_f1_is_zero_when_attacked_steps_go_unflagged():
    m = detection_metrics([1, 1, 0], [-1.0, -2.0, -3.0])
    assert m["precision"] is None and m["recall"] == 0.0 and m["f1"] == 0.0


def test_confident_steps_do_not_tie_because_logits_are_ranked():
    """float32 sigmoid is 1.0 for all three of 30, 25 and 20: ranked as probabilities, they would tie."""
    assert torch.sigmoid(torch.tensor([30.0, 25.0, 20.0])).eq(1.0).all()
    m = detection_metrics([1, 0, 1, 0], [30.0, 20.0, 25.0, -5.0])
    assert m["roc_auc"] == 1.0 and m["oracle_tpr_at_1pct_fpr"] == 1.0


def test_calibrated_threshold_is_scored_on_the_test_steps():
    m = detection_metrics([0, 0, 0, 1, 1, 1], [-3.0, -1.0, 1.5, 0.5, 2.0, 3.0], calibrated_threshold=1.0)
    assert m["calibrated"] == {"threshold": 1.0, "recall": pytest.approx(2 / 3),
                               "false_positive_rate": pytest.approx(1 / 3), "precision": pytest.approx(2 / 3)}
    assert m["recall"] == 1.0  # at logit 0


# ---- attacks on a small agent ----

@pytest.fixture
def agent():
    a = Agent(OBS_DIM, ACT_DIM, hidden=32)
    a.update_obs_rms(torch.randn(500, OBS_DIM) * 3 + 1)
    return a


def inputs():
    return torch.randn(B, OBS_DIM), (torch.randn(1, B, 32), torch.randn(1, B, 32)), torch.zeros(B)


def lane_generators(seed=0):
    return [torch.Generator().manual_seed(seed + lane) for lane in range(B)]


@pytest.mark.parametrize("kind", [k for k in attacks.ATTACKS if k != "adversary"])  # learned: test_adversary.py
@pytest.mark.parametrize("space", ["raw", "normalized"])
def test_every_attack_stays_in_the_eps_ball_and_leaves_unattacked_lanes_alone(agent, kind, space):
    radius, noise = attack_scale(agent, EPS, 1.0, space)
    obs, state, start = inputs()
    attacked = torch.tensor([True, False] * (B // 2))
    seen = attack_observation(kind, agent, obs, state, start, radius, attacked, lane_generators(), steps=5,
                              noise_std=noise, prev_features=torch.randn(B, 32), has_prev=torch.ones(B))
    assert torch.all((seen - obs).abs() <= radius + 1e-6)
    assert torch.equal(seen[~attacked], obs[~attacked])
    if kind == "none":
        assert torch.equal(seen, obs)
    else:
        assert torch.all((seen - obs)[attacked].abs().amax(1) > 0), kind  # every attacked lane is moved
    if space == "normalized":
        assert torch.all((agent.normalize(seen) - agent.normalize(obs)).abs() <= EPS + 1e-5)


def test_a_lanes_attack_does_not_depend_on_the_other_lanes(agent):
    """Lane 0 of a block gets the same perturbation whatever the other lanes hold or whether they are attacked."""
    radius = torch.full((OBS_DIM,), EPS)
    obs, state, start = inputs()
    for kind in ("fgsm", "pgd", "random", "mad", "adaptive"):
        base = attack_observation(kind, agent, obs, state, start, radius, torch.ones(B, dtype=torch.bool),
                                  lane_generators(), prev_features=torch.ones(B, 32), has_prev=torch.ones(B))
        other = obs.clone()
        other[1:] = torch.randn(B - 1, OBS_DIM)
        mask = torch.zeros(B, dtype=torch.bool)
        mask[0] = True
        moved = attack_observation(kind, agent, other, state, start, radius, mask, lane_generators(),
                                   prev_features=torch.ones(B, 32), has_prev=torch.ones(B))
        assert torch.equal(moved[0], base[0]), kind


@pytest.mark.parametrize("space", ["raw", "normalized"])
def test_gaussian_noise_std_is_in_the_units_of_eps(agent, space):
    """--noise-std and eps share one unit: in normalized space the noise has that std after normalization."""
    radius, noise = attack_scale(agent, 100.0, 0.5, space)  # a ball too wide to clip anything
    lanes = 4000
    obs = torch.zeros(lanes, OBS_DIM)
    generators = [torch.Generator().manual_seed(k) for k in range(lanes)]
    draws = attack_observation("gaussian", agent, obs, None, None, radius, generators=generators, noise_std=noise)
    seen = agent.normalize(draws) * torch.sqrt(agent.obs_var + 1e-8) if space == "raw" else agent.normalize(draws)
    spread = (seen - seen.mean(0)).std(0)
    torch.testing.assert_close(spread, torch.full((OBS_DIM,), 0.5), rtol=0.08, atol=0)


def test_eval_fgsm_is_the_training_attack(agent):
    obs, state, start = inputs()
    got = attack_observation("fgsm", agent, obs, state, start, torch.full((OBS_DIM,), EPS))
    expected = fgsm_attack(agent, obs, state, start, EPS, torch.ones(B, dtype=torch.bool))
    torch.testing.assert_close(got, expected)


def test_adaptive_attacks_lower_the_objective_and_stay_under_the_detector_threshold(agent):
    radius, (obs, state, start) = torch.full((OBS_DIM,), 0.5), inputs()
    prev = torch.randn(B, 32)
    with torch.no_grad():
        threshold = agent.detect(prev, agent.normalize(obs))[2] + 0.05  # flags almost any change in its logit
    for kind in ("adaptive", "adaptive-mad"):
        lowered = 0
        for lane in range(B):  # one lane at a time: each has its own threshold
            one = slice(lane, lane + 1)
            seen = attack_observation(kind, agent, obs[one], (state[0][:, one], state[1][:, one]), start[one], radius,
                                      steps=20, prev_features=prev[one], has_prev=torch.ones(1),
                                      threshold=threshold[lane].item(), kappa=100.0)
            with torch.no_grad():
                assert agent.detect(prev[one], agent.normalize(seen))[2].item() <= threshold[lane].item() + 1e-6
            if kind == "adaptive":
                lowered += int(value(agent, seen, state, start, one) < value(agent, obs[one], state, start, one))
            else:
                lowered += int(policy_kl(agent, obs[one], seen, state, start, one) > 0)
        assert lowered >= B - 1, kind


def value(agent, obs, state, start, one=slice(None)):
    with torch.no_grad():
        return agent.get_value(agent.step_lstm(agent.normalize(obs), (state[0][:, one], state[1][:, one]),
                                               start[one])[0])


def policy_kl(agent, clean, attacked, state, start, one=slice(None)):
    with torch.no_grad():
        lstm_state = (state[0][:, one], state[1][:, one])
        d0 = agent.action_dist(agent.step_lstm(agent.normalize(clean), lstm_state, start[one])[0])
        d1 = agent.action_dist(agent.step_lstm(agent.normalize(attacked), lstm_state, start[one])[0])
        return torch.distributions.kl_divergence(d0, d1).sum(-1)


def test_fgsm_pgd_and_critic_lower_the_value_and_mad_raises_the_kl(agent):
    torch.nn.init.orthogonal_(agent.actor_mean[2].weight, 1.0)  # a fresh actor's output layer (std 0.01) barely moves
    radius, (obs, state, start) = torch.full((OBS_DIM,), EPS), inputs()
    v_clean = value(agent, obs, state, start)
    for kind in ("fgsm", "pgd", "critic"):
        attacked = attack_observation(kind, agent, obs, state, start, radius, generators=lane_generators())
        assert torch.all(value(agent, attacked, state, start) < v_clean), kind
    mad = attack_observation("mad", agent, obs, state, start, radius, generators=lane_generators())
    rand = attack_observation("random", agent, obs, state, start, radius, generators=lane_generators())
    assert torch.all(policy_kl(agent, obs, mad, state, start) > policy_kl(agent, obs, rand, state, start))


def test_pgd_keeps_its_best_iterate_and_more_restarts_never_do_worse(agent):
    radius, (obs, state, start) = torch.full((OBS_DIM,), EPS), inputs()
    values = {}
    for restarts in (1, 3):
        seen = attack_observation("pgd", agent, obs, state, start, radius, generators=lane_generators(),
                                  restarts=restarts)
        values[restarts] = value(agent, seen, state, start)
    assert torch.all(values[3] <= values[1] + 1e-6)  # restart 1 is the same run, and the best of all is kept
    one_step = attack_observation("pgd", agent, obs, state, start, radius, steps=1, step_scale=1.0)
    fgsm = attack_observation("fgsm", agent, obs, state, start, radius)
    torch.testing.assert_close(one_step, fgsm)  # one step of eps from s, kept because it beats s: FGSM


def trained_states(n=48):
    """(obs, state, start) of n steps of a clean episode of the committed seed-1 TRIDENT checkpoint."""
    import gymnasium as gym

    agent, _ = episodes.load(script("results/checkpoints/trident_ppo_lstm_seed1_2M.pt"))
    env = gym.make("HalfCheetah-v5")
    obs, _ = env.reset(seed=3)
    state, rows = agent.zero_state(1), []
    with torch.no_grad():
        for t in range(3 * n):
            x = torch.as_tensor(obs, dtype=torch.float32)[None]
            if t % 3 == 2:
                rows.append((x, state))
            features, state = agent.step_lstm(agent.normalize(x), state, torch.full((1,), float(t == 0)))
            obs, *_ = env.step(agent.action_dist(features).mean[0].numpy())
    env.close()
    obs = torch.cat([r[0] for r in rows])
    state = (torch.cat([r[1][0] for r in rows], 1), torch.cat([r[1][1] for r in rows], 1))
    return agent, obs, state, torch.zeros(n)


def test_pgd_lowers_the_value_at_least_as_much_as_fgsm_on_a_trained_agent():
    agent, obs, state, start = trained_states()
    radius = attack_scale(agent, 0.15, None, "raw")[0]
    drop = {}
    for kind in ("fgsm", "pgd", "critic"):
        seen = attack_observation(kind, agent, obs, state, start, radius)
        drop[kind] = value(agent, obs, state, start) - value(agent, seen, state, start)
    assert drop["pgd"].mean() >= drop["fgsm"].mean() and drop["pgd"].mean() >= drop["critic"].mean()
    assert (drop["pgd"] >= drop["fgsm"] - 1e-4).float().mean() >= 0.9


@pytest.mark.parametrize("module", ["trident_ppo_lstm", "nodetect_ablation", "trident_mixture"])
def test_the_iterative_attacks_inner_steps_are_the_agents_own_lstm_step(module):
    """The gradient attacks run their inner steps through the cell's equations: the same features as the
    agent's step_lstm (an episode start included), and so the same attack as through nn.LSTM."""
    import importlib
    agent = importlib.import_module(module).Agent(OBS_DIM, ACT_DIM, hidden=32)
    agent.update_obs_rms(torch.randn(500, OBS_DIM) * 3 + 1)
    obs, state, _ = inputs()
    start = torch.tensor([0.0, 1.0] * (B // 2))
    with torch.no_grad():
        own = attacks._features(agent, obs, state, start)
    cell = attacks._cell_features_fn(agent, state, start)
    with torch.no_grad():
        torch.testing.assert_close(cell(obs), own, rtol=0, atol=1e-6)
        torch.testing.assert_close(attacks._inner_step_features(agent, obs, state, start, own)(obs), cell(obs),
                                   rtol=0, atol=0)  # the cell, not the agent's step
    radius = torch.full((OBS_DIM,), EPS)
    for kind in ("fgsm", "pgd", "mad"):
        cell = attack_observation(kind, agent, obs, state, start, radius, generators=lane_generators())
        attacks._cell_features_fn, keep = (lambda *a: None), attacks._cell_features_fn  # force nn.LSTM's step
        try:
            plain = attack_observation(kind, agent, obs, state, start, radius, generators=lane_generators())
        finally:
            attacks._cell_features_fn = keep
        torch.testing.assert_close(cell, plain, rtol=0, atol=1e-5)


def test_an_agent_whose_step_is_not_its_lstm_cell_is_attacked_through_its_own_step(agent):
    """A copied script that changes step_lstm (here: the LSTM's input scaled) must not be attacked through
    equations it no longer has; a feed-forward agent has no cell at all."""
    import ff_ablation
    obs, state, start = inputs()
    own = agent.step_lstm
    agent.step_lstm = lambda obs_norm, lstm_state, episode_start: own(2 * obs_norm, lstm_state, episode_start)
    with torch.no_grad():
        edited = attacks._features(agent, obs, state, start)
    with torch.no_grad():
        torch.testing.assert_close(attacks._inner_step_features(agent, obs, state, start, edited)(obs), edited,
                                   rtol=0, atol=0)  # its own step: the cell would give other features
        assert not torch.allclose(attacks._cell_features_fn(agent, state, start)(obs), edited, atol=1e-3)
    ff = ff_ablation.Agent(OBS_DIM, ACT_DIM, hidden=32)
    assert attacks._cell_features_fn(ff, ff.zero_state(B), start) is None


# ---- the CLI on a tiny real checkpoint (in-process; episodes cut short with --max-steps) ----

@pytest.fixture
def tiny_checkpoint(tiny_checkpoints):
    return tiny_checkpoints["trident_ppo_lstm"]


def test_eval_of_a_tiny_checkpoint_writes_every_field(tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "out" / "table.json"
    names = [a for a in attacks.ATTACKS if a != "adversary"]  # learned attacks: test_adversary.py
    code, stdout, stderr = run_eval([tiny_checkpoint, "--attack", *names, "--episodes", "2", "--max-steps", "40",
                                     "--attack-steps", "2", "--calibration-episodes", "1", "--workers", "1",
                                     "--json", str(out)], capsys)
    assert code == 0, stderr
    assert "| Attacked (fgsm) | 0.15 |" in stdout and "| Clean | 0.15 |" in stdout
    report = json.loads(out.read_text())
    assert report["eval_py"]["sha256"] and "commit" in report["eval_py"]
    (entry,) = report["checkpoints"]
    assert entry["algo"] == "trident_ppo_lstm" and entry["global_step"] == 1024
    assert isinstance(entry["calibrated_threshold"], float)
    assert [r["attack"] for r in entry["results"]] == names
    for r in entry["results"]:
        assert len(r["returns"]) == 2 and r["lengths"] == [40, 40] and r["block_size"] == 25
        assert r["eps"] == 0.15 and r["attack_space"] == "raw"
        assert r["mean"] == pytest.approx(np.mean(r["returns"])) and r["best"] == max(r["returns"])
        d = r["detection"]
        assert set(d) >= {"accuracy", "precision", "recall", "f1", "false_positive_rate", "roc_auc",
                          "oracle_tpr_at_1pct_fpr", "oracle_tpr_at_5pct_fpr", "calibrated", "mean_detection_delay",
                          "missed_attack_runs"}
        assert d["steps"] == 2 * 39  # an episode's first step has no Phi_{t-1}
        assert d["calibrated"]["threshold"] == entry["calibrated_threshold"]
    rows = {r["attack"]: r for r in entry["results"]}
    clean = rows["none"]["detection"]
    assert clean["attacked_steps"] == 0 and clean["recall"] is None and clean["roc_auc"] is None
    assert rows["gaussian"]["p_attack"] == 1.0 and rows["gaussian"]["detection"]["attacked_steps"] == 0
    assert rows["fgsm"]["detection"]["attacked_steps"] > 0
    assert rows["adaptive"]["kappa"] == 1.0 and rows["pgd"]["restarts"] == 1 and rows["critic"]["step_scale"] == 1.0


def test_each_eps_gets_its_own_row(tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "eps.json"
    code, _, stderr = run_eval([tiny_checkpoint, "--attack", "fgsm", "--eps", "0.05", "0.2", "--episodes", "1",
                                "--max-steps", "20", "--workers", "1", "--calibration-episodes", "0", "--json",
                                str(out)], capsys)
    assert code == 0, stderr
    rows = json.loads(out.read_text())["checkpoints"][0]["results"]
    assert [(r["attack"], r["eps"]) for r in rows] == [("fgsm", 0.05), ("fgsm", 0.2)]
    assert rows[0]["detection"]["calibrated"] is None


def test_calibration_noise_sets_the_threshold_on_noisy_clean_steps(tiny_checkpoint, tmp_path, capsys):
    """Calibrated on the very episodes it is then tested on (same seeds, same noise draws), the noisy
    threshold flags --calibration-fpr of their steps, to one step."""
    entries = {}
    for flags in ([], ["--calibration-noise"]):
        out = tmp_path / f"calibration{len(flags)}.json"
        code, _, stderr = run_eval([tiny_checkpoint, "--attack", "gaussian", "--episodes", "2", "--max-steps", "200",
                                    "--calibration-episodes", "2", "--calibration-seed", "1000000",
                                    "--calibration-fpr", "0.05", "--workers", "1", "--json", str(out), *flags], capsys)
        assert code == 0, stderr
        (entries[bool(flags)],) = json.loads(out.read_text())["checkpoints"]
    assert entries[True]["calibration_noise_std"] == 0.075 and entries[False]["calibration_noise_std"] is None
    assert entries[True]["calibrated_threshold"] != entries[False]["calibrated_threshold"]
    flagged = entries[True]["results"][0]["detection"]["calibrated"]["false_positive_rate"]
    assert 0.05 - 1 / 398 <= flagged <= 0.05


@pytest.mark.parametrize("flags, message", [
    (["--calibration-noise", "--eps", "0.1", "0.2"], "--calibration-noise calibrates on one noise level"),
    (["--workers", "0"], "--workers must be >= 1, got 0"),
    (["--block-size", "0"], "--block-size must be >= 1, got 0"),
    (["--restarts", "0"], "--restarts must be >= 1, got 0"),
    (["--step-scale", "nan"], "--step-scale must be a finite number > 0"),
    (["--repair-eps", "-1"], "--repair-eps must be a finite number >= 0"),
    (["--max-steps", "0"], "--max-steps >= 1"),
    (["--video-stride", "0"], "--video-stride must be >= 1, got 0"),
    (["--video", "v.mp4", "--video-episodes", "-1"], "--video-episodes must be episode indices >= 0"),
])
def test_bad_eval_flags_are_refused_in_one_line(tiny_checkpoint, capsys, flags, message):
    code, _, stderr = run_eval([tiny_checkpoint, *flags], capsys)
    assert code == 2 and message in stderr
    assert "Traceback" not in stderr and len(stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("argv, message", [
    (["--num-envs", "4"], "--num-envs is gone: episodes run in blocks of --block-size lanes"),
    (["--threads=2"], "--threads is gone"),
    (["--workers", "abc"], "Error parsing --workers"),
    (["--no-such-flag"], "Unrecognized options: --no-such-flag"),
])
def test_a_flag_eval_does_not_take_gets_one_line_on_the_command_line(argv, message, tmp_path):
    result = run_in_process([sys.executable, script("eval.py"), "x.pt", *argv], tmp_path)
    assert result.returncode == 2 and message in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.stderr


def per_episode(report):
    return [(r["attack"], r["returns"], r["lengths"], r["detection"] and (r["detection"]["tp"], r["detection"]["fp"]))
            for r in report["checkpoints"][0]["results"]]


def test_episode_results_do_not_depend_on_the_worker_count(tiny_checkpoint, tmp_path, capsys):
    """Episode k is lane k % block_size of block k // block_size, seeded by its index, with its own masks and
    noise: one process or a pool of workers, the same numbers, episode by episode."""
    reports = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}.json"
        code, _, stderr = run_eval([tiny_checkpoint, "--attack", "none", "fgsm", "random", "--episodes", "5",
                                    "--block-size", "2", "--max-steps", "30", "--workers", str(workers),
                                    "--calibration-episodes", "0", "--json", str(out)], capsys)
        assert code == 0, stderr
        reports[workers] = per_episode(json.loads(out.read_text()))
    assert reports[1] == reports[2]
    assert len(set(reports[1][1][1])) == 5  # five different episodes


def test_the_episode_set_is_the_first_indices_whatever_ends_first():
    """Hopper's episodes end at different steps: an episode's numbers are the same run with the others or alone
    (in its own lane of its own block, the others padding), whichever ends first."""
    agent = Agent(11, 3, hidden=16)
    radius = attack_scale(agent, 0.1, None, "raw")[0]
    setting = episodes.Setting(env_id="Hopper-v5", kind="fgsm", seed=77, radius=radius, p_attack=0.5)
    together = run_episodes(agent, setting, 6, block_size=4, progress=False)
    assert len({r["length"] for r in together}) > 1  # unequal lengths: the case that biased the old sample
    for k in (1, 4):
        (alone,) = run_episodes(agent, setting, 6, block_size=4, indices=[k], progress=False)
        assert alone["ret"] == together[k]["ret"] and alone["logits"] == together[k]["logits"]
    pool = episodes.make_pool(2)
    try:  # two worker processes, blocks finishing in any order
        pooled = run_episodes(agent, setting, 6, block_size=4, progress=False, pool=pool)
    finally:
        pool.terminate()
    assert [(r["ret"], r["length"], r["logits"]) for r in pooled] == [(r["ret"], r["length"], r["logits"])
                                                                      for r in together]


def test_record_keeps_each_steps_true_observation_and_changes_nothing_else():
    import dataclasses

    import gymnasium as gym

    agent = Agent(11, 3, hidden=16)
    setting = episodes.Setting(env_id="Hopper-v5", kind="fgsm", seed=5, radius=attack_scale(agent, 0.1, None, "raw")[0],
                               p_attack=0.5)
    plain = run_episodes(agent, setting, 2, progress=False)
    recorded = run_episodes(agent, dataclasses.replace(setting, record=True), 2, progress=False)
    assert [r["ret"] for r in recorded] == [r["ret"] for r in plain] and plain[0]["observations"] == []
    for k, run in enumerate(recorded):
        assert len(run["observations"]) == run["length"]
        np.testing.assert_array_equal(run["observations"][0], gym.make("Hopper-v5").reset(seed=5 + k)[0]
                                      .astype(np.float32))


def edited_checkpoint(tiny_checkpoint, path, edit):
    checkpoint = torch.load(tiny_checkpoint, weights_only=True)
    edit(checkpoint)
    torch.save(checkpoint, path)


@pytest.mark.parametrize("make, message", [
    (lambda p, t: None, "no such file"),
    (lambda p, t: p.write_bytes(b"not a checkpoint"), "not a readable torch checkpoint"),
    (lambda p, t: torch.save({"weights": torch.zeros(3)}, p), "not a checkpoint of this project"),
    (lambda p, t: torch.save({"algo": "dqn"}, p), "unknown algo 'dqn'"),
    (lambda p, t: edited_checkpoint(t, p, lambda c: c.pop("env_id")), "the checkpoint records no 'env_id'"),
    (lambda p, t: edited_checkpoint(t, p, lambda c: c.update(env_id="Hopper-v5")),
     "the agent takes 17 observation dims, Hopper-v5 gives (11,)"),
])
def test_bad_checkpoint_exits_nonzero_with_one_line(tmp_path, tiny_checkpoint, make, message, capsys):
    path = tmp_path / "bad.pt"
    make(path, tiny_checkpoint)
    code, _, stderr = run_eval([str(path), "--episodes", "1"], capsys)
    assert code == 2 and message in stderr
    assert "Traceback" not in stderr and len(stderr.strip().splitlines()) == 1


def test_an_agent_without_a_detector_is_evaluated_with_detection_left_empty():
    """Ablations and SB3 baselines have no detect(): returns are reported, detection is None."""
    from episodes import evaluate

    class NoDetector:  # the agent interface eval drives, minus detect()
        def __init__(self, agent):
            self.agent, self.obs_dim, self.obs_var = agent, agent.obs_dim, agent.obs_var
            for name in ("normalize", "zero_state", "step_lstm", "get_value", "action_dist"):
                setattr(self, name, getattr(agent, name))

    agent = NoDetector(Agent(OBS_DIM, ACT_DIM, hidden=16))
    result = evaluate(agent, "HalfCheetah-v5", "fgsm", episodes=1, eps=EPS, p_attack=0.3, attack_space="raw", steps=2,
                      seed=5, progress=False, max_steps=50)
    assert result["detection"] is None and len(result["returns"]) == 1 and result["lengths"] == [50]


def test_a_checkpoint_whose_script_is_missing_gets_one_line(tmp_path, tiny_checkpoint, monkeypatch, capsys):
    monkeypatch.setitem(episodes.SCRIPTS, "ghost_algo", "no_such_script_here")
    edited_checkpoint(tiny_checkpoint, tmp_path / "ghost.pt", lambda c: c.update(algo="ghost_algo"))
    with pytest.raises(SystemExit) as exit_info:
        episodes.load(str(tmp_path / "ghost.pt"))
    assert exit_info.value.code == 2
    assert "algo 'ghost_algo' needs no_such_script_here.py, which is not in this project" in capsys.readouterr().err


def test_every_attack_name_has_its_spec_and_eval_takes_exactly_those():
    assert tuple(attacks.SPECS) == attacks.ATTACKS and len(set(attacks.ATTACKS)) == len(attacks.ATTACKS)
    assert set(attacks.ITERATIVE) < set(attacks.ATTACKS)
    with pytest.raises(SystemExit):
        eval_py.parse_args(["a.pt", "--attack", "pgd_last_iterate"])


def test_the_evaluation_side_imports_in_one_direction_and_nothing_imports_the_command_line():
    """Every import between the project's modules (top-level, inside functions, and the scripts episodes.load reaches
    by name) points one way: no circle, and eval.py, the command line, is imported by nothing."""
    import ast

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    folders = [root, os.path.join(root, "experiments"), os.path.join(root, "benchmarks")]
    modules = {os.path.splitext(f)[0]: os.path.join(d, f) for d in folders for f in os.listdir(d) if f.endswith(".py")}
    graph = {}
    for name, path in modules.items():
        tree = ast.parse(open(path).read())
        found = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        found |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        graph[name] = found & set(modules) - {name}
    graph["episodes"] |= set(episodes.SCRIPTS.values())  # importlib.import_module(SCRIPTS[algo])
    assert not any("eval" in targets for targets in graph.values()), {n for n, t in graph.items() if "eval" in t}
    assert {"attacks", "episodes"} <= graph["eval"] and "eval" not in graph["adversary"]

    def reaches(start, goal, seen):
        return any(t == goal or (t not in seen and not seen.add(t) and reaches(t, goal, seen)) for t in graph[start])

    circles = [name for name in graph if reaches(name, name, set())]
    assert not circles, circles
