"""trident_mixture.py (attacks drawn from a set, eps from a range, sensor noise labelled clean) and eval.py's
--correct."""
import glob
import json
import sys

import numpy as np
import pytest
import torch

import attacks
import episodes
import trident_mixture as mixture
from conftest import parse_and_check, run_eval_in_process, run_in_process, script

OBS_DIM, ACT_DIM, NUM_ENVS = 17, 6, 8
TINY = ["--num-envs", "2", "--num-steps", "64", "--seq-len", "16", "--num-minibatches", "2", "--update-epochs", "1",
        "--total-timesteps", "512", "--threads", "1", "--accel", "off"]


def live_agent():
    torch.manual_seed(0)
    agent = mixture.Agent(OBS_DIM, ACT_DIM, hidden=32)
    agent.update_obs_rms(torch.randn(500, OBS_DIM) * 3 + 1)
    state = agent.zero_state(NUM_ENVS)
    state = (state[0] + 0.3 * torch.randn_like(state[0]), state[1] + 0.3 * torch.randn_like(state[1]))
    return agent, torch.randn(NUM_ENVS, OBS_DIM), state, torch.zeros(NUM_ENVS)


def value(agent, obs, state, start):
    with torch.no_grad():
        return agent.get_value(agent.step_lstm(agent.normalize(obs), state, start)[0])


@pytest.mark.parametrize("kind", ["fgsm", "pgd", "random", "mad", "adaptive"])
def test_every_training_attack_stays_in_its_own_eps_ball(kind):
    agent, obs, state, start = live_agent()
    radius = torch.linspace(0.05, 0.2, NUM_ENVS)[:, None] * torch.rand(1, OBS_DIM).add(0.5)  # per env and dim
    attacked = mixture.perturb(agent, obs, state, start, radius, [kind] * NUM_ENVS, 10, np.random.default_rng(0))
    delta = (attacked - obs).abs()
    assert torch.all(delta <= radius + 1e-6) and torch.all(delta.amax(1) > 0)
    if kind in ("fgsm", "pgd", "adaptive"):  # they climb down the value (adaptive without Phi_{t-1}: pgd)
        assert torch.all(value(agent, attacked, state, start) < value(agent, obs, state, start))


def test_a_mixed_batch_attacks_each_env_as_it_would_alone():
    """pgd and mad share their steps' backward; each env still gets its own attack, and an env not attacked none."""
    agent, obs, state, start = live_agent()
    radius = torch.full((NUM_ENVS, OBS_DIM), 0.15)
    kinds = ["pgd", "mad", "none", "fgsm", "mad", "pgd", "random", "none"]
    mixed = mixture.perturb(agent, obs, state, start, radius, kinds, 10, np.random.default_rng(3))
    assert torch.equal(mixed[[2, 7]], obs[[2, 7]])
    for i, kind in enumerate(kinds):
        if kind in ("pgd", "mad", "fgsm"):  # deterministic given the start; random starts differ with the draws
            alone_rng = np.random.default_rng(3)
            if kind != "fgsm":  # give the env alone the random start it drew in the batch (after the random attack's)
                alone_rng.uniform(-1.0, 1.0, (kinds.count("random"), OBS_DIM))
                starts = alone_rng.uniform(-1.0, 1.0, (sum(k in ("pgd", "mad") for k in kinds), OBS_DIM))
                alone_rng = FixedStart(starts[[j for j, k in enumerate(kinds) if k in ("pgd", "mad")].index(i)])
            one = lambda t: t[i : i + 1]  # noqa: E731
            alone = mixture.perturb(agent, one(obs), (state[0][:, i : i + 1], state[1][:, i : i + 1]), one(start),
                                    one(radius), [kind], 10, alone_rng)
            torch.testing.assert_close(alone, one(mixed), rtol=0, atol=1e-5)


