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


def run_script(path, argv, cwd):
    """`python path *argv` run in cwd, but in this process (a new one spends seconds importing torch): (exit code,
    stdout, stderr). For runs whose test is about what the script computes; what a process adds (a kill, the
    environment, a copy with its own plumbing.py beside it) is tested with real processes."""
    import contextlib
    import io
    import runpy

    class Stream(io.StringIO):
        encoding = "utf-8"  # as a pipe's under a UTF-8 locale: tyro draws its box in ASCII on a stream without one

    out, err, code = Stream(), Stream(), 0
    argv_before, cwd_before, threads_before = sys.argv, os.getcwd(), torch.get_num_threads()
    sys.argv = [path, *argv]
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            runpy.run_path(path, run_name="__main__")
    except SystemExit as e:  # as the interpreter exits: None is 0, a message goes to stderr with status 1
        code = e.code if isinstance(e.code, int) else 0 if e.code is None else 1
        if isinstance(e.code, str):
            err.write(e.code + "\n")
    finally:
        sys.argv = argv_before
        os.chdir(cwd_before)
        torch.set_num_threads(threads_before)
    return code, out.getvalue(), err.getvalue()


def run_in_process(command, cwd):
    """subprocess.run(command, cwd=cwd, capture_output=True, text=True) for command [sys.executable, script, *argv],
    in this process (run_script)."""
    import subprocess

    assert command[0] == sys.executable
    code, out, err = run_script(command[1], command[2:], cwd)
    return subprocess.CompletedProcess(command, code, out, err)


class TinyRuns:
    """One tiny training run per script, shared by the whole session: runs[name] is (checkpoint, stderr, run
    folder), trained on first use. Under pytest-xdist a run is trained once, in the session's shared folder, by the
    first worker to ask for it; the other worker reads what it wrote (tests only read these runs)."""

    def __init__(self, folder, shared):
        self.folder, self.shared, self.runs = folder, shared, {}

    def __getitem__(self, name):
        import json

        from filelock import FileLock

        if name not in self.runs:
            if self.shared is None:
                self.runs[name] = train_tiny_run(name, self.folder)
            else:
                with FileLock(str(self.shared / f"tiny_{name}.lock")):
                    done = self.shared / f"tiny_{name}.json"
                    if not done.is_file():  # if the first worker's run failed, the next one's error is its own
                        done.write_text(json.dumps(train_tiny_run(name, self.folder)))
                    self.runs[name] = tuple(json.loads(done.read_text()))
        return self.runs[name]


@pytest.fixture(scope="session")
def tiny_runs(tmp_path_factory, worker_id):
    import tempfile
    from pathlib import Path

    if worker_id == "master":  # no xdist: this session's own folder
        return TinyRuns(tmp_path_factory.mktemp("tiny"), None)
    shared = tmp_path_factory.getbasetemp().parent  # this session's folder, above each worker's own
    return TinyRuns(Path(tempfile.mkdtemp(prefix=f"tiny_{worker_id}_", dir=shared)), shared)


def train_tiny_run(name, folder):
    import glob

    cwd = folder / name
    cwd.mkdir()
    code, _, stderr = run_script(script(f"{name}.py"), [*TINY_FLAGS[name], "--threads", "1"], cwd)
    assert code == 0, stderr
    (checkpoint,) = [p for p in glob.glob(str(cwd / "runs" / "*" / "*.pt"))
                     if os.path.basename(p) != "adversary.pt"]  # trident_atla's co-trained adversary beside it
    return checkpoint, stderr, os.path.dirname(checkpoint)


class TinyCheckpoints:
    def __init__(self, runs):
        self.runs = runs

    def __getitem__(self, name):
        return self.runs[name][0]


@pytest.fixture(scope="session")
def tiny_checkpoints(tiny_runs):
    return TinyCheckpoints(tiny_runs)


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
