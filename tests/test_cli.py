"""The script through its command line, on the real HalfCheetah-v5: in this process where the test is about what
it trains (run), as its own process where it is about the process (PATH, a copy without accel/ beside it)."""
import glob
import json
import os
import re
import shutil
import subprocess
import sys

import pytest
import torch

from conftest import parse_and_check, run_in_process, script

TINY = ["--num-envs", "2", "--num-steps", "64", "--seq-len", "16", "--num-minibatches", "2", "--update-epochs", "2"]


def run(args, cwd):
    command = [sys.executable, script("trident_ppo_lstm.py"), *args, "--threads", "1"]  # 1: robust to a busy machine
    return run_in_process(command, cwd)


def test_smoke_run_writes_a_checkpoint_and_tensorboard_events(tmp_path):
    result = run([*TINY, "--total-timesteps", "2048", "--checkpoint-every", "4"], tmp_path)
    assert result.returncode == 0, result.stderr
    assert re.search(r"iter 16/16 step 2048 return \S+ det_acc [0-9.]+ SPS \d+", result.stdout)
    (run_dir,) = glob.glob(str(tmp_path / "runs" / "HalfCheetah-v5__trident_ppo_lstm__1__*"))
    assert glob.glob(os.path.join(run_dir, "events.out.tfevents.*"))
    checkpoint = torch.load(os.path.join(run_dir, "trident.pt"), weights_only=True)
    assert checkpoint["global_step"] == 2048 and checkpoint["args"]["eps"] == 0.15
    assert not glob.glob(os.path.join(run_dir, "*.tmp"))


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--eps", "-0.1"], "--eps must be a finite number >= 0"),
        (["--eps", "nan"], "--eps must be a finite number >= 0"),
        (["--learning-rate", "nan"], "--learning-rate must be a finite number > 0, got nan"),
        (["--max-grad-norm", "inf"], "--max-grad-norm must be a finite number > 0, got inf"),
        (["--ent-coef", "-0.1"], "--ent-coef must be a finite number >= 0"),
        (["--p-attack", "1.5"], "--p-attack must be in [0, 1]"),
        (["--seq-len", "30"], "--seq-len 30 must divide --num-steps 256"),
        (["--num-minibatches", "3"], "--num-minibatches 3 must divide"),
        (["--env-id", "NoSuchEnv-v0"], "--env-id 'NoSuchEnv-v0' cannot be made"),
        (["--env-id", "CartPole-v1"], "is not a Box"),
    ],
)
def test_bad_flag_exits_nonzero_with_one_line(tmp_path, flags, message, capsys, monkeypatch):
    """The start of __main__ in this process (test_scripts.py runs the command line itself once per script)."""
    import trident_ppo_lstm

    monkeypatch.chdir(tmp_path)
    code, err = parse_and_check(trident_ppo_lstm, flags, capsys, monkeypatch)
    assert code == 2 and message in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "runs").exists()


def scalars(run_dir, tag):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(run_dir)
    events.Reload()
    return [s.value for s in events.Scalars(tag)]


@pytest.mark.parametrize("accel", ["auto", "off"])
def test_first_minibatch_ratio_is_one_on_the_path_training_takes(tmp_path, accel):
    """Through a real run: Hopper falls often, so episodes start inside TBPTT sequences; at the first minibatch
    of every update the recomputed log-probs equal the acting policy's (ratio 1, approx_kl 0)."""
    result = run([*TINY, "--env-id", "Hopper-v5", "--total-timesteps", "1024", "--accel", accel, "--no-save-model"],
                 tmp_path)
    assert result.returncode == 0, result.stderr
    (run_dir,) = glob.glob(str(tmp_path / "runs" / "*"))
    assert len(scalars(run_dir, "charts/episodic_length")) > 8  # boundaries inside the sequences
    errors = scalars(run_dir, "losses/first_minibatch_ratio_error")
    assert len(errors) == 8 and max(errors) < 1e-4, errors


