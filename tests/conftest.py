import os
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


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
    "sb3_baseline": ["--total-timesteps", "1024", "--no-progress"],
}


@pytest.fixture(scope="session")
def tiny_runs(tmp_path_factory):
    """One tiny training run per script, shared by the whole session: {name: (checkpoint, stderr, run folder)}.
    The five run side by side, each as a user runs it (its own process, its own command line)."""
    import glob
    import subprocess

    procs = {}
    for name, flags in TINY_FLAGS.items():
        cwd = tmp_path_factory.mktemp(name)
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
