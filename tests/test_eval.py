import glob
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import script
from eval import attack_observation, detection_metrics
from trident_ppo_lstm import Agent, fgsm_attack

OBS_DIM, ACT_DIM, B, EPS = 17, 6, 8, 0.15


# ---- metrics against hand-computed cases ----

def test_detection_metrics_hand_computed():
    labels = [0, 0, 1, 1, 0, 1]
    scores = [0.1, 0.6, 0.7, 0.4, 0.2, 0.9]  # flags: 0 1 1 0 0 1 -> tp 2, fp 1, tn 2, fn 1
    m = detection_metrics(labels, scores)
    assert (m["tp"], m["fp"], m["tn"], m["fn"]) == (2, 1, 2, 1)
    assert m["accuracy"] == pytest.approx(4 / 6)
    assert m["precision"] == pytest.approx(2 / 3) and m["recall"] == pytest.approx(2 / 3) and m["f1"] == pytest.approx(2 / 3)
    assert m["false_positive_rate"] == pytest.approx(1 / 3)
    assert m["roc_auc"] == pytest.approx(8 / 9)  # 8 of the 9 (attacked, clean) pairs ranked right
    assert m["tpr_at_1pct_fpr"] == pytest.approx(2 / 3) and m["tpr_at_5pct_fpr"] == pytest.approx(2 / 3)
    assert m["attack_runs"] == 2 and m["mean_detection_delay"] == 0 and m["missed_attack_runs"] == 0


def test_detection_delay_counts_steps_to_the_first_flag_and_splits_runs_at_episode_starts():
    labels = [0, 1, 1, 1, 0, 1, 1, 1, 1]
    scores = [0, 0, 0, 0.9, 0, 0, 0, 0, 0.9]
    starts = [1, 0, 0, 0, 0, 0, 1, 0, 0]  # a new episode begins at index 6, inside the second run
    m = detection_metrics(labels, scores, starts)
    # runs: [1..3] flagged after 2 steps; [5] never flagged; [6..8] flagged after 2 steps
    assert m["attack_runs"] == 3 and m["missed_attack_runs"] == 1
    assert m["mean_detection_delay"] == pytest.approx(2.0)


def test_detection_metrics_undefined_cases_are_none_not_zero():
    clean_quiet = detection_metrics([0, 0, 0], [0.1, 0.2, 0.3])  # clean run, never fires
    assert clean_quiet["accuracy"] == 1.0 and clean_quiet["false_positive_rate"] == 0.0
    for key in ("precision", "recall", "f1", "roc_auc", "tpr_at_1pct_fpr", "tpr_at_5pct_fpr", "mean_detection_delay"):
        assert clean_quiet[key] is None, key
    clean_noisy = detection_metrics([0, 0], [0.9, 0.1])  # fires on clean steps: precision is 0, defined
    assert clean_noisy["precision"] == 0.0 and clean_noisy["false_positive_rate"] == 0.5 and clean_noisy["recall"] is None
    all_attacked = detection_metrics([1, 1], [0.9, 0.1])
    assert all_attacked["false_positive_rate"] is None and all_attacked["roc_auc"] is None and all_attacked["recall"] == 0.5
    empty = detection_metrics([], [])
    assert empty["accuracy"] is None and empty["steps"] == 0


# ---- attacks on a small agent ----

@pytest.fixture
def agent():
    a = Agent(OBS_DIM, ACT_DIM, hidden=32)
    a.update_obs_rms(torch.randn(500, OBS_DIM) * 3 + 1)
    return a


def inputs():
    return torch.randn(B, OBS_DIM), (torch.randn(1, B, 32), torch.randn(1, B, 32)), torch.zeros(B)


