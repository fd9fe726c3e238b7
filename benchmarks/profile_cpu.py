"""Where a training script's time goes: the script run under cProfile with the process's CPU clock, so that other
runs on the machine do not blur the shares, and its time split into the pieces a reader can find in the script.

    python benchmarks/profile_cpu.py trident_atla.py --total-timesteps 24576 --threads 1 [--json out.json]

Everything after the script's name but --json is passed to it. Run it with --threads 1 (one thread, one CPU clock).
The pieces are cumulative times of the script's own functions (and of the vector env's step); one may hold another
(perturb runs inside rollout_step), so they do not add up to the total. The profiler's own cost lands mostly on the
many small calls of the rollout; read the shares as rough.
"""
import cProfile
import json
import os
import pstats
import runpy
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# (label, file ending, function name): what the table reports, in the order of a training iteration
PIECES = [
    ("rollout_step: attacks, LSTM step, action", ".py", "rollout_step"),
    ("  perturb: the gradient attacks", ".py", "perturb"),
    ("  the learned adversary's forward", ".py", "dist"),
    ("env.step (gymnasium + MuJoCo)", "vector_env.py", "step"),
    ("  mj_step (MuJoCo itself)", "~", "<built-in method mujoco._functions.mj_step>"),
    ("the agent's update: sequences forward", ".py", "evaluate_sequences"),
    ("  backward (the agent's and the adversary's)", "_tensor.py", "backward"),
    ("  the SA regularizer (SGLD and its forward)", ".py", "sa_regularizer"),
    ("the adversary's update", ".py", "adversary_update"),
    ("imports (once per run)", "~", "<built-in method builtins.__import__>"),
]


def main():
    argv = sys.argv[1:]
    json_path = None
    if "--json" in argv:
        i = argv.index("--json")
        if i + 1 == len(argv):
            sys.exit("profile_cpu.py: --json needs a file to write")
        json_path, argv = argv[i + 1], argv[:i] + argv[i + 2:]
    if not argv or not os.path.isfile(argv[0]):
        sys.exit(f"profile_cpu.py: give a script to profile (got {argv[:1] or 'nothing'})")
    script = os.path.abspath(argv[0])
    sys.argv = [script, *argv[1:]]
    sys.path.insert(0, os.path.dirname(script))
    profiler = cProfile.Profile(time.process_time)
    profiler.enable()
    try:
        runpy.run_path(script, run_name="__main__")
    finally:
        profiler.disable()
    stats = pstats.Stats(profiler).stats
    total = max(v[3] for v in stats.values())
    # a piece's time: the largest cumulative time among the functions it names (the outermost of vector_env's steps)
    pieces = {}
    for label, file_end, name in PIECES:
        match = [v[3] for (f, _, fn), v in stats.items() if fn == name and (f.endswith(file_end) or f == file_end)
                 and (file_end != ".py" or os.path.abspath(f) == script)]
        pieces[label] = max(match) if match else 0.0
    print(f"\nCPU seconds of {os.path.relpath(script, ROOT)} {' '.join(argv[1:])}: {total:.1f}")
    for label, seconds in pieces.items():
        print(f"  {label:<45} {seconds:7.1f}  {100 * seconds / total:5.1f}%")
    if json_path:
        with open(json_path, "w") as f:
            json.dump({"command": ["python", "benchmarks/profile_cpu.py", *argv], "total_cpu_seconds": total,
                       "pieces": pieces}, f, indent=1)


if __name__ == "__main__":
    main()
