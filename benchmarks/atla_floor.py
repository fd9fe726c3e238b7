"""How fast trident_atla.py could train on one core: its agent update timed piece by piece, the update's arithmetic
counted, and the ceiling on steps per second those two set, whatever the rollout, the env and the adversary cost.

    python benchmarks/atla_floor.py [--repeats 20] [--script-steps 40960] [--json results/speed/atla_floor.json]

One torch thread, the script's defaults (8 envs x 256 steps, TBPTT sequences of 32, 4 minibatches of 16 sequences,
10 epochs, hidden 256, SGLD with 2 steps), the update's unroll as the script runs it (accel's fused one, checked
against Agent.unroll here first). A minibatch step is the script's: the sequences' forward, the detection loss, the
SA regularizer (two SGLD steps, each an unroll and a backward to the input, then one more unroll), one backward
and one Adam step. One agent phase takes 40 of them and covers 4096 env steps (its own 2048 and the adversary
phase's 2048), so 4096 / (40 x the step's seconds) is a ceiling on the script's steps per second. The GEMM rate
is the best of the matmuls the update is made of, at its shapes. The FLOPs are torch's FlopCounterMode's count of the
same step run through the LSTM cell's equations (the same function as nn.LSTM: every matmul that the forward and
autograd's backward run); their count over that rate is the update's floor at this core's arithmetic speed.
--script-steps also runs trident_atla.py itself at its defaults on one thread, in the same run, for the ratio of
each ceiling to its steps per second (imports excluded).
"""
import argparse
import json
import os
import re
import subprocess
import sys
import time

import torch
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import accel  # noqa: E402
import trident_atla as atla  # noqa: E402
from atla_speed import script_stdout  # noqa: E402

SEQ_LEN, SEQUENCES, MINIBATCHES, EPOCHS, OBS, ACT, HIDDEN = 32, 16, 4, 10, 17, 6, 256
ENV_STEPS_PER_PHASE = 2 * 8 * 256  # the agent's rollout and the adversary phase's


def seconds(fn, repeats):
    fn()  # warm
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        for _ in range(repeats):
            fn()
        best = min(best, (time.perf_counter() - start) / repeats)
    return best


