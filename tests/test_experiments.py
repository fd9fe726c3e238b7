"""The sweep runner and the aggregation, on tiny real runs of the scripts (HalfCheetah-v5)."""
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from conftest import ROOT, run_in_process, run_script

sys.path.insert(0, os.path.join(ROOT, "experiments"))
import aggregate  # noqa: E402
import sweep  # noqa: E402

TINY = ["num-envs=2", "num-steps=256", "seq-len=16", "num-minibatches=2", "update-epochs=1", "total-timesteps=1024"]
TINY_FF = ["num-envs=2", "num-steps=256", "num-minibatches=2", "update-epochs=1", "total-timesteps=1024"]
EVALS = ["quick=--attack fgsm none --episodes 2 --calibration-episodes 1 --max-steps 100",
         "grid=--attack fgsm --episodes 1 --calibration-episodes 1 --eps 0.05 0.15 --max-steps 100"]


def jobs(results, name, scripts, grid, seeds=(1, 2), evals=EVALS):
    return sweep.expand(sweep.Args(name=name, scripts=scripts, seeds=list(seeds), grid=grid, evals=evals,
                                   results=str(results)))


def run_logged_in_process(command, cwd, log):
    """sweep.run_logged, with the script run in this process: the job's logic (resume, attempts, records) is the
    sweep's own; a real process per command is tested by the submitit and new-label tests."""
    import shlex

    assert command[0] == sys.executable
    with open(log, "a") as out:
        out.write(f"\n$ {shlex.join(command)}\n")
    code, stdout, stderr = run_script(command[1], command[2:], cwd)
    with open(log, "a") as out:
        out.write(stdout + stderr)
    return code


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    """Two arms (TRIDENT, FF ablation) x two seeds, trained and evaluated for real through run_job."""
    results = tmp_path_factory.mktemp("sweeps")
    todo = jobs(results, "tiny", ["trident_ppo_lstm.py"], TINY) + jobs(results, "tiny", ["ff_ablation.py"], TINY_FF)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(sweep, "run_logged", run_logged_in_process)
        reports = [sweep.run_job(job) for job in todo]
    assert [r["status"] for r in reports] == ["complete"] * 4, reports
    return results / "tiny", todo


def test_the_grid_expands_to_every_combination_seed_by_seed():
    todo = jobs("/tmp/unused", "g", ["trident_ppo_lstm.py", "ff_ablation.py"], ["update-epochs=5,10", "gamma=0.99"],
                seeds=(3, 4))
    assert len(todo) == 2 * 2 * 2
    assert [(j["script"], j["flags"]["update-epochs"], j["seed"]) for j in todo[:4]] == [
        ("trident_ppo_lstm.py", "5", 3), ("trident_ppo_lstm.py", "10", 3), ("ff_ablation.py", "5", 3),
        ("ff_ablation.py", "10", 3)]  # every arm once per seed: ABAB
    assert todo[0]["train"][-4:] == ["--update-epochs", "5", "--gamma", "0.99"]
    assert todo[0]["name"] == "trident_ppo_lstm__HalfCheetah-v5__update-epochs=5_gamma=0.99__seed3"
    assert len({j["name"] for j in todo}) == len(todo)
    (several,) = jobs("/tmp/unused", "g", ["trident_mixture.py"], ["attacks=fgsm+adaptive"], seeds=(1,))
    assert several["train"][-3:] == ["--attacks", "fgsm", "adaptive"] and "attacks=fgsm+adaptive" in several["name"]


@pytest.mark.parametrize("argv, message", [
    (["--grid", "update-epochs"], "is not FLAG=V1,V2"),
    (["--grid", "attacks=fgsm+"], "is not FLAG=V1,V2"),
    (["--grid", "a=1", "a=2"], "names 'a' twice"),
    (["--evals", "bad label=--episodes 2"], "is not LABEL=EVAL.PY FLAGS"),
    (["--scripts", "nope.py"], "no script 'nope.py'"),
    (["--workers", "0"], "must be >= 1"),
    (["--bogus"], "Unrecognized options: --bogus"),
])
def test_bad_sweep_flags_give_one_line(argv, message):
    run = run_in_process([sys.executable, os.path.join(ROOT, "experiments", "sweep.py"), "--name", "x", "--dry-run",
                          *argv], ROOT)
    assert run.returncode == 2 and run.stderr.count("\n") == 1 and message in run.stderr, run.stderr


