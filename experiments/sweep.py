"""Run a grid of experiments, scripts x env ids x flag values x seeds, each job training then evaluating.

    python experiments/sweep.py --name table1 --scripts trident_ppo_lstm.py --seeds 1 2 3 4 5 \\
        --evals "table1=--attack fgsm none --episodes 200" --workers 2 --threads 1

Job <job> lives in <results>/<name>/<job>/: the training run (runs/<run>/, checkpoint and tensorboard events),
train.log, one eval_<label>.json (+ .log) per --evals entry, and job.json, written when every part is done.
Rerunning a command skips what is complete and goes on from what is not: a killed training run resumes from its
last checkpoint (the scripts' --resume), a missing evaluation runs. A failed job is reported with its log and stops
no other; the sweep then exits 1. Jobs run seed by seed, each arm once per seed (ABAB, as the paper's ablations),
through submitit: --cluster local on this machine, at most --workers at a time; --cluster slurm on SLURM.
"""
import contextlib
import fcntl
import hashlib
import io
import itertools
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Literal, Optional

import tyro

ROOT = Path(__file__).resolve().parents[1]
QUIET = {"sb3_baseline.py": ["--no-progress"]}  # a progress bar fills a log file with carriage returns


@dataclass
class Args:
    name: str
    """the sweep's name: its jobs go to <results>/<name>/"""
    scripts: List[str] = field(default_factory=lambda: ["trident_ppo_lstm.py"])
    """training scripts (paths relative to the repository root)"""
    env_ids: List[str] = field(default_factory=lambda: ["HalfCheetah-v5"])
    """environment ids (each script's --env-id)"""
    seeds: List[int] = field(default_factory=lambda: [1])
    """training seeds (each script's --seed)"""
    grid: List[str] = field(default_factory=list)
    """flag values, FLAG=V1,V2,...: every combination is an arm (e.g. update-epochs=5,10 total-timesteps=2000000;
    a value a+b gives a flag several values: attacks=fgsm+pgd is --attacks fgsm pgd)"""
    evals: List[str] = field(default_factory=lambda: ["default=--attack fgsm none"])
    """evaluations of each checkpoint, LABEL=EVAL.PY FLAGS, each written to eval_<LABEL>.json"""
    results: str = "results/sweeps"
    """where the sweeps' folders go"""
    threads: int = 1
    """--threads given to each training run, and the worker processes of each evaluation"""
    workers: int = 2
    """jobs running at once (local: this machine's processes; slurm: jobs queued at once)"""
    cluster: Literal["local", "slurm"] = "local"
    """submitit executor: local (this machine) or slurm"""
    slurm_partition: Optional[str] = None
    """SLURM partition (--cluster slurm)"""
    timeout_min: int = 24 * 60
    """a job's time limit in minutes"""
    dry_run: bool = False
    """print the jobs, their state and their commands; run nothing"""


def fail(message):
    print(f"sweep.py: error: {message}", file=sys.stderr)
    sys.exit(2)


def parse_args(argv=None, cls=None, tool="sweep.py"):
    """tyro.cli(cls or Args), a parse error cut from tyro's box to its first line (as the training scripts do)."""
    box = io.StringIO()
    try:
        with contextlib.redirect_stderr(box):
            return tyro.cli(cls or Args, args=argv)
    except SystemExit as e:
        lines = [line.strip(" │╭╮╰╯─|") for line in box.getvalue().splitlines()]  # rich or ASCII box
        if e.code and any(lines[1:]):
            said = [line for line in lines[1:] if any(c.isalnum() for c in line)]  # not the rules across the box
            first = f"{said[0]} {said[1]}" if said[0].endswith(":") and len(said) > 1 else said[0]
            print(f"{tool}: error: {first}", file=sys.stderr)
            sys.exit(2)
        sys.stderr.write(box.getvalue())
        raise


def parse_grid(entries):
    """["a=1,2", "b=x"] -> [{"a": "1", "b": "x"}, {"a": "2", "b": "x"}] (every combination, in the order given)."""
    names, values = [], []
    for entry in entries:
        name, sep, listed = entry.partition("=")
        name = name.strip().lstrip("-")
        if not sep or not name or not listed or any(not part for v in listed.split(",") for part in v.split("+")):
            fail(f"--grid entry {entry!r} is not FLAG=V1,V2,... (a value a+b: no empty part)")
        if name in names:
            fail(f"--grid names {name!r} twice")
        names.append(name)
        values.append(listed.split(","))
    return [dict(zip(names, combo)) for combo in itertools.product(*values)]


def parse_evals(entries):
    evals = []
    for entry in entries:
        label, sep, flags = entry.partition("=")
        if not sep or not re.fullmatch(r"[A-Za-z0-9_.-]+", label):
            fail(f"--evals entry {entry!r} is not LABEL=EVAL.PY FLAGS (label: letters, digits, _ . -)")
        if label in (e[0] for e in evals):
            fail(f"--evals names {label!r} twice")
        evals.append((label, shlex.split(flags)))
    return evals