def test_the_adaptive_training_attack_keeps_a_quiet_iterate_and_is_pgd_where_there_is_no_previous_step():
    """Batched with pgd in the shared backward: at an episode's first step (no Phi_{t-1}) adaptive is pgd from the
    same random start; elsewhere it keeps an iterate the detector does not flag (logit <= 0) wherever one exists,
    the lowest-V such iterate: never a flagged one when a quiet one was seen."""
    agent, obs, state, _ = live_agent()
    start = torch.tensor([0.0, 0, 0, 1, 0, 0, 0, 0])  # env 3 is at an episode's first step: no Phi_{t-1}, pgd
    prev_features = torch.randn(NUM_ENVS, 32) * 2
    radius = torch.full((NUM_ENVS, OBS_DIM), 0.3)
    draws = torch.rand((NUM_ENVS, OBS_DIM), generator=torch.Generator().manual_seed(100)) * 2 - 1
    adaptive = mixture.perturb(agent, obs, state, start, radius, ["adaptive"] * NUM_ENVS, 10,
                               FixedStart(draws.double().numpy()), prev_features, kappa=1.0)
    pgd = mixture.perturb(agent, obs, state, start, radius, ["pgd"] * NUM_ENVS, 10, FixedStart(draws.double().numpy()))
    torch.testing.assert_close(adaptive[3], pgd[3], rtol=0, atol=1e-5)
    with torch.no_grad():
        logits = agent.detect(prev_features, agent.normalize(adaptive))[2]
        pgd_logits = agent.detect(prev_features, agent.normalize(pgd))[2]
    watched = start == 0
    assert torch.all(logits[watched & (pgd_logits <= 0)] <= 1e-6)  # pgd's last iterate was quiet: so is its pick
    assert (logits[watched] <= 0).sum() >= (pgd_logits[watched] <= 0).sum()
    assert torch.all((adaptive - obs).abs() <= radius + 1e-6)


class FixedStart:
    """A stand-in generator that hands out one given random start."""

    def __init__(self, start):
        self.start = start

    def uniform(self, low, high, shape):
        return self.start.reshape(shape)


def test_mad_moves_the_actions_further_than_random_noise_in_the_same_ball():
    agent, obs, state, start = live_agent()
    radius = torch.full((NUM_ENVS, OBS_DIM), 0.3)

    def action_shift(kind):
        x = mixture.perturb(agent, obs, state, start, radius, [kind] * NUM_ENVS, 10, np.random.default_rng(1))
        with torch.no_grad():
            mean = lambda o: agent.action_dist(agent.step_lstm(agent.normalize(o), state, start)[0]).mean  # noqa
            return (mean(x) - mean(obs)).norm(dim=1)

    assert action_shift("mad").mean() > 2 * action_shift("random").mean()