def test_a_bad_sweep_flag_gives_one_line_when_stdout_is_not_utf8_either():
    """tyro draws its error box in ASCII there: the one line is still the message, not the rule across the box."""
    run = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "sweep.py"), "--name", "x", "--bogus"],
                         capture_output=True, text=True, env={**os.environ, "PYTHONIOENCODING": "ascii"})
    assert run.returncode == 2 and run.stderr == "sweep.py: error: Unrecognized options: --bogus\n", run.stderr


def test_a_rerun_skips_complete_jobs(tiny_sweep):
    _, todo = tiny_sweep
    before = Path(todo[0]["folder"], "train.log").read_text()
    assert sweep.run_job(todo[0]) == {"job": todo[0]["name"], "status": "complete", "skipped": True}
    assert Path(todo[0]["folder"], "train.log").read_text() == before
    assert all(sweep.state_of(job) == "complete" for job in todo)


def test_a_new_evaluation_label_runs_only_that_evaluation(tiny_sweep):
    _, todo = tiny_sweep
    folder = Path(todo[0]["folder"])
    before = {name: (folder / name).read_text() for name in ("train.log", "eval_quick.json", "eval_grid.json")}
    extra = sweep.parse_evals(["extra=--attack random --episodes 1 --max-steps 50"])
    job = dict(todo[0], evals=todo[0]["evals"] + extra)
    assert not sweep.complete(job) and sweep.complete(todo[0])
    assert sweep.run_job(job)["status"] == "complete"
    assert {name: (folder / name).read_text() for name in before} == before
    assert json.loads((folder / "job.json").read_text())["evals"] == ["extra", "grid", "quick"]
    assert json.loads((folder / "eval_extra.json").read_text())["checkpoints"][0]["results"][0]["attack"] == "random"


def test_an_interrupted_job_resumes_training_from_its_checkpoint_and_runs_only_the_missing_eval(tmp_path,
                                                                                                 monkeypatch):
    monkeypatch.setattr(sweep, "run_logged", run_logged_in_process)
    job = jobs(tmp_path, "resume", ["trident_ppo_lstm.py"], TINY + ["checkpoint-every=1"], seeds=(1,))[0]
    assert sweep.run_job(job)["status"] == "complete"
    folder = Path(job["folder"])
    for name in ("job.json", "train.json", "eval_grid.json"):  # as if killed in training, after a checkpoint
        (folder / name).unlink()
    first = json.loads((folder / "attempts.json").read_text())[0]  # a kill leaves the attempt open: no seconds
    newest = Path(sweep.checkpoint_of(folder)).stat().st_mtime
    (folder / "attempts.json").write_text(json.dumps([dict(first, started=newest - 7.0, seconds=None)]))
    quick = (folder / "eval_quick.json").read_text()
    assert sweep.state_of(job) == "started"
    assert sweep.run_job(job)["status"] == "complete"
    log = (folder / "train.log").read_text()
    assert log.count("\n$ ") == 2 and "--resume" in log.split("\n$ ")[-1]
    assert (folder / "eval_quick.json").read_text() == quick  # complete evaluations are kept
    assert json.loads((folder / "train.json").read_text())["attempts"] == 2
    killed, resumed = json.loads((folder / "attempts.json").read_text())
    assert killed["killed"] and killed["seconds"] == pytest.approx(7.0)  # counted up to its newest checkpoint
    total = json.loads((folder / "train.json").read_text())["seconds"]
    assert total == pytest.approx(7.0 + resumed["seconds"]) and resumed["seconds"] > 0
    assert len(list(folder.glob("runs/*"))) == 1