@pytest.mark.parametrize("kind", ["fgsm", "pgd", "mad", "random", "gaussian", "none"])
@pytest.mark.parametrize("space", ["raw", "normalized"])
def test_every_attack_stays_in_the_eps_ball(agent, kind, space):
    obs, state, start = inputs()
    radius = EPS * torch.sqrt(agent.obs_var + 1e-8) if space == "normalized" else torch.full((OBS_DIM,), EPS)
    mask = torch.tensor([True, False] * (B // 2))
    attacked = attack_observation(kind, agent, obs, state, start, radius, mask, steps=5, noise_std=1.0,
                                  generator=torch.Generator().manual_seed(0))
    delta = attacked - obs
    assert torch.all(delta.abs() <= radius + 1e-6)
    assert torch.all(delta[~mask] == 0)
    if space == "normalized":
        assert torch.all((agent.normalize(attacked) - agent.normalize(obs)).abs() <= EPS + 1e-5)


def test_eval_fgsm_is_the_training_attack(agent):
    obs, state, start = inputs()
    mask = torch.ones(B, dtype=torch.bool)
    torch.testing.assert_close(
        attack_observation("fgsm", agent, obs, state, start, torch.full((OBS_DIM,), EPS), mask),
        fgsm_attack(agent, obs, state, start, EPS, mask),
    )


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
    obs, state, start = inputs()
    mask, radius = torch.ones(B, dtype=torch.bool), torch.full((OBS_DIM,), EPS)
    v_clean = value(agent, obs, state, start)
    for kind in ("fgsm", "pgd"):
        attacked = attack_observation(kind, agent, obs, state, start, radius, mask, steps=10, generator=torch.Generator().manual_seed(0))
        assert torch.all(value(agent, attacked, state, start) < v_clean), kind
    mad = attack_observation("mad", agent, obs, state, start, radius, mask, steps=10, generator=torch.Generator().manual_seed(0))
    rand = attack_observation("random", agent, obs, state, start, radius, mask, generator=torch.Generator().manual_seed(0))
    assert torch.all(policy_kl(agent, obs, mad, state, start) > policy_kl(agent, obs, rand, state, start))


# ---- the CLI on a tiny real checkpoint ----

def run_eval(args, cwd):
    return subprocess.run([sys.executable, script("eval.py"), *args], cwd=cwd, capture_output=True, text=True, timeout=600)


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
    result = run_eval([tiny_checkpoint, "--attack", "fgsm", "pgd", "mad", "random", "gaussian", "none", "--episodes", "2",
                       "--num-envs", "2", "--attack-steps", "2", "--json", str(out), "--no-progress"], tmp_path)
    assert result.returncode == 0, result.stderr
    assert "| Attacked (fgsm) |" in result.stdout and "| Clean |" in result.stdout
    report = json.loads(out.read_text())
    (entry,) = report["checkpoints"]
    assert entry["algo"] == "trident_ppo_lstm" and entry["global_step"] == 1024
    assert [r["attack"] for r in entry["results"]] == ["fgsm", "pgd", "mad", "random", "gaussian", "none"]
    for r in entry["results"]:
        assert len(r["returns"]) == 2 and r["lengths"] == [1000, 1000]
        assert r["eps"] == 0.15 and r["attack_space"] == "raw"
        assert r["mean"] == pytest.approx(np.mean(r["returns"])) and r["best"] == max(r["returns"])
        d = r["detection"]
        assert set(d) >= {"accuracy", "precision", "recall", "f1", "false_positive_rate", "roc_auc", "tpr_at_1pct_fpr",
                          "tpr_at_5pct_fpr", "mean_detection_delay", "missed_attack_runs"}
        assert d["steps"] == 2 * 999  # an episode's first step has no Phi_{t-1}
    clean = entry["results"][-1]["detection"]
    assert clean["attacked_steps"] == 0 and clean["recall"] is None and clean["roc_auc"] is None
    gaussian = entry["results"][-2]
    assert gaussian["p_attack"] == 1.0 and gaussian["detection"]["attacked_steps"] == 0  # noise is not an attack
    assert entry["results"][0]["detection"]["attacked_steps"] > 0


@pytest.mark.parametrize("make, message", [
    (lambda p: None, "no such file"),
    (lambda p: p.write_bytes(b"not a checkpoint"), "not a readable torch checkpoint"),
    (lambda p: torch.save({"weights": torch.zeros(3)}, p), "not a checkpoint of this project"),
    (lambda p: torch.save({"algo": "dqn"}, p), "unknown algo 'dqn'"),
    (lambda p: torch.save({"algo": "ff_ablation"}, p), "needs ff_ablation.py, which is not in this project"),
])
def test_bad_checkpoint_exits_nonzero_with_one_line(tmp_path, make, message):
    path = tmp_path / "bad.pt"
    make(path)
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
                      noise_std=None, num_envs=1, seed=5, progress=False)
    assert result["detection"] is None and len(result["returns"]) == 1 and result["lengths"] == [1000]
