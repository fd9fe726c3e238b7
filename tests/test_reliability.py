"""What a run promises: it resumes after a kill, a seed reproduces it, bad input gets one line and no traceback."""
import glob
import importlib
import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import episodes
from conftest import parse_and_check, run_in_process, run_script, script

TRIDENT_FAMILY = ["trident_ppo_lstm", "nodetect_ablation", "ff_ablation", "trident_mixture"]
FF_TINY = ["--num-envs", "2", "--num-steps", "64", "--num-minibatches", "2", "--update-epochs", "1", "--threads", "1"]
TINY = {
    "trident_ppo_lstm": [*FF_TINY, "--seq-len", "16"],
    "nodetect_ablation": [*FF_TINY, "--seq-len", "16"],
    "ff_ablation": FF_TINY,
    "trident_mixture": [*FF_TINY, "--seq-len", "16"],
    "sb3_baseline": ["--no-progress"],
}
CHECKPOINT = {"trident_ppo_lstm": "trident.pt", "nodetect_ablation": "trident.pt", "ff_ablation": "trident.pt",
              "trident_mixture": "trident.pt", "sb3_baseline": "sb3_baseline.pt"}


def scalars(run_dir, tag):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(run_dir)
    events.Reload()
    return [(s.step, s.value) for s in events.Scalars(tag)]


def checkpoint_step(path):
    try:
        return torch.load(path, weights_only=True)["global_step"]
    except (FileNotFoundError, EOFError, RuntimeError):
        return -1


@pytest.mark.parametrize("name", ["trident_ppo_lstm", "sb3_baseline"])  # the copies share the main script's resume
def test_a_run_killed_mid_iteration_resumes_and_finishes_at_the_requested_step(name, tmp_path):  # (test_scripts.py)
    """SIGKILL while training, once a checkpoint past a few intervals exists; --resume then finishes the run, in
    the same folder, having lost at most one checkpoint interval, with each step logged once."""
    sb3 = name == "sb3_baseline"
    total, log_every, interval = (4096, 512, 1024) if sb3 else (2048, 128, 256)  # env steps
    every = str(interval) if sb3 else str(interval // log_every)  # sb3: env steps; the others: iterations
    tag = "time/fps" if sb3 else "charts/SPS"  # logged once per rollout
    flags = [*TINY[name], "--total-timesteps", str(total), "--checkpoint-every", every]
    proc = subprocess.Popen([sys.executable, script(f"{name}.py"), *flags], cwd=tmp_path, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and not glob.glob(str(tmp_path / "runs" / "*" / CHECKPOINT[name])):
        time.sleep(0.2)
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / CHECKPOINT[name]))
    while time.time() < deadline and checkpoint_step(path) < (2 if sb3 else 3) * interval:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    run_dir = os.path.dirname(path)
    logged, saved = max(step for step, _ in scalars(run_dir, tag)), checkpoint_step(path)
    assert 0 < saved < total and logged - saved < interval  # at most one checkpoint interval lost
    resumed = subprocess.run([sys.executable, script(f"{name}.py"), "--resume", path], cwd=tmp_path,
                             capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    assert torch.load(path, weights_only=True)["global_step"] == total
    assert glob.glob(str(tmp_path / "runs" / "*")) == [run_dir]  # the same run folder
    assert [step for step, _ in scalars(run_dir, tag)] == list(range(log_every, total + 1, log_every))


@pytest.mark.parametrize("name", TRIDENT_FAMILY + ["sb3_baseline"])
@pytest.mark.parametrize("content", [b"", b"PK\x03\x04 not really a zip", b"\x80\x02}q\x00."])
def test_a_corrupt_or_truncated_checkpoint_is_refused_in_one_line(name, content, tmp_path, capsys, monkeypatch):
    (tmp_path / "bad.pt").write_bytes(content)
    monkeypatch.chdir(tmp_path)
    code, err = parse_and_check(importlib.import_module(name), ["--resume", str(tmp_path / "bad.pt")], capsys,
                                monkeypatch)
    assert code == 2 and "--resume" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "runs").exists()


