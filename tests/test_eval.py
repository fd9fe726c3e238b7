import glob
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import script
import eval as eval_py
from eval import attack_observation, attack_scale, detection_metrics, run_episodes
from trident_ppo_lstm import Agent, fgsm_attack

OBS_DIM, ACT_DIM, B, EPS = 17, 6, 8, 0.15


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


def test_the_docstring_lists_the_agent_interface_eval_drives():
    for name in ("obs_dim", "obs_var", "normalize", "zero_state", "step_lstm", "get_value", "action_dist", "detect"):
        assert name in eval_py.__doc__, name
    assert eval_py.Args().episodes == 200  # the paper's count


# ---- attacks on a small agent ----

@pytest.fixture
def agent():
    a = Agent(OBS_DIM, ACT_DIM, hidden=32)
    a.update_obs_rms(torch.randn(500, OBS_DIM) * 3 + 1)
    return a


def inputs():
    return torch.randn(B, OBS_DIM), (torch.randn(1, B, 32), torch.randn(1, B, 32)), torch.zeros(B)


@pytest.mark.parametrize("kind", ["fgsm", "pgd", "mad", "random", "gaussian", "adaptive", "none"])
@pytest.mark.parametrize("space", ["raw", "normalized"])
def test_every_attack_stays_in_the_eps_ball(agent, kind, space):
    radius, noise, data = *attack_scale(agent, EPS, 1.0, space), inputs()
    for row in range(B):
        obs, state, start = one_row(data, row)
        attacked = attack_observation(kind, agent, obs, state, start, radius, steps=5, noise_std=noise,
                                      generator=torch.Generator().manual_seed(0), prev_features=torch.randn(1, 32))
        assert torch.all((attacked - obs).abs() <= radius + 1e-6)
        if space == "normalized":
            assert torch.all((agent.normalize(attacked) - agent.normalize(obs)).abs() <= EPS + 1e-5)


def one_row(data, row):
    obs, state, start = data
    return obs[row : row + 1], (state[0][:, row : row + 1], state[1][:, row : row + 1]), start[row : row + 1]


@pytest.mark.parametrize("space", ["raw", "normalized"])
def test_gaussian_noise_std_is_in_the_units_of_eps(agent, space):
    """--noise-std and eps share one unit: in normalized space the noise has that std after normalization."""
    radius, noise = attack_scale(agent, 100.0, 0.5, space)  # a ball too wide to clip anything
    obs = torch.zeros(1, OBS_DIM)
    generator = torch.Generator().manual_seed(0)
    draws = torch.cat([attack_observation("gaussian", agent, obs, None, None, radius, noise_std=noise,
                                          generator=generator) for _ in range(4000)])
    seen = agent.normalize(draws) * torch.sqrt(agent.obs_var + 1e-8) if space == "raw" else agent.normalize(draws)
    spread = (seen - seen.mean(0)).std(0)
    torch.testing.assert_close(spread, torch.full((OBS_DIM,), 0.5), rtol=0.08, atol=0)


def test_eval_fgsm_is_the_training_attack(agent):
    obs, state, start = data = inputs()
    for row in range(B):
        o, st, sta = one_row(data, row)
        torch.testing.assert_close(
            attack_observation("fgsm", agent, o, st, sta, torch.full((OBS_DIM,), EPS)),
            fgsm_attack(agent, obs, state, start, EPS, torch.ones(B, dtype=torch.bool))[row : row + 1],
        )


def test_adaptive_attack_lowers_the_value_and_stays_under_the_detector_threshold(agent):
    radius, lowered, data = torch.full((OBS_DIM,), 0.5), 0, inputs()
    for row in range(B):
        obs, state, start = one_row(data, row)
        prev = torch.randn(1, 32)
        with torch.no_grad():
            clean_logit = agent.detect(prev, agent.normalize(obs))[2].item()
        threshold = clean_logit + 0.05  # a detector that flags almost any change in its logit
        attacked = attack_observation("adaptive", agent, obs, state, start, radius, steps=20, prev_features=prev,
                                      threshold=threshold, kappa=100.0, generator=torch.Generator().manual_seed(row))
        with torch.no_grad():
            logit = agent.detect(prev, agent.normalize(attacked))[2].item()
        assert logit <= threshold + 1e-6
        lowered += int(value(agent, attacked, state, start) < value(agent, obs, state, start))
    assert lowered >= B - 1