def cell_unroll(agent, obs_norm, starts, init_state):
    """Agent.unroll written as the LSTM cell's equations (the same function), so that torch's FlopCounterMode sees
    every matmul of the forward and of the backward that autograd runs."""
    h, c, features = init_state[0][0], init_state[1][0], []
    for t in range(obs_norm.shape[0]):
        keep = (1.0 - starts[t]).view(-1, 1)
        h, c = h * keep, c * keep
        gates = F.linear(obs_norm[t], agent.lstm.weight_ih_l0, agent.lstm.bias_ih_l0) + F.linear(
            h, agent.lstm.weight_hh_l0, agent.lstm.bias_hh_l0)
        i, f, g, o = gates.chunk(4, dim=1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        features.append(h)
    return torch.stack(features)


def counted_flops(fn):
    """FLOPs of fn() as FlopCounterMode counts them (matmuls, forward and backward; a multiply-add counts 2)."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def measure(repeats, script_steps=0):
    """The report (a dict): the pieces' milliseconds and GFLOP, the matmul rates, the two ceilings, and with
    script_steps the script's own steps per second."""
    torch.set_num_threads(1)
    torch.manual_seed(0)
    torch.distributions.Distribution.set_default_validate_args(False)
    agent = atla.Agent(OBS, ACT, HIDDEN)
    optimizer = torch.optim.Adam(agent.parameters(), lr=3e-4, eps=1e-5, fused=True)
    unroll = accel.attach_unroll(agent, atla.Agent.unroll)
    obs = torch.randn(SEQ_LEN, SEQUENCES, OBS)
    starts = torch.zeros(SEQ_LEN, SEQUENCES)
    starts[12, 3] = 1  # one episode start inside a sequence: a minibatch of 16 holds about one
    actions, init = torch.randn(SEQ_LEN, SEQUENCES, ACT), agent.zero_state(SEQUENCES)
    labels, has_prev = (torch.rand(SEQ_LEN, SEQUENCES) < 0.5).float(), 1.0 - starts
    targs = atla.Args()

    with torch.no_grad():
        clean_mean = agent.actor_mean(unroll(agent, obs, starts, init))  # mu(s), which SGLD holds fixed

    def main_loss(unroll):
        features, logprob, entropy, value = atla.evaluate_sequences(agent, unroll, obs, starts, actions, init)
        detect = atla.detection_loss(agent, features, obs, obs, labels, has_prev, targs)[0]
        return features, logprob.mean() + value.mean() + entropy.mean() + detect

    def forward_backward(unroll):
        agent.zero_grad()
        main_loss(unroll)[1].backward()

    def sgld(unroll):
        atla.sgld_delta(agent, obs, starts, init, clean_mean, 0.15, 2, unroll)

    def step(unroll):
        features, loss = main_loss(unroll)
        sa = atla.sa_regularizer(agent, obs, starts, init, agent.actor_mean(features).detach(), 0.15, 2, unroll)
        optimizer.zero_grad()
        (loss + 0.03 * sa).backward()
        atla.clip_grad_norms(agent, 0.5)
        optimizer.step()

    pieces = (("main forward and backward", forward_backward), ("two SGLD steps", sgld),
              ("the whole minibatch step", step))
    timed = {name: seconds(lambda: fn(unroll), repeats) for name, fn in pieces}
    flops = {name: counted_flops(lambda: fn(cell_unroll)) for name, fn in pieces}
    rows = SEQ_LEN * SEQUENCES
    gemms = {"recurrent (16 x 256) @ (256 x 1024)": (torch.randn(SEQUENCES, HIDDEN), torch.randn(HIDDEN, 4 * HIDDEN)),
             "heads (512 x 256) @ (256 x 256)": (torch.randn(rows, HIDDEN), torch.randn(HIDDEN, HIDDEN)),
             "gates of all steps (512 x 273) @ (273 x 1024)": (torch.randn(rows, OBS + HIDDEN),
                                                               torch.randn(OBS + HIDDEN, 4 * HIDDEN))}
    gflops = {name: 2 * a.shape[0] * a.shape[1] * b.shape[1] / seconds(lambda: a @ b, 50 * repeats) / 1e9
              for name, (a, b) in gemms.items()}
    best_rate = max(gflops.values()) * 1e9
    per_phase = MINIBATCHES * EPOCHS
    step_s, step_flops = timed["the whole minibatch step"], flops["the whole minibatch step"]
    result = {
        "torch": torch.__version__, "threads": 1, "unroll": unroll.__name__,
        "milliseconds": {k: 1e3 * v for k, v in timed.items()},
        "gemm_gflops": gflops,
        "gflop": {k: v / 1e9 for k, v in flops.items()},
        "update_seconds_per_phase": per_phase * step_s,
        "sps_ceiling_from_the_update": ENV_STEPS_PER_PHASE / (per_phase * step_s),
        "sps_ceiling_at_the_best_gemm_rate": ENV_STEPS_PER_PHASE / (per_phase * step_flops / best_rate),
        "achieved_gflops_in_the_step": step_flops / step_s / 1e9,
    }
    if script_steps:
        process = subprocess.Popen([sys.executable, os.path.join(ROOT, "trident_atla.py"), "--total-timesteps",
                                    str(script_steps), "--threads", "1", "--no-save-model", "--exp-name", "floor"],
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        out = script_stdout(process, "trident_atla.py")
        sps = int(re.findall(r"SPS (\d+)", out)[-1])
        rollout, update = map(float, re.search(r"seconds: rollout ([\d.]+) update ([\d.]+)", out).groups())
        result["script"] = {"steps": script_steps, "sps": sps, "rollout_seconds": rollout,
                            "update_seconds": update, "ceiling_from_the_update_over_sps":
                            result["sps_ceiling_from_the_update"] / sps,
                            "ceiling_at_the_best_gemm_rate_over_sps": result["sps_ceiling_at_the_best_gemm_rate"] / sps}
    return result


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--script-steps", type=int, default=0, help="also run trident_atla.py for this many steps")
    parser.add_argument("--json")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error(f"--repeats must be at least 1 (got {args.repeats})")
    if args.script_steps and args.script_steps < ENV_STEPS_PER_PHASE:  # one agent and one adversary iteration
        parser.error(f"--script-steps must be 0 or at least {ENV_STEPS_PER_PHASE} (got {args.script_steps})")
    result = measure(args.repeats, args.script_steps)
    print(json.dumps(result, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