def test_sensor_noise_changes_what_the_agent_sees_but_is_labelled_clean():
    agent, obs, state, start = live_agent()
    args = mixture.Args(attacks=("fgsm", "random"), noise_std=0.075, eps=0.15)
    attack_mask = torch.tensor([True, False] * (NUM_ENVS // 2))
    kinds = np.array([0, 0, 1, 0] * (NUM_ENVS // 4))
    attack_eps = torch.full((NUM_ENVS,), 0.1)
    noise_mask = torch.ones(NUM_ENVS, dtype=torch.bool)  # drawn everywhere, applied where not attacked
    obs_norm, clean_norm, *_, labels = mixture.rollout_step(agent, obs, state, start, attack_mask, kinds, attack_eps,
                                                            noise_mask, args, np.random.default_rng(0),
                                                            torch.zeros(NUM_ENVS, 32))
    assert torch.equal(labels, attack_mask)
    seen_raw = obs_norm * torch.sqrt(agent.obs_var + 1e-8) + agent.obs_mean  # back to raw (no clipping at these obs)
    delta = (seen_raw - obs).abs()
    assert torch.all(delta[attack_mask] <= 0.1 + 1e-4) and torch.all(delta[~attack_mask] <= 0.15 + 1e-4)
    assert torch.all(delta[~attack_mask].amax(1) > 0) and not torch.equal(obs_norm, clean_norm)
    fgsm_envs = attack_mask & torch.from_numpy(kinds == 0)
    torch.testing.assert_close(delta[fgsm_envs].amax(1), torch.full((int(fgsm_envs.sum()),), 0.1), atol=1e-4, rtol=0)


def test_with_every_piece_removed_it_trains_the_papers_algorithm_step_for_step(tmp_path):
    """--attacks fgsm --eps-range None --noise-prob 0: the same checkpoint as trident_ppo_lstm.py, bit for bit."""
    for name, flags in (("trident_ppo_lstm", []), ("trident_mixture", ["--attacks", "fgsm", "--eps-range", "None",
                                                                     "--noise-prob", "0"])):
        result = run_in_process([sys.executable, script(f"{name}.py"), *TINY, *flags, "--exp-name", name], tmp_path)
        assert result.returncode == 0, result.stderr
    (main,), (mix,) = (glob.glob(str(tmp_path / "runs" / f"*__{name}__*" / "trident.pt"))
                       for name in ("trident_ppo_lstm", "trident_mixture"))
    main, mix = torch.load(main, weights_only=True), torch.load(mix, weights_only=True)
    assert mix["algo"] == "trident_mixture" and mix["args"]["attacks"] == ("fgsm",)
    assert all(torch.equal(main["state_dict"][k], mix["state_dict"][k]) for k in main["state_dict"])


def test_the_mixture_trains_on_other_draws_than_the_paper(tmp_path):
    every_attack = ["fgsm", "pgd", "random", "mad", "adaptive"]
    result = run_in_process([sys.executable, script("trident_mixture.py"), *TINY, "--noise-prob", "0.5", "--attacks",
                             *every_attack], tmp_path)
    assert result.returncode == 0, result.stderr
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "trident.pt"))
    args = torch.load(path, weights_only=True)["args"]
    assert args["attacks"] == tuple(every_attack) and args["eps_range"] == (0.1, 0.2)
    assert mixture.Args().attacks == ("fgsm", "pgd", "random", "mad")  # the default: the pilot's mixture


@pytest.mark.parametrize("flags, message", [
    (["--eps-range", "0.2", "0.1"], "--eps-range must be two finite numbers 0 <= low <= high"),
    (["--eps-range", "-0.1", "0.1"], "--eps-range must be two finite numbers 0 <= low <= high"),
    (["--eps-range", "0.1", "inf"], "--eps-range must be two finite numbers 0 <= low <= high"),
    (["--noise-prob", "1.5"], "--noise-prob must be in [0, 1]"),
    (["--noise-std", "nan"], "--noise-std must be a finite number >= 0"),
    (["--attack-steps", "0"], "--attack-steps must be >= 1"),
    (["--attacks", "fgsm", "cw"], "--attacks"),
    (["--kappa", "-1"], "--kappa must be a finite number >= 0"),
])
def test_bad_mixture_flags_are_refused_in_one_line(flags, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, err = parse_and_check(mixture, flags, capsys, monkeypatch)
    assert code == 2 and message in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


# ---- eval.py --correct ----


def test_project_repairs_into_the_eps_ball_around_what_arrived_and_predict_takes_the_prediction():
    agent, obs, _, _ = live_agent()
    radius = torch.full((1, OBS_DIM), 0.15)
    obs_norm, obs_pred = agent.normalize(obs[:1]), agent.normalize(obs[:1] + 5 * torch.randn(1, OBS_DIM))
    assert torch.equal(episodes.repair("predict", agent, obs_pred, obs_norm, radius), obs_pred)
    projected = episodes.repair("project", agent, obs_pred, obs_norm, radius)
    raw_shift = (projected - obs_norm) * torch.sqrt(agent.obs_var + 1e-8)
    assert torch.all(raw_shift.abs() <= 0.15 + 1e-5) and torch.allclose(raw_shift.abs(), torch.full_like(raw_shift,
                                                                                                       0.15))
    near = obs_norm + 0.01  # a prediction already inside the ball is taken as it is
    assert torch.equal(episodes.repair("project", agent, near, obs_norm, radius), near)


@pytest.fixture
def trident_checkpoint(tiny_checkpoints):
    return tiny_checkpoints["trident_mixture"]


def test_a_step_is_repaired_exactly_where_the_detector_flags_it(trident_checkpoint):
    agent, _ = episodes.load(trident_checkpoint)
    radius = attacks.attack_scale(agent, 0.15, None, "raw")[0]

    def run(correct, threshold):
        setting = episodes.Setting(env_id="HalfCheetah-v5", kind="fgsm", seed=7, radius=radius, p_attack=0.3,
                                   threshold=threshold, correct=correct, repair_radius=radius, max_steps=200)
        return episodes.run_episodes(agent, setting, 1, progress=False)

    (plain,), (never,) = run("none", 0.0), run("project", float("inf"))
    assert never["corrected"] == 0 and never["ret"] == plain["ret"] and never["logits"] == plain["logits"]
    (always,) = run("project", -float("inf"))
    assert always["corrected"] == len(always["logits"]) == 199  # every step but the first (no Phi_{t-1} there)
    assert always["ret"] != plain["ret"]
    threshold = float(np.median(plain["logits"]))
    (half,) = run("predict", threshold)
    first_flag = next(t for t, logit in enumerate(plain["logits"]) if logit > threshold)
    assert half["logits"][: first_flag + 1] == plain["logits"][: first_flag + 1]  # equal until the first repair acts
    assert half["corrected"] == sum(logit > threshold for logit in half["logits"])


def test_correct_reports_the_repaired_steps_and_refuses_a_detector_without_a_prediction(trident_checkpoint, tmp_path,
                                                                                         capsys):
    out = tmp_path / "eval.json"
    code, _, err = run_eval_in_process([trident_checkpoint, "--episodes", "1", "--max-steps", "200", "--attack", "fgsm",
                                        "--calibration-episodes", "1", "--correct", "project", "--json", str(out)],
                                       capsys)
    assert code == 0, err
    (row,) = json.loads(out.read_text())["checkpoints"][0]["results"]
    assert row["correct"] == "project" and 0 < row["corrected_steps"] <= 199
    assert row["repair_eps"] == 0.15  # the training eps, not the attacker's
    ff = script("results/checkpoints/ff_ablation_seed1_2M.pt")  # its detector classifies s_t, predicts nothing
    code, _, err = run_eval_in_process([ff, "--correct", "predict"], capsys)
    assert code == 2 and "no detector that predicts" in err
    assert len(err.strip().splitlines()) == 1


def test_the_repair_ball_is_the_training_eps_whatever_the_attacker_uses(trident_checkpoint, tmp_path, capsys):
    """In an eps sweep the defender does not know the attacker's eps: --correct project keeps the training eps
    (or --repair-eps), so a row at eps 0.3 repairs inside a 0.15 ball."""
    rows = {}
    for flags in ([], ["--repair-eps", "0.3"]):
        out = tmp_path / f"repair{len(flags)}.json"
        code, _, err = run_eval_in_process([trident_checkpoint, "--episodes", "1", "--max-steps", "100", "--attack",
                                            "fgsm", "--eps", "0.3", "--calibration-episodes", "1", "--correct",
                                            "project", "--json", str(out), *flags], capsys)
        assert code == 0, err
        (rows[bool(flags)],) = json.loads(out.read_text())["checkpoints"][0]["results"]
    assert rows[False]["repair_eps"] == 0.15 and rows[True]["repair_eps"] == 0.3
    assert rows[False]["returns"] != rows[True]["returns"]  # the ball changes what the agent acts on


def test_the_lstm_cell_the_inner_attack_steps_use_is_the_agents_lstm():
    agent, obs, state, _ = live_agent()
    start = torch.tensor([0.0, 1.0] * (NUM_ENVS // 2))  # the state is reset where an episode starts, in both
    with torch.no_grad():
        expected, _ = agent.step_lstm(agent.normalize(obs), state, start)
        torch.testing.assert_close(agent.step_lstm_cell(agent.normalize(obs), state, start), expected, rtol=0,
                                   atol=1e-6)


def test_the_detector_table_sets_each_repair_beside_the_same_episodes_unrepaired(trident_checkpoint, tmp_path,
                                                                                      capsys):
    sys.path.insert(0, script("experiments"))
    import detector_table

    job = tmp_path / "job"
    for label, flags in (("main", ["--attack", "fgsm", "none", "--episodes", "3"]),
                         ("project", ["--attack", "fgsm", "--episodes", "2", "--correct", "project"]),
                         ("noisecal", ["--attack", "fgsm", "gaussian", "--episodes", "1", "--calibration-noise"]),
                         ("strong", ["--attack", "adaptive", "--episodes", "2"]),
                         ("project_adaptive", ["--attack", "adaptive", "--episodes", "1", "--correct", "project"])):
        code, _, err = run_eval_in_process([trident_checkpoint, *flags, "--calibration-episodes", "1", "--max-steps",
                                            "100", "--json", str(job / f"eval_{label}.json")], capsys)
        assert code == 0, err
    table = detector_table.main(detector_table.Args(jobs=[str(job)], out=str(tmp_path / "table")))
    (model,), (arm,) = table["models"], table["arms"]
    main = {r["attack"]: r for r in json.loads((job / "eval_main.json").read_text())["checkpoints"][0]["results"]}
    fgsm, adaptive, clean = model["rows"]
    strong = json.loads((job / "eval_strong.json").read_text())["checkpoints"][0]["results"][0]
    assert adaptive["project"]["unrepaired_mean"] == pytest.approx(strong["returns"][0])  # from its own file
    assert (fgsm["attack"], clean["attack"]) == ("fgsm", "none") and fgsm["mean"] == main["fgsm"]["mean"]
    assert fgsm["recall"] == main["fgsm"]["detection"]["calibrated"]["recall"]
    assert fgsm["project"]["unrepaired_mean"] == pytest.approx(np.mean(main["fgsm"]["returns"][:2]))
    noisy = json.loads((job / "eval_noisecal.json").read_text())["checkpoints"][0]
    assert fgsm["noisecal"]["recall"] == noisy["results"][0]["detection"]["calibrated"]["recall"]
    assert fgsm["noisecal"]["threshold"] == noisy["calibrated_threshold"] and "noisecal" not in clean
    assert 0 < fgsm["project"]["repaired_step_rate"] <= 1 and "project" not in clean
    gain = arm["repair_gain"]["project"]
    assert gain["fgsm"]["mean"] == pytest.approx(fgsm["project"]["mean"] - fgsm["project"]["unrepaired_mean"])
    assert gain["none"] is None and arm["repair_gain"]["predict"]["fgsm"] is None  # not evaluated: no cell
    assert "| job | fgsm | 3 |" in (tmp_path / "table.md").read_text()  # a folder without job.json: its name


def test_the_detector_table_averages_an_arm_over_its_seeds_and_counts_those_missing(trident_checkpoint, tmp_path,
                                                                                        capsys):
    sys.path.insert(0, script("experiments"))
    import detector_table

    first, second = tmp_path / "arm__seed1", tmp_path / "arm__seed2"  # job folders not yet complete: no job.json
    for label, flags in (("main", ["--attack", "fgsm", "none", "--episodes", "2"]),
                         ("noisecal", ["--attack", "fgsm", "--episodes", "1", "--calibration-noise"])):
        code, _, err = run_eval_in_process([trident_checkpoint, *flags, "--calibration-episodes", "1", "--max-steps",
                                            "100", "--json", str(first / f"eval_{label}.json")], capsys)
        assert code == 0, err
    second.mkdir()
    (second / "eval_main.json").write_text((first / "eval_main.json").read_text())  # seed 2: no noisecal
    (arm,) = detector_table.main(detector_table.Args(jobs=[str(first), str(second)], out=str(tmp_path / "t")))["arms"]
    main = {r["attack"]: r for r in json.loads((first / "eval_main.json").read_text())["checkpoints"][0]["results"]}
    assert arm["arm"] == "arm" and arm["seeds"] == [1, 2]
    assert arm["return"]["fgsm"] == {"mean": pytest.approx(main["fgsm"]["mean"]), "n": 2, "std": 0.0}
    clean_fpr = main["none"]["detection"]["calibrated"]["false_positive_rate"]
    assert arm["flagged"]["none"]["mean"] == pytest.approx(clean_fpr)
    assert arm["noisecal"]["fgsm"]["n"] == 1 and arm["recall"]["pgd"] is None
    assert f"| arm | 1, 2 | {main['none']['mean']:.0f} ± 0 |" in (tmp_path / "t.md").read_text()