def test_a_job_trained_with_other_flags_is_refused_not_mixed(tiny_sweep):
    _, todo = tiny_sweep
    job = dict(todo[0], train=todo[0]["train"] + ["--gamma", "0.9"])
    (Path(job["folder"]) / "job.json").rename(Path(job["folder"]) / "job.json.keep")
    try:
        report = sweep.run_job(job)
    finally:
        (Path(job["folder"]) / "job.json.keep").rename(Path(job["folder"]) / "job.json")
    assert report["status"] == "failed" and "trained with other flags" in report["message"]


def test_the_submitit_local_path_runs_a_job_and_reports_a_failed_one_with_its_log(tmp_path):
    good = jobs(tmp_path, "local", ["trident_ppo_lstm.py"], TINY, seeds=(1,), evals=[])  # evals: tests above
    bad = jobs(tmp_path, "local", ["trident_ppo_lstm.py"], TINY + ["p-attack=2"], seeds=(1,), evals=[EVALS[0]])
    reports = sweep.launch(sweep.Args(name="local", results=str(tmp_path), workers=2), bad + good)
    by_job = {r["job"]: r for r in reports}
    assert by_job[good[0]["name"]]["status"] == "complete"
    failed = by_job[bad[0]["name"]]
    assert failed["status"] == "failed" and failed["part"] == "train"
    assert failed["log"].endswith("train.log")
    assert any("--p-attack must be in [0, 1]" in line for line in failed["tail"])
    assert list((tmp_path / "local" / "submitit").glob("*_result.pkl"))  # it went through submitit


def test_welch_t_test_matches_the_formula_on_known_inputs():
    a, b = [4.1, 5.0, 6.2, 5.5, 4.8], [6.0, 7.5, 5.9, 8.1, 7.2]
    va, vb = np.var(a, ddof=1) / len(a), np.var(b, ddof=1) / len(b)
    t = (np.mean(a) - np.mean(b)) / math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))  # Welch-Satterthwaite
    result = aggregate.welch(a, b)
    assert result["t"] == pytest.approx(t) and result["p"] == pytest.approx(2 * stats.t.sf(abs(t), df))
    assert aggregate.welch([1.0], b) is None


def test_iqm_is_the_mean_of_the_middle_half_and_its_interval_holds_it():
    assert aggregate.iqm(np.arange(1, 9)) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    rng = np.random.default_rng(0)
    point, low, high = aggregate.iqm_interval([rng.normal(100 * k, 10, 50) for k in range(5)], resamples=500)
    assert low < point < high and low > 0 and high < 400


def test_the_aggregate_of_real_runs_matches_their_eval_files(tiny_sweep, tmp_path):
    folder, todo = tiny_sweep
    out = tmp_path / "table"
    aggregate.main(aggregate.Args(sweeps=[str(folder)], out=str(out), compare=["trident_ppo_lstm:ff_ablation"],
                                  labels=["quick", "grid"], figure3="grid", curves=True, bootstrap=200))
    table = json.loads(Path(f"{out}.json").read_text())
    trident = [j for j in todo if j["script"] == "trident_ppo_lstm.py"]
    fgsm_means = [next(r["mean"] for r in json.loads((Path(j["folder"]) / "eval_quick.json").read_text())
                       ["checkpoints"][0]["results"] if r["attack"] == "fgsm") for j in trident]
    row = next(s for s in table["summary"] if s["arm"] == trident[0]["arm"] and s["label"] == "quick"
               and s["attack"] == "fgsm")
    assert row["runs"] == 2 and row["seeds"] == [1, 2]
    assert row["mean"] == pytest.approx(np.mean(fgsm_means)) and row["std"] == pytest.approx(np.std(fgsm_means, ddof=1))
    assert row["detection_accuracy"] is not None and 0.0 <= row["balanced_accuracy"] <= 1.0
    assert row["episodes"] == 4 and row["failed_episodes"] == 4  # 2 runs x 2 episodes, untrained: all fail
    recalls = [next(r["detection"]["calibrated"]["recall"] for r in json.loads(
        (Path(j["folder"]) / "eval_quick.json").read_text())["checkpoints"][0]["results"] if r["attack"] == "fgsm")
        for j in trident]
    assert row["calibrated_recall"] == pytest.approx(np.mean(recalls)) and row["correct"] == "none"
    assert "## At the calibrated threshold" in Path(f"{out}.md").read_text()
    assert len(table["runs"]) == 4 * (2 + 2)  # 4 jobs x (quick: fgsm, none; grid: two eps)
    test = next(t for t in table["tests"] if t["label"] == "quick" and t["attack"] == "fgsm")
    ff_means = [r["mean"] for r in table["runs"] if r["arm"].startswith("ff_ablation") and r["label"] == "quick"
                and r["attack"] == "fgsm"]
    assert test["return"]["p"] == pytest.approx(stats.ttest_ind(fgsm_means, ff_means, equal_var=False).pvalue)
    assert "| trident_ppo_lstm__HalfCheetah-v5__" in Path(f"{out}.md").read_text()
    for png in ("figure3", "curves"):
        assert Path(f"{out}_{png}.png").stat().st_size > 10_000


