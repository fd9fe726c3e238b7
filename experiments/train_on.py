"""Train a run on under changed flags: copy its resume checkpoint to a new file with some of its flags set anew,
for the script's --resume to go on from (a resumed run takes the checkpoint's own flags and writes beside it).

    python experiments/train_on.py results/training/atla_recipe/seed3_recipe_10M.pt runs/seed3_lag/trident.pt \\
        --set total_timesteps=11000000 adv_reset_every=245 adv_lag=25 threads=1
    python trident_atla.py --resume runs/seed3_lag/trident.pt

The legs of docs/atla.md went on from their finished 10M runs by this edit, then made by hand. The weights,
optimizer, normalizers, random states and iteration are copied as they are; the new flags are checked as the script
checks its own."""
import argparse
import ast
import importlib
import os
import sys
import typing

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import plumbing  # noqa: E402


def parse_value(key, text, current):
    """text as the type of the flag's current value (a flag that is None takes a Python literal, or 'none')."""
    try:
        if isinstance(current, bool):
            if text.lower() not in ("true", "false"):
                raise ValueError
            return text.lower() == "true"
        if isinstance(current, (int, float, str)):
            return type(current)(text)
        if text.lower() == "none":
            return None
        value = ast.literal_eval(text)
        if isinstance(current, (list, tuple)) and not isinstance(value, (list, tuple)):
            raise ValueError
        return type(current)(value) if isinstance(current, (list, tuple)) else value
    except (ValueError, SyntaxError):
        plumbing.fail(f"--set {key}={text}: not a value of that flag (now {current!r})")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", help="a resumable checkpoint (the training script's trident.pt, not a stripped one)")
    parser.add_argument("target", help="the new checkpoint; the resumed run writes to its folder")
    parser.add_argument("--set", nargs="+", default=[], metavar="FLAG=VALUE",
                        help="flags to change, by their Args names (total_timesteps=11000000)")
    args = parser.parse_args(argv)
    if os.path.exists(args.target):
        plumbing.fail(f"{args.target}: exists already (a run is never overwritten)")
    try:
        checkpoint = torch.load(args.source, map_location="cpu", weights_only=True)
    except Exception as e:  # missing, truncated, foreign
        plumbing.fail(f"{args.source}: not a readable checkpoint ({type(e).__name__})")
    algo = checkpoint.get("algo") if isinstance(checkpoint, dict) else None
    if not isinstance(algo, str) or not os.path.isfile(os.path.join(ROOT, f"{algo}.py")) or \
            not isinstance(checkpoint.get("args"), dict) or "iteration" not in checkpoint:
        plumbing.fail(f"{args.source}: not a checkpoint of one of this project's TRIDENT training scripts")
    if not checkpoint.get("resume"):
        plumbing.fail(f"{args.source}: holds no resume state (a stripped checkpoint: train on from the run's own)")
    script = importlib.import_module(algo)
    if not plumbing.are_flags_of(checkpoint["args"], script.Args):
        plumbing.fail(f"{args.source}: its args are not {algo}.py's flags")
    # a flag added to the script after the run was saved is not in its args: Args gives it its default, as --resume
    before, changes = vars(script.Args(**checkpoint["args"])), {}
    for item in args.set:
        key, sep, text = item.partition("=")
        if not sep or key not in before:
            plumbing.fail(f"--set {item}: not one of {algo}.py's flags (FLAG=VALUE, by its Args name)")
        changes[key] = parse_value(key, text, before[key])
    types = typing.get_type_hints(script.Args)
    for key, value in changes.items():  # a choice flag takes one of its choices
        choices = typing.get_args(types[key]) if typing.get_origin(types[key]) is typing.Literal else ()
        if choices and value not in choices:
            plumbing.fail(f"--set {key}={value}: not one of {', '.join(map(str, choices))}")
    flags = {**before, **changes}
    getattr(script, "check_args", plumbing.check_args)(script.Args(**flags))  # one line and exit 2 if out of range
    os.makedirs(os.path.dirname(os.path.abspath(args.target)), exist_ok=True)
    plumbing.atomic_save({**checkpoint, "args": {**flags, "resume": args.target}}, args.target)
    changed = ", ".join(f"{key} {before[key]!r} -> {value!r}" for key, value in changes.items())
    print(f"wrote {args.target} (step {checkpoint.get('global_step')}; {changed}): "
          f"python {algo}.py --resume {args.target}")


if __name__ == "__main__":
    main()
