import os
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
torch.set_num_threads(1)  # the suite runs on two pytest-xdist workers, one per core


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def script(name):
    return os.path.join(ROOT, name)


TINY_FLAGS = {  # the smallest run of each script that trains and writes a checkpoint
    "trident_ppo_lstm": ["--num-envs", "2", "--num-steps", "64", "--seq-len", "16", "--num-minibatches", "2",
                         "--update-epochs", "1", "--total-timesteps", "1024"],
    "nodetect_ablation": ["--num-envs", "2", "--num-steps", "64", "--seq-len", "16", "--num-minibatches", "2",
                          "--update-epochs", "1", "--total-timesteps", "512"],
    "ff_ablation": ["--num-envs", "2", "--num-steps", "64", "--num-minibatches", "2", "--update-epochs", "1",
                    "--total-timesteps", "512"],
    "trident_mixture": ["--num-envs", "2", "--num-steps", "64", "--seq-len", "16", "--num-minibatches", "2",
                        "--update-epochs", "1", "--total-timesteps", "512"],
    "trident_atla": ["--num-envs", "2", "--num-steps", "64", "--seq-len", "16", "--num-minibatches", "2",
                     "--update-epochs", "1", "--total-timesteps", "512", "--agent-iterations", "1",
                     "--adv-update-epochs", "1"],  # agent, adversary, agent, adversary
    "sb3_baseline": ["--total-timesteps", "1024", "--no-progress"],
}


@pytest.fixture(scope="session")
def tiny_runs(tmp_path_factory, worker_id):
    """One tiny training run per script, shared by the whole session: {name: (checkpoint, stderr, run folder)}.
    The six run side by side, each as a user runs it (its own process, its own command line). Under pytest-xdist
    the first worker to ask trains them in the session's shared folder and the other reads what it wrote (tests
    only read these runs), so the two cores do not both pay for them."""
    import json
    import tempfile
    from pathlib import Path

    from filelock import FileLock

    if worker_id == "master":  # no xdist: this session's own folder
        return train_tiny_runs(tmp_path_factory.mktemp("tiny"))
    shared = tmp_path_factory.getbasetemp().parent  # this session's folder, above each worker's own
    with FileLock(str(shared / "tiny_runs.lock")):
        done = shared / "tiny_runs.json"
        if not done.is_file():  # a fresh folder: if the first worker's runs failed, the next one's error is its own
            done.write_text(json.dumps(train_tiny_runs(Path(tempfile.mkdtemp(prefix="tiny", dir=shared)))))
        return {name: tuple(run) for name, run in json.loads(done.read_text()).items()}


def train_tiny_runs(folder):
    import glob
    import subprocess

    procs = {}
    for name, flags in TINY_FLAGS.items():
        cwd = folder / name
        cwd.mkdir()
        command = [sys.executable, script(f"{name}.py"), *flags, "--threads", "1"]
        procs[name] = (cwd, subprocess.Popen(command, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                             text=True))
    runs = {}
    for name, (cwd, proc) in procs.items():
        _, stderr = proc.communicate(timeout=600)
        assert proc.returncode == 0, stderr
        (checkpoint,) = glob.glob(str(cwd / "runs" / "*" / "*.pt"))
        runs[name] = (checkpoint, stderr, os.path.dirname(checkpoint))
    return runs


@pytest.fixture(scope="session")
def tiny_checkpoints(tiny_runs):
    return {name: run[0] for name, run in tiny_runs.items()}


def parse_and_check(module, argv, capsys, monkeypatch):
    """The start of the script's __main__ (plumbing.setup with its Args: parse, resume, check the flags and the env).
    Returns (exit code, stderr)."""
    import plumbing

    monkeypatch.setattr(sys, "argv", [f"{module.__name__}.py", *argv])
    try:
        plumbing.setup(module.Args, module.ALGO, check=getattr(module, "check_args", plumbing.check_args))
    except SystemExit as e:
        return e.code, capsys.readouterr().err
    return 0, capsys.readouterr().err


def run_eval_in_process(argv, capsys):
    """eval.py's main on argv in this process, no progress bar, one worker unless argv says: (exit code, stdout,
    stderr)."""
    import tyro

    import eval as eval_py

    workers = [] if "--workers" in argv else ["--workers", "1"]
    try:
        eval_py.main(tyro.cli(eval_py.Args, args=[*argv, "--no-progress", *workers]))
        code = 0
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err