def test_aggregate_keeps_only_the_arms_and_seeds_asked_for(tiny_sweep):
    folder, _ = tiny_sweep
    runs = aggregate.load_runs([str(folder)], only=["ff_ablation"], seeds=[2], labels=["quick"])
    assert {(r["arm"].split("__")[0], r["seed"], r["label"]) for r in runs} == {("ff_ablation", 2, "quick")}


@pytest.mark.parametrize("tool, argv, message", [
    ("aggregate.py", ["x", "--bogus"], "aggregate.py: error: Unrecognized options: --bogus"),
    ("tune_defaults.py", ["--round", "9"], "tune_defaults.py: error: --round must be one of"),
    ("failed_episodes.py", [], "failed_episodes.py: error: Missing from"),
    ("sweep.py", [], "sweep.py: error: Missing from"),
    ("memory_drift.py", ["x.pt", "--bogus"], "memory_drift.py: error: Unrecognized options: --bogus"),
])
def test_the_experiment_tools_refuse_bad_flags_in_one_line(tool, argv, message, tmp_path):
    run = run_in_process([sys.executable, os.path.join(ROOT, "experiments", tool), *argv], tmp_path)
    assert run.returncode == 2 and run.stderr.count("\n") == 1 and message in run.stderr, run.stderr


def test_aggregate_refuses_a_folder_without_complete_jobs(tmp_path):
    run = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "aggregate.py"), str(tmp_path)],
                         capture_output=True, text=True)
    assert run.returncode == 2 and "no complete job" in run.stderr and run.stderr.count("\n") == 1


def test_a_flip_is_the_torso_pitch_passing_a_right_angle():
    import failed_episodes

    pitch = np.concatenate([0.5 * np.sin(np.arange(100)), np.linspace(0.5, 3.2, 20), np.full(80, 3.2)])
    obs = np.zeros((200, 17))
    obs[:, failed_episodes.PITCH], obs[:, failed_episodes.VELOCITY] = pitch, np.r_[np.full(110, 5.0), np.zeros(90)]
    row, _, _ = failed_episodes.describe({"observations": list(obs), "ret": -300.0, "length": 200})
    first = int(np.argmax(np.abs(pitch) > np.pi / 2))
    assert row["flipped"] and row["flip_step"] == first and row["steps_on_back"] == 200 - first
    assert row["velocity_after"] == pytest.approx(obs[first:, failed_episodes.VELOCITY].mean())
    upright = failed_episodes.describe({"observations": list(obs[:100]), "ret": 4000.0, "length": 100})[0]
    assert not upright["flipped"] and upright["flip_step"] is None


def test_the_noise_bound_uses_the_clipped_noises_faces_and_beats_the_energy_alone(tmp_path):
    """A step with a coordinate exactly on the box's face is surely noise (the uniform attack never lands there):
    the Neyman-Pearson test uses that, so it catches at least as much of `random` as the energy test at every
    rate, and the share of such noise vectors is 1 - (1 - 2 Phi(-eps / noise_std))^obs_dim."""
    import noise_bound

    rows = noise_bound.main(noise_bound.Args(samples=40_000, json=str(tmp_path / "bound.json")))
    for row in rows:
        assert row["random_recall"] >= row["random_recall_energy_only"]
    assert rows[1]["random_recall"] > 0.75 > 0.5 > rows[1]["random_recall_energy_only"]  # 5% of noise flagged
    faces = json.loads((tmp_path / "bound.json").read_text())["noise_on_a_face"]
    assert faces == pytest.approx(1 - (1 - 2 * stats.norm.cdf(-2.0)) ** 17, abs=0.01)