def test_the_script_without_accel_trains_after_one_line(tmp_path):
    """A copy of the script with its plumbing, as a user takes it: no accel/ beside it."""
    shutil.copy(script("trident_ppo_lstm.py"), tmp_path)
    shutil.copy(script("plumbing.py"), tmp_path)
    result = subprocess.run([sys.executable, "trident_ppo_lstm.py", *TINY, "--total-timesteps", "256", "--no-track",
                             "--no-save-model", "--threads", "1"], cwd=tmp_path, capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stderr
    assert result.stderr.strip().splitlines() == [
        "accelerator absent (no accel/ beside the script): running the readable PyTorch path"]
    assert "iter 2/2 step 256" in result.stdout


def test_an_edited_copy_trains_on_its_own_code(tmp_path):
    """A copy whose critic uses ReLU: accel refuses it in one line, and the run trains on the script's code."""
    source = open(script("trident_ppo_lstm.py")).read()
    critic = "layer_init(nn.Linear(hidden, hidden)), nn.Tanh(), layer_init(nn.Linear(hidden, 1), std=1.0),"
    assert source.count(critic) == 1
    (tmp_path / "edited.py").write_text(source.replace(critic, critic.replace("nn.Tanh()", "nn.ReLU()")))
    result = run_in_process([sys.executable, str(tmp_path / "edited.py"), *TINY, "--total-timesteps", "256",
                             "--no-track", "--no-save-model", "--threads", "1"], tmp_path)  # plumbing: from the root
    assert result.returncode == 0, result.stderr
    assert result.stderr.strip().splitlines() == [
        "accel: refused: agent.critic is not Linear-Tanh-Linear (['Linear', 'ReLU', 'Linear']); running the readable "
        "PyTorch path"]
    assert "iter 2/2 step 256" in result.stdout


def test_without_a_compiler_the_rollout_step_is_the_readable_one(tmp_path):
    env = {**os.environ, "PATH": str(tmp_path), "XDG_CACHE_HOME": str(tmp_path / "cache")}
    result = subprocess.run([sys.executable, script("trident_ppo_lstm.py"), *TINY, "--total-timesteps", "256",
                             "--no-track", "--no-save-model", "--threads", "1"], cwd=tmp_path, env=env,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "the C rollout step cannot be built or loaded" in result.stderr and "iter 2/2 step 256" in result.stdout


def test_an_env_that_terminates_where_it_truncates_needs_no_bootstrap(tmp_path):
    """Every env ends both ways at the same step: the set of envs to bootstrap is empty, and the loop goes on."""
    result = run([*TINY, "--env-id", "stub_envs:BothEnds-v0", "--total-timesteps", "256", "--no-track",
                  "--no-save-model"], tmp_path)  # tests/ is on this process's path
    assert result.returncode == 0, result.stderr
    assert "iter 2/2 step 256" in result.stdout


def test_non_finite_loss_stops_the_run_without_writing_a_checkpoint(tmp_path):
    result = run([*TINY, "--total-timesteps", "1024", "--learning-rate", "1e30", "--checkpoint-every", "1"], tmp_path)
    assert result.returncode == 1
    assert "non-finite loss" in result.stderr and "Traceback" not in result.stderr
    assert not glob.glob(str(tmp_path / "runs" / "*" / "trident.pt"))


def test_detection_learns_well_above_the_all_clean_baseline(tmp_path):
    """eps 1.0 is easy to see: within ~40k steps (4 epochs per update, about a minute here) the rollout's detection
    accuracy must beat the all-clean baseline 1 - p_attack = 0.7 by a wide margin. Constant learning rate:
    annealed to 0 over a 20-iteration run, it would freeze the detector before it has learned."""
    result = run(["--eps", "1.0", "--total-timesteps", "40960", "--update-epochs", "4", "--no-anneal-lr",
                  "--no-save-model"], tmp_path)
    assert result.returncode == 0, result.stderr
    accuracies = [float(a) for a in re.findall(r"det_acc ([0-9.]+)", result.stdout)]
    assert len(accuracies) == 20
    assert sum(accuracies[-3:]) / 3 > 0.9, accuracies


def test_the_profile_splits_a_tiny_atla_run_into_its_pieces(tmp_path, monkeypatch):
    """benchmarks/profile_cpu.py on a tiny trident_atla run, in this process: every piece found and within the total
    (no timing asserted), and a missing script refused in one line."""
    from conftest import TINY_FLAGS

    monkeypatch.syspath_prepend(os.path.dirname(script("benchmarks/profile_cpu.py")))
    import profile_cpu

    monkeypatch.chdir(tmp_path)
    out = tmp_path / "profile.json"
    flags = [script("trident_atla.py"), *TINY_FLAGS["trident_atla"], "--threads", "1", "--json", str(out)]
    monkeypatch.setattr(sys, "argv", ["profile_cpu.py", *flags])
    profile_cpu.main()
    report = json.loads(out.read_text())
    pieces = report["pieces"]
    assert 0 <= pieces.pop("imports (once per run)") <= report["total_cpu_seconds"]  # ~0 here: all imported already
    assert all(0 < seconds <= report["total_cpu_seconds"] for seconds in pieces.values()), pieces
    assert pieces["  perturb: the gradient attacks"] <= pieces["rollout_step: attacks, LSTM step, action"]
    monkeypatch.setattr(sys, "argv", ["profile_cpu.py", "no_such_script.py"])
    with pytest.raises(SystemExit, match="give a script to profile"):
        profile_cpu.main()
    monkeypatch.setattr(sys, "argv", ["profile_cpu.py", script("trident_atla.py"), "--json"])
    with pytest.raises(SystemExit, match="--json needs a file"):
        profile_cpu.main()


def test_the_update_floor_counts_the_flops_of_the_scripts_own_step(monkeypatch, capsys):
    """benchmarks/atla_floor.py counts FLOPs on the LSTM cell's equations: they must give the script's unroll (an
    episode start inside a sequence), the regularizer must add FLOPs beyond the main pass and its SGLD, and the
    ceiling must be 4096 env steps over 40 minibatch steps (no timing asserted); bad flags get one line, exit 2."""
    monkeypatch.syspath_prepend(os.path.dirname(script("benchmarks/atla_floor.py")))
    import atla_floor
    import torch
    import trident_atla

    torch.manual_seed(0)
    agent = trident_atla.Agent(17, 6, 32)
    obs, starts = torch.randn(8, 3, 17), torch.zeros(8, 3)
    starts[4, 1] = 1
    init = (torch.randn(1, 3, 32), torch.randn(1, 3, 32))
    torch.testing.assert_close(atla_floor.cell_unroll(agent, obs, starts, init),
                               trident_atla.Agent.unroll(agent, obs, starts, init))
    threads = torch.get_num_threads()
    try:
        report = atla_floor.measure(repeats=1)
    finally:
        torch.set_num_threads(threads)
    gflop, ms = report["gflop"], report["milliseconds"]
    assert gflop["the whole minibatch step"] > gflop["main forward and backward"] + gflop["two SGLD steps"] > 0
    assert report["sps_ceiling_from_the_update"] == pytest.approx(4096 / (40 * ms["the whole minibatch step"] / 1e3))
    for flags, message in ((["--repeats", "0"], "--repeats must be at least 1"),
                           (["--script-steps", "100"], "--script-steps must be 0 or at least 4096")):
        monkeypatch.setattr(sys, "argv", ["atla_floor.py", *flags])
        with pytest.raises(SystemExit) as exit_info:
            atla_floor.main()
        assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_benchmark_runs_its_entries_and_writes_json(tmp_path):
    """The benchmark's plumbing (no timing is asserted): the two floors and TRIDENT, one round, one rollout."""
    out = tmp_path / "bench.json"
    command = [sys.executable, script("benchmarks/bench.py"), "--steps", "2048", "--repeats", "1", "--threads", "1",
               "--only", "random", "random_bare", "trident_default", "--json", str(out)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    report = json.loads(out.read_text())
    trident = report["results"]["trident_default"]
    assert set(trident["phase_seconds"]) == {"rollout", "update"} and trident["accel"][0].startswith("accel: using")
    assert trident["sps"] > 0 and len(trident["sps_samples"]) == 1 and report["results"]["random"]["sps"] > 0
    assert report["results"]["random_bare"]["sps"] > 0
    assert "x random actions, TRIDENT's vector env" in result.stdout
    assert "x random actions, bare SyncVectorEnv" in result.stdout