def slug(flags):
    return "_".join(f"{k}={v}" for k, v in flags.items()).replace("/", "-") or "default"


def expand(args):
    """The jobs, seed-major: for each seed every (script, env, arm) once, so arms interleave (ABAB)."""
    for script in args.scripts:
        if not (ROOT / script).is_file():
            fail(f"no script {script!r} in {ROOT}")
    if not args.seeds:
        fail("--seeds is empty")
    if args.threads < 1 or args.workers < 1 or args.timeout_min < 1:
        fail("--threads, --workers and --timeout-min must be >= 1")
    arms, evals = parse_grid(args.grid), parse_evals(args.evals)
    jobs = []
    for seed in args.seeds:
        for script, env_id, flags in itertools.product(args.scripts, args.env_ids, arms):
            name = f"{Path(script).stem}__{env_id}__{slug(flags)}__seed{seed}"
            train = [script, "--env-id", env_id, "--seed", str(seed), "--threads", str(args.threads),
                     *QUIET.get(Path(script).name, [])]
            for flag, value in flags.items():
                train += [f"--{flag}", *value.split("+")] if value not in ("True", "False") else \
                    [f"--{flag}" if value == "True" else f"--no-{flag}"]  # a+b: a flag taking several values
            jobs.append({
                "name": name, "arm": f"{Path(script).stem}__{env_id}__{slug(flags)}", "script": script,
                "env_id": env_id, "seed": seed, "flags": flags, "folder": str(Path(args.results).resolve() / args.name
                                                                                / name),
                "train": train, "threads": args.threads, "evals": evals,
            })
    return jobs


def write_json(path, data):
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1)
    os.replace(tmp, path)


def checkpoint_of(folder):
    """The newest checkpoint under folder/runs/*/ (None before the first one is written)."""
    found = sorted(Path(folder).glob("runs/*/*.pt"), key=lambda p: p.stat().st_mtime)
    return str(found[-1]) if found else None


def close_killed_attempts(attempts, newest):
    """A training attempt killed before it ended never wrote its seconds: count it up to the newest checkpoint
    (what came after was lost and is trained again), or 0 if it wrote none."""
    for attempt in attempts:
        if attempt["seconds"] is None:
            kept = Path(newest).stat().st_mtime - attempt["started"] if newest else 0.0
            attempt.update(seconds=max(0.0, kept), killed=True)


def complete(job):
    """Trained, and every evaluation the job asks for is written (a sweep rerun with a new --evals label runs
    only that evaluation)."""
    folder = Path(job["folder"])
    return (folder / "job.json").exists() and all((folder / f"eval_{label}.json").exists()
                                                   for label, _ in job["evals"])


def state_of(job):
    folder = Path(job["folder"])
    if complete(job):
        trained = json.loads((folder / "train.json").read_text())
        return "complete" if trained.get("script_sha256") == script_sha256(job["script"]) else \
            "complete (trained by another version of the script)"
    if (folder / "train.json").exists():
        return "trained"
    return "started" if checkpoint_of(folder) else "new"


def script_sha256(script):
    return hashlib.sha256((ROOT / script).read_bytes()).hexdigest()


def version_of(script):
    """The script's sha256 and the repository's commit: what a job was trained with."""
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    return {"script_sha256": script_sha256(script), "commit": commit.stdout.strip() if commit.returncode == 0 else None}


def run_logged(command, cwd, log):
    with open(log, "a") as out:
        out.write(f"\n$ {shlex.join(command)}\n")
        out.flush()
        return subprocess.run(command, cwd=cwd, stdout=out, stderr=subprocess.STDOUT).returncode


def failure(job, part, log, message):
    tail = Path(log).read_text().splitlines()[-5:] if Path(log).exists() else []
    return {"job": job["name"], "status": "failed", "part": part, "log": str(log), "message": message, "tail": tail}