def value(agent, obs, state, start):
    with torch.no_grad():
        return agent.get_value(agent.step_lstm(agent.normalize(obs), state, start)[0])


def policy_kl(agent, clean, attacked, state, start):
    with torch.no_grad():
        d0 = agent.action_dist(agent.step_lstm(agent.normalize(clean), state, start)[0])
        d1 = agent.action_dist(agent.step_lstm(agent.normalize(attacked), state, start)[0])
        return torch.distributions.kl_divergence(d0, d1).sum(-1)


def test_fgsm_and_pgd_lower_the_value_and_mad_raises_the_kl(agent):
    torch.nn.init.orthogonal_(agent.actor_mean[2].weight, 1.0)  # a fresh actor's output layer (std 0.01) barely moves
    radius, data = torch.full((OBS_DIM,), EPS), inputs()
    for row in range(B):
        obs, state, start = one_row(data, row)
        v_clean = value(agent, obs, state, start)
        for kind in ("fgsm", "pgd"):
            attacked = attack_observation(kind, agent, obs, state, start, radius, steps=10,
                                          generator=torch.Generator().manual_seed(0))
            assert torch.all(value(agent, attacked, state, start) < v_clean), kind
        mad = attack_observation("mad", agent, obs, state, start, radius, steps=10,
                                 generator=torch.Generator().manual_seed(0))
        rand = attack_observation("random", agent, obs, state, start, radius,
                                  generator=torch.Generator().manual_seed(0))
        assert torch.all(policy_kl(agent, obs, mad, state, start) > policy_kl(agent, obs, rand, state, start))