def test_a_truncated_real_checkpoint_is_refused_and_left_as_it_is(tiny_checkpoints, tmp_path, capsys, monkeypatch):
    data = open(tiny_checkpoints["trident_ppo_lstm"], "rb").read()
    path = str(tmp_path / "trident.pt")
    open(path, "wb").write(data[: len(data) // 2])
    code, err = parse_and_check(importlib.import_module("trident_ppo_lstm"), ["--resume", path], capsys, monkeypatch)
    assert code == 2 and "not a readable checkpoint" in err
    assert open(path, "rb").read() == data[: len(data) // 2]


@pytest.mark.parametrize("name, accel", [("trident_ppo_lstm", "off"), ("trident_ppo_lstm", "auto"),
                                         ("ff_ablation", None)])  # ff: its own update (flat minibatches)
def test_the_same_seed_gives_the_same_losses(name, accel, tmp_path):
    flags = [*TINY[name], "--total-timesteps", "512", "--no-save-model", "--seed", "3"]
    if accel:  # ff_ablation has no accelerator
        flags += ["--accel", accel]
    runs = []
    for k in range(2):  # one after the other in this process, one thread each
        (tmp_path / str(k)).mkdir()
        code, _, err = run_script(script(f"{name}.py"), flags, tmp_path / str(k))
        assert code == 0, err
        (run_dir,) = glob.glob(str(tmp_path / str(k) / "runs" / "*"))
        runs.append({tag: scalars(run_dir, tag) for tag in ("losses/value_loss", "losses/policy_loss",
                                                            "losses/approx_kl", "losses/explained_variance")})
    assert len(runs[0]["losses/value_loss"]) == 4
    assert runs[0] == runs[1]  # bit for bit: one thread count, so no sum is reordered


# ---- bad input, fuzzed: one line naming the problem, exit status 2, before anything is written ----

COUNT_FLAGS = ["--num-envs", "--num-steps", "--num-minibatches", "--update-epochs", "--hidden", "--threads",
               "--total-timesteps"]
FLOAT_FLAGS = ["--eps", "--p-attack", "--learning-rate", "--gamma", "--gae-lambda", "--max-grad-norm", "--focal-alpha",
               "--clip-coef", "--ent-coef", "--vf-coef", "--lambda-d", "--pred-coef", "--focal-gamma", "--log-std-init",
               "--target-kl"]
BAD_FLOATS = st.sampled_from(["nan", "inf", "-inf", "1e999", "abc", "", "0x", "1,5", "--"])  # bad for every float flag
NEGATIVE = st.floats(max_value=-1e-6, allow_nan=False, allow_infinity=False).map(repr)  # bad but for --log-std-init
BAD_COUNTS = st.one_of(st.integers(max_value=0).map(str), st.sampled_from(["1.5", "abc", "", "nan", "1e3x"]))


BAD_ENV_IDS = st.one_of(st.sampled_from(["CartPole-v1", "NoSuchEnv-v0", "", "FrozenLake-v1", "Taxi-v3", "a:b"]),
                        st.text(alphabet="abcXYZ-_0123456789", min_size=1, max_size=12).map(lambda s: f"Fuzz{s}"))
BAD_CHOICES = st.tuples(st.sampled_from(["--no-such-flag", "--attack-space", "--tbptt-init", "--accel"]),
                        st.sampled_from(["x", "", "1"]))  # a flag a copy lacks is refused as unknown


@pytest.mark.parametrize("name", TRIDENT_FAMILY)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(flag_value=st.one_of(st.tuples(st.sampled_from(FLOAT_FLAGS), BAD_FLOATS),
                            st.tuples(st.sampled_from(FLOAT_FLAGS[:-2]), NEGATIVE),
                            st.tuples(st.sampled_from(COUNT_FLAGS), BAD_COUNTS),
                            st.tuples(st.just("--env-id"), BAD_ENV_IDS), BAD_CHOICES))
def test_bad_flags_of_every_trident_script_get_one_line_and_exit_2(name, flag_value, capsys, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    code, err = parse_and_check(importlib.import_module(name), list(flag_value), capsys, monkeypatch)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, (flag_value, err)
    assert not os.path.exists(tmp_path / "runs")


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(flag_value=st.one_of(st.tuples(st.sampled_from(["--total-timesteps", "--threads", "--checkpoint-every"]),
                                      st.sampled_from(["-5", "abc", "", "1.5", "nan"])),
                            st.tuples(st.just("--env-id"), BAD_ENV_IDS)))
def test_bad_flags_of_the_sb3_baseline_get_one_line_and_exit_2(flag_value, capsys, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    code, err = parse_and_check(importlib.import_module("sb3_baseline"), list(flag_value), capsys, monkeypatch)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, (flag_value, err)
    assert not os.path.exists(tmp_path / "runs")


@pytest.fixture
def real_checkpoint(tiny_checkpoints):
    return tiny_checkpoints["trident_ppo_lstm"]


def corruptions():
    def truncated(data, checkpoint, n):
        return data[: n % max(len(data), 1)]

    def flipped(data, checkpoint, n):
        data = bytearray(data)
        for k in range(8):
            data[(n * 7919 + k * 104729) % len(data)] ^= 0xFF
        return bytes(data)

    def missing_key(data, checkpoint, n):
        keys = sorted(checkpoint)
        del checkpoint[keys[n % len(keys)]]
        return checkpoint

    def nonfinite_weight(data, checkpoint, n):
        names = sorted(k for k, v in checkpoint["state_dict"].items() if v.is_floating_point())
        tensor = checkpoint["state_dict"][names[n % len(names)]]
        tensor.view(-1)[n % tensor.numel()] = (float("nan"), float("inf"), -float("inf"))[n % 3]
        return checkpoint

    def foreign(data, checkpoint, n):
        return ({"weights": torch.zeros(3)}, [1, 2, 3], "text", {"algo": "dqn"}, {"algo": 7})[n % 5]

    def other_env(data, checkpoint, n):
        checkpoint["env_id"] = ("Hopper-v5", "Ant-v5", "NoSuchEnv-v0", "CartPole-v1", "Pendulum-v1")[n % 5]
        return checkpoint

    return st.sampled_from([truncated, flipped, missing_key, nonfinite_weight, foreign, other_env])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(corrupt=corruptions(), n=st.integers(min_value=0, max_value=10**6))
def test_eval_refuses_every_damaged_checkpoint_in_one_line(real_checkpoint, corrupt, n, tmp_path, capsys):
    data = open(real_checkpoint, "rb").read()
    damaged = corrupt(data, torch.load(real_checkpoint, weights_only=True), n)
    path = tmp_path / f"damaged_{n}.pt"
    if isinstance(damaged, bytes):
        path.write_bytes(damaged)
    else:
        torch.save(damaged, path)
    if corrupt.__name__ == "missing_key" and damaged.keys() >= {"algo", "env_id", "args", "state_dict", "obs_dim",
                                                                "act_dim", "hidden"}:
        return  # a key eval does not need (versions, iteration, ...): the checkpoint is still good
    if corrupt.__name__ == "flipped":
        try:  # a flip inside a tensor's data keeps the file readable: only non-finite values must be refused
            loaded = torch.load(path, map_location="cpu", weights_only=True)  # as eval.py loads it
            if all(torch.isfinite(t).all() for t in loaded["state_dict"].values() if t.is_floating_point()):
                return
        except Exception:
            pass
    with pytest.raises(SystemExit) as exit_info:
        episodes.load(str(path))
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err


@pytest.mark.parametrize("edit, message", [
    (lambda c: c["args"].update(no_such_flag=1), "its args are not this script's flags"),
    (lambda c: c["state_dict"].pop("critic.0.weight"), "does not fit this agent"),
    (lambda c: c["resume"].pop("optimizer"), "does not fit this agent"),
])
def test_a_readable_checkpoint_that_does_not_fit_is_refused_in_one_line(edit, message, tiny_checkpoints, tmp_path):
    checkpoint = torch.load(tiny_checkpoints["trident_ppo_lstm"], weights_only=True)
    edit(checkpoint)
    torch.save(checkpoint, tmp_path / "edited.pt")
    result = run_in_process([sys.executable, script("trident_ppo_lstm.py"), "--resume", str(tmp_path / "edited.pt")],
                            tmp_path)
    assert result.returncode == 2 and message in result.stderr and "Traceback" not in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