def run_job(job):
    """Train (or resume) and evaluate one job in its folder; returns {"job", "status", ...}. Runs anywhere submitit
    puts it: it needs only the repository and the job's folder."""
    folder = Path(job["folder"])
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "lock", "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return {"job": job["name"], "status": "running elsewhere"}
        if complete(job):
            return {"job": job["name"], "status": "complete", "skipped": True}
        train_record = folder / "train.json"
        if train_record.exists():
            trained = json.loads(train_record.read_text())
            if trained["command"] != job["train"]:
                return failure(job, "train", folder / "train.log", "trained with other flags than this sweep's: "
                               f"{shlex.join(trained['command'])}; remove the folder or rename the sweep")
        else:
            resume_from = checkpoint_of(folder)
            if resume_from is None:  # a run killed before its first checkpoint: nothing to keep
                for stale in Path(folder).glob("runs/*"):
                    shutil.rmtree(stale)
            command = [sys.executable, str(ROOT / job["script"]), *job["train"][1:]]
            command += ["--resume", resume_from] if resume_from else []
            attempts = json.loads((folder / "attempts.json").read_text()) if (folder / "attempts.json").exists() else []
            close_killed_attempts(attempts, resume_from)
            attempts.append({"resumed_from": resume_from and os.path.relpath(resume_from, folder),
                             "started": time.time(), "seconds": None})  # None until it ends: a kill leaves it open
            write_json(folder / "attempts.json", attempts)
            rc = run_logged(command, folder, folder / "train.log")
            attempts[-1]["seconds"] = time.time() - attempts[-1]["started"]
            attempts[-1].update({"exit_code": rc} if rc != 0 else {})
            write_json(folder / "attempts.json", attempts)
            if rc != 0:
                return failure(job, "train", folder / "train.log", f"training exited {rc}")
            write_json(train_record, {"command": job["train"], "checkpoint": os.path.relpath(checkpoint_of(folder),
                                                                                             folder),
                                      "seconds": sum(a["seconds"] for a in attempts), "attempts": len(attempts),
                                      **version_of(job["script"])})
        ckpt = str(folder / json.loads(train_record.read_text())["checkpoint"])
        for label, flags in job["evals"]:
            out, log = folder / f"eval_{label}.json", folder / f"eval_{label}.log"
            if out.exists():
                made_with = json.loads(out.read_text()).get("sweep_eval_flags")
                if made_with != flags:
                    return failure(job, f"eval {label}", log, f"eval_{label}.json was made with {made_with}, not "
                                   f"{flags}: remove it or use another label")
                continue
            command = [sys.executable, str(ROOT / "eval.py"), ckpt, "--json", f"{out}.part", "--workers",
                       str(job["threads"]), "--no-progress", *flags]
            rc = run_logged(command, folder, log)
            if rc != 0:
                return failure(job, f"eval {label}", log, f"eval.py exited {rc}")
            report = json.loads(Path(f"{out}.part").read_text())
            report["sweep_eval_flags"] = flags
            write_json(out, report)
            os.remove(f"{out}.part")
        record = {key: job[key] for key in ("name", "arm", "script", "env_id", "seed", "flags")}
        labels = sorted(p.name[len("eval_"):-len(".json")] for p in folder.glob("eval_*.json"))  # every sweep's
        write_json(folder / "job.json", {**record, "train": json.loads(train_record.read_text()), "evals": labels})
        return {"job": job["name"], "status": "complete"}


def executor_for(args, folder):
    import submitit

    if args.cluster == "local":
        executor = submitit.LocalExecutor(folder=folder)
        executor.update_parameters(timeout_min=args.timeout_min)
    else:
        executor = submitit.AutoExecutor(folder=folder, cluster="slurm")
        executor.update_parameters(timeout_min=args.timeout_min, cpus_per_task=args.threads,
                                   slurm_partition=args.slurm_partition)
    return executor


def launch(args, jobs):
    """Submit the jobs through submitit, at most args.workers in flight; returns each job's report."""
    todo = [job for job in jobs if not complete(job)]
    print(f"{args.name}: {len(jobs)} jobs, {len(jobs) - len(todo)} complete, {len(todo)} to run", flush=True)
    if not todo:
        return []
    executor = executor_for(args, Path(args.results).resolve() / args.name / "submitit")
    if __name__ != "__main__":  # imported (by a study script): ship run_job by value, the job may not find 'sweep'
        import cloudpickle

        cloudpickle.register_pickle_by_value(sys.modules[__name__])
    pending, running, reports = list(todo), [], []
    while pending or running:
        while pending and len(running) < args.workers:
            job = pending.pop(0)
            running.append((job, executor.submit(run_job, job)))
            print(f"started {job['name']} ({state_of(job)})", flush=True)
        time.sleep(1.0)
        for job, future in [r for r in running if r[1].done()]:
            running.remove((job, future))
            try:
                report = future.result()
            except Exception as error:  # the job itself broke (killed, timed out): its submitit log says why
                report = {"job": job["name"], "status": "failed", "part": "job",
                          "log": str(future.paths.stderr), "message": str(error).splitlines()[0], "tail": []}
            reports.append(report)
            if report["status"] == "failed":
                print(f"FAILED {report['job']} ({report['part']}): {report['message']}; log {report['log']}")
                for line in report["tail"]:
                    print(f"    {line}")
            else:
                print(f"{report['status']} {report['job']}", flush=True)
    return reports


def main(args):
    jobs = expand(args)
    if args.dry_run:
        for job in jobs:
            print(f"{job['name']}: {state_of(job)}\n    {shlex.join(job['train'])}")
        return 0
    reports = launch(args, jobs)
    failed = [r for r in reports if r["status"] == "failed"]
    print(f"{args.name}: {len(reports) - len(failed)} of {len(reports)} run now finished, {len(failed)} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(parse_args()))