def test_the_table1_and_strong_attack_tables_are_recomputed_from_the_committed_files(tmp_path, monkeypatch):
    """experiments/table1_reeval.py and strong_table.py on the committed eval files: every model matched with its
    old evaluation on the same episodes, and the Welch test and the same-episode changes recomputed here."""
    import strong_table
    import table1_reeval

    results = Path(ROOT) / "results" / "evaluations"
    monkeypatch.setattr(sys, "argv", ["table1_reeval.py", str(results / "table1_blocks" / "trident.json"),
                                      str(results / "table1_blocks" / "sb3.json"), "--out", str(tmp_path / "t1")])
    table1_reeval.main()
    table = json.loads((tmp_path / "t1.json").read_text())
    assert len(table["models"]) == 16 and all(m["inside_old_spread"] for m in table["models"])
    trident = [m["new_mean"] for m in table["models"] if m["algo"] == "trident_ppo_lstm" and m["attack"] == "fgsm"]
    sb3 = [m["new_mean"] for m in table["models"] if m["algo"] == "sb3_baseline" and m["attack"] == "fgsm"]
    (fgsm,) = [t for t in table["welch"] if t["attack"] == "fgsm"]
    assert fgsm["p"] == pytest.approx(stats.ttest_ind(trident, sb3, equal_var=False).pvalue)
    monkeypatch.setattr(sys, "argv", ["strong_table.py", str(results / "strong_pgd" / "default_seed1.json"),
                                      "--out", str(tmp_path / "strong")])
    strong_table.main()
    (model,) = json.loads((tmp_path / "strong.json").read_text())["models"]
    report = json.loads((results / "strong_pgd" / "default_seed1.json").read_text())["checkpoints"][0]["results"]
    rows = {r["attack"]: r for r in report}
    pgd = next(r for r in model["rows"] if r["source"] == "now" and r["attack"] == "pgd")
    clean = np.mean(rows["none"]["returns"])
    assert pgd["vs_clean"] == pytest.approx((rows["pgd"]["mean"] - clean) / clean)


def test_memory_drift_reruns_evals_attacked_episodes_and_a_feed_forward_agent_has_no_memory(tiny_checkpoints):
    """experiments/memory_drift.py: its attacked run gives eval.py's returns to the bit; for a feed-forward agent
    its "memory only" run is the clean run and its "current input only" run the attacked one."""
    import attacks
    import episodes
    import memory_drift

    for name in ("trident_ppo_lstm", "ff_ablation"):
        report = memory_drift.main(memory_drift.Args(checkpoint=tiny_checkpoints[name], attack="random", episodes=3,
                                                     block_size=2, max_steps=30))
        agent, _ = episodes.load(tiny_checkpoints[name])
        radius, _ = attacks.attack_scale(agent, 0.15, None, "normalized")
        returns = {kind: [r["ret"] for r in episodes.run_episodes(
            agent, episodes.Setting(env_id="HalfCheetah-v5", kind=kind, seed=1_000_000, radius=radius, p_attack=1.0,
                                   max_steps=30), 3, block_size=2, progress=False)] for kind in ("random", "none")}
        runs, drift = report["runs"], report["drift"]
        assert runs["attacked"]["returns"] == returns["random"]
        if name == "ff_ablation":
            assert runs["memory only"]["returns"] == returns["none"]
            assert runs["current input only"]["returns"] == returns["random"] and drift["h_ratio"] == 1.0
        else:  # the LSTM carries the perturbations: its memory moves further than one step moves it
            assert runs["memory only"]["returns"] != returns["none"] and drift["h_ratio"] > 1.0