@pytest.mark.parametrize("module", ["trident_ppo_lstm", "nodetect_ablation", "trident_mixture"])
def test_the_iterative_attacks_inner_steps_are_the_agents_own_lstm_step(module):
    """pgd, mad and adaptive run their 10 inner steps through the cell's equations: the same features as the
    agent's step_lstm (an episode start included), and so the same attack as through nn.LSTM."""
    import importlib
    agent = importlib.import_module(module).Agent(OBS_DIM, ACT_DIM, hidden=32)
    agent.update_obs_rms(torch.randn(500, OBS_DIM) * 3 + 1)
    obs, state, _ = inputs()
    start = torch.tensor([0.0, 1.0] * (B // 2))
    with torch.no_grad():
        own = eval_py._features(agent, obs, state, start)
    torch.testing.assert_close(eval_py._cell_features(agent, obs, state, start), own, rtol=0, atol=1e-6)
    assert eval_py._inner_step_features(agent, obs, state, start, own) is eval_py._cell_features
    radius = torch.full((OBS_DIM,), EPS)
    for row in range(B):
        o, st, sa = one_row((obs, state, start), row)
        for kind in ("pgd", "mad"):
            cell = attack_observation(kind, agent, o, st, sa, radius, generator=torch.Generator().manual_seed(row))
            eval_py._cell_features, keep = (lambda *a: None), eval_py._cell_features  # force nn.LSTM's step
            try:
                plain = attack_observation(kind, agent, o, st, sa, radius, generator=torch.Generator().manual_seed(row))
            finally:
                eval_py._cell_features = keep
            torch.testing.assert_close(cell, plain, rtol=0, atol=1e-5)


def test_an_agent_whose_step_is_not_its_lstm_cell_is_attacked_through_its_own_step(agent):
    """A copied script that changes step_lstm (here: the LSTM's input scaled) must not be attacked through
    equations it no longer has; a feed-forward agent has no cell at all."""
    import ff_ablation
    obs, state, start = inputs()
    own = agent.step_lstm
    agent.step_lstm = lambda obs_norm, lstm_state, episode_start: own(2 * obs_norm, lstm_state, episode_start)
    with torch.no_grad():
        edited = eval_py._features(agent, obs, state, start)
    assert eval_py._inner_step_features(agent, obs, state, start, edited) is eval_py._features
    ff = ff_ablation.Agent(OBS_DIM, ACT_DIM, hidden=32)
    assert eval_py._cell_features(ff, obs, ff.zero_state(B), start) is None


# ---- the CLI on a tiny real checkpoint ----

def run_eval(args, cwd):
    command = [sys.executable, script("eval.py"), *args]
    return subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("train")
    result = subprocess.run(
        [sys.executable, script("trident_ppo_lstm.py"), "--num-envs", "2", "--num-steps", "64", "--seq-len", "16",
         "--num-minibatches", "2", "--update-epochs", "1", "--total-timesteps", "1024"],
        cwd=cwd, capture_output=True, text=True, timeout=300,
    )
    assert result.returncode == 0, result.stderr
    return glob.glob(str(cwd / "runs" / "*" / "trident.pt"))[0]


def test_eval_of_a_tiny_checkpoint_writes_every_field(tiny_checkpoint, tmp_path):
    out = tmp_path / "out" / "table.json"
    attacks = ["fgsm", "pgd", "mad", "random", "gaussian", "adaptive", "none"]
    result = run_eval([tiny_checkpoint, "--attack", *attacks, "--episodes", "2", "--num-envs", "2",
                       "--attack-steps", "2", "--calibration-episodes", "1", "--json", str(out), "--no-progress"],
                      tmp_path)
    assert result.returncode == 0, result.stderr
    assert "| Attacked (fgsm) | 0.15 |" in result.stdout and "| Clean | 0.15 |" in result.stdout
    report = json.loads(out.read_text())
    (entry,) = report["checkpoints"]
    assert entry["algo"] == "trident_ppo_lstm" and entry["global_step"] == 1024
    assert isinstance(entry["calibrated_threshold"], float)
    assert [r["attack"] for r in entry["results"]] == attacks
    for r in entry["results"]:
        assert len(r["returns"]) == 2 and r["lengths"] == [1000, 1000]
        assert r["eps"] == 0.15 and r["attack_space"] == "raw"
        assert r["mean"] == pytest.approx(np.mean(r["returns"])) and r["best"] == max(r["returns"])
        d = r["detection"]
        assert set(d) >= {"accuracy", "precision", "recall", "f1", "false_positive_rate", "roc_auc",
                          "oracle_tpr_at_1pct_fpr", "oracle_tpr_at_5pct_fpr", "calibrated", "mean_detection_delay",
                          "missed_attack_runs"}
        assert d["steps"] == 2 * 999  # an episode's first step has no Phi_{t-1}
        assert d["calibrated"]["threshold"] == entry["calibrated_threshold"]
    clean = entry["results"][-1]["detection"]
    assert clean["attacked_steps"] == 0 and clean["recall"] is None and clean["roc_auc"] is None
    gaussian = entry["results"][-3]
    assert gaussian["p_attack"] == 1.0 and gaussian["detection"]["attacked_steps"] == 0  # noise is not an attack
    assert entry["results"][0]["detection"]["attacked_steps"] > 0
    assert entry["results"][-2]["kappa"] == 1.0


def test_each_eps_gets_its_own_row(tiny_checkpoint, tmp_path):
    out = tmp_path / "eps.json"
    result = run_eval([tiny_checkpoint, "--attack", "fgsm", "--eps", "0.05", "0.2", "--episodes", "1",
                       "--calibration-episodes", "0", "--json", str(out), "--no-progress"], tmp_path)
    assert result.returncode == 0, result.stderr
    rows = json.loads(out.read_text())["checkpoints"][0]["results"]
    assert [(r["attack"], r["eps"]) for r in rows] == [("fgsm", 0.05), ("fgsm", 0.2)]
    assert rows[0]["detection"]["calibrated"] is None


def test_calibration_noise_sets_the_threshold_on_noisy_clean_steps(tiny_checkpoint, tmp_path):
    """Calibrated on the very episodes it is then tested on (same seeds, same noise draws), the noisy
    threshold flags --calibration-fpr of their steps, to one step."""
    entries = {}
    for flags in ([], ["--calibration-noise"]):
        out = tmp_path / f"calibration{len(flags)}.json"
        result = run_eval([tiny_checkpoint, "--attack", "gaussian", "--episodes", "2", "--calibration-episodes", "2",
                           "--calibration-seed", "1000000", "--calibration-fpr", "0.05", "--json", str(out),
                           "--no-progress", *flags], tmp_path)
        assert result.returncode == 0, result.stderr
        (entries[bool(flags)],) = json.loads(out.read_text())["checkpoints"]
    assert entries[True]["calibration_noise_std"] == 0.075 and entries[False]["calibration_noise_std"] is None
    assert entries[True]["calibrated_threshold"] != entries[False]["calibrated_threshold"]
    flagged = entries[True]["results"][0]["detection"]["calibrated"]["false_positive_rate"]
    assert 0.05 - 1 / 1998 <= flagged <= 0.05


def test_calibration_noise_with_several_eps_is_refused_in_one_line(tiny_checkpoint, tmp_path):
    result = run_eval([tiny_checkpoint, "--calibration-noise", "--eps", "0.1", "0.2", "--no-progress"], tmp_path)
    assert result.returncode != 0 and "--calibration-noise calibrates on one noise level" in result.stderr
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_episode_results_do_not_depend_on_the_number_of_envs(tiny_checkpoint, tmp_path):
    """Episode k is seeded by its index and draws its masks and noise from its own generator."""
    returns = {}
    for num_envs in (1, 7):
        out = tmp_path / f"n{num_envs}.json"
        result = run_eval([tiny_checkpoint, "--attack", "none", "fgsm", "random", "--episodes", "3", "--num-envs",
                           str(num_envs), "--calibration-episodes", "0", "--json", str(out), "--no-progress"], tmp_path)
        assert result.returncode == 0, result.stderr
        rows = json.loads(out.read_text())["checkpoints"][0]["results"]
        returns[num_envs] = [(r["returns"], r["detection"]["tp"], r["detection"]["fp"]) for r in rows]
    assert returns[1] == returns[7]
    assert len(set(returns[1][1][0])) == 3  # three different episodes


def test_the_episode_set_is_the_first_indices_whatever_ends_first():
    """Hopper's episodes end at different steps: with 3 envs side by side, episode k is still the episode of
    seed + k, the one a single env runs k-th."""
    agent = Agent(11, 3, hidden=16)
    together = run_episodes(agent, "Hopper-v5", "fgsm", 6, 77, 0.1, 0.5, "raw", num_envs=3, progress=False)
    alone = run_episodes(agent, "Hopper-v5", "fgsm", 6, 77, 0.1, 0.5, "raw", num_envs=1, progress=False)
    assert [r["ret"] for r in together] == [r["ret"] for r in alone]
    assert len({r["length"] for r in alone}) > 1  # unequal lengths: the case that biased the old sample
    first = run_episodes(agent, "Hopper-v5", "fgsm", 1, 77 + 4, 0.1, 0.5, "raw", num_envs=1, progress=False)
    assert first[0]["ret"] == alone[4]["ret"]


def test_record_keeps_each_steps_true_observation_and_changes_nothing_else():
    import gymnasium as gym

    agent = Agent(11, 3, hidden=16)
    plain = run_episodes(agent, "Hopper-v5", "fgsm", 2, 5, 0.1, 0.5, "raw", num_envs=1, progress=False)
    recorded = run_episodes(agent, "Hopper-v5", "fgsm", 2, 5, 0.1, 0.5, "raw", num_envs=1, progress=False,
                            record=True)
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
def test_bad_checkpoint_exits_nonzero_with_one_line(tmp_path, tiny_checkpoint, make, message):
    path = tmp_path / "bad.pt"
    make(path, tiny_checkpoint)
    result = run_eval([str(path), "--episodes", "1", "--no-progress"], tmp_path)
    assert result.returncode != 0 and message in result.stderr
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_an_agent_without_a_detector_is_evaluated_with_detection_left_empty():
    """Ablations and SB3 baselines have no detect(): returns are reported, detection is None."""
    from eval import evaluate

    class NoDetector:  # the agent interface eval drives, minus detect()
        def __init__(self, agent):
            self.agent, self.obs_dim, self.obs_var = agent, agent.obs_dim, agent.obs_var
            for name in ("normalize", "zero_state", "step_lstm", "get_value", "action_dist"):
                setattr(self, name, getattr(agent, name))

    agent = NoDetector(Agent(OBS_DIM, ACT_DIM, hidden=16))
    result = evaluate(agent, "HalfCheetah-v5", "fgsm", episodes=1, eps=EPS, p_attack=0.3, attack_space="raw", steps=2,
                      num_envs=1, seed=5, progress=False)
    assert result["detection"] is None and len(result["returns"]) == 1 and result["lengths"] == [1000]


def test_a_checkpoint_whose_script_is_missing_gets_one_line(tmp_path, tiny_checkpoint, monkeypatch, capsys):
    monkeypatch.setitem(eval_py.SCRIPTS, "ghost_algo", "no_such_script_here")
    edited_checkpoint(tiny_checkpoint, tmp_path / "ghost.pt", lambda c: c.update(algo="ghost_algo"))
    with pytest.raises(SystemExit) as exit_info:
        eval_py.load(str(tmp_path / "ghost.pt"))
    assert exit_info.value.code == 2
    assert "algo 'ghost_algo' needs no_such_script_here.py, which is not in this project" in capsys.readouterr().err
