"""trident_atla.py: TRIDENT trained by ATLA's recipe (a co-trained learned adversary), with the SA regularizer."""
import glob
import os
import sys

import numpy as np
import pytest
import torch

import trident_atla as atla
from conftest import TINY_FLAGS, parse_and_check, run_in_process, script

OBS_DIM, ACT_DIM, NUM_ENVS = 17, 6, 8


def agent_params(checkpoint):
    """The agent's learned weights (its observation statistics go on counting clean observations in every phase)."""
    return {k: v for k, v in checkpoint["state_dict"].items() if not k.startswith("obs_")}


def run(flags, cwd):
    return run_in_process([sys.executable, script("trident_atla.py"), *flags, "--threads", "1"], cwd)


def finished_run(flags, folder):
    """A run of its own in a new folder, which must succeed: the path of its trident.pt, and what it printed."""
    folder.mkdir()
    result = run(flags, folder)
    assert result.returncode == 0, result.stderr
    (path,) = glob.glob(str(folder / "runs" / "*" / "trident.pt"))
    return path, result.stdout


def test_with_the_adversary_removed_it_trains_the_mixture_step_for_step(tiny_checkpoints, tmp_path):
    """No learned adversary, no eps warm-up, the mixture's raw eps range: trident_mixture.py's checkpoint, bit for
    bit (the adversary's weights and action noise come from its own random streams)."""
    flags = [*TINY_FLAGS["trident_mixture"], "--adv-share", "0", "--adversary-iterations", "0", "--eps-warmup", "0",
             "--clean-share", "0", "--sa-kappa", "0", "--attack-space", "raw", "--eps-range", "0.1", "0.2"]
    result = run(flags, tmp_path)
    assert result.returncode == 0, result.stderr
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "trident.pt"))
    mine, mixture = (torch.load(p, weights_only=True) for p in (path, tiny_checkpoints["trident_mixture"]))
    assert mine["algo"] == "trident_atla" and mixture["algo"] == "trident_mixture"
    assert all(torch.equal(mine["state_dict"][k], mixture["state_dict"][k]) for k in mixture["state_dict"])


def test_the_learned_adversary_perturbs_its_envs_by_eps_hardtanh_a_at_eps_whatever_the_mixtures_eps():
    torch.manual_seed(0)
    agent = atla.Agent(OBS_DIM, ACT_DIM, hidden=32)
    agent.update_obs_rms(torch.randn(500, OBS_DIM) * 3 + 1)
    args = atla.Args()
    obs, state, start = torch.randn(NUM_ENVS, OBS_DIM), agent.zero_state(NUM_ENVS), torch.zeros(NUM_ENVS)
    learned = torch.tensor([True, False] * (NUM_ENVS // 2))
    attack_mask = torch.tensor([True, True, False, False] * (NUM_ENVS // 4))  # the mixture's, ignored where learned
    direction = torch.rand(NUM_ENVS, OBS_DIM) * 2 - 1
    rng = np.random.default_rng(0)
    seen_norm, clean_norm, _, _, _, labels = atla.rollout_step(
        agent, obs, state, start, attack_mask, np.zeros(NUM_ENVS, dtype=np.int64), torch.full((NUM_ENVS,), 0.03),
        torch.ones(NUM_ENVS, dtype=torch.bool), args, rng, torch.zeros(NUM_ENVS, 32), learned, direction, 0.15)
    in_normalized_units = seen_norm - clean_norm  # the ball is eps in normalized units (no clipping at these obs)
    # the mixture's eps (drawn from --eps-range: 0.03 here) is not the learned adversary's
    torch.testing.assert_close(in_normalized_units[learned], 0.15 * direction[learned], atol=1e-4, rtol=0)
    assert in_normalized_units[~learned & attack_mask].abs().amax() <= 0.03 + 1e-4
    assert labels[learned].all() and torch.equal(labels[~learned], attack_mask[~learned])
    assert in_normalized_units[~learned & ~attack_mask].abs().amax() > 0  # sensor noise only off the attacked envs


def test_each_phase_trains_its_own_side_and_resume_restores_the_adversary(tiny_checkpoints, tmp_path):
    """The tiny run ended on an adversary phase. Going on for one iteration (an agent phase) moves the agent and
    keeps the adversary it restored; one more (an adversary phase) moves the adversary and keeps the agent."""
    done = torch.load(tiny_checkpoints["trident_atla"], weights_only=True)
    assert done["iteration"] == 4 and len(done["resume"]["adversaries"]) == 1
    previous = done
    for iteration in (5, 6):
        (tmp_path / str(iteration)).mkdir()
        longer = dict(previous, args=dict(previous["args"], total_timesteps=iteration * 128, accel="off"))
        torch.save(longer, tmp_path / str(iteration) / "start.pt")
        result = run(["--resume", str(tmp_path / str(iteration) / "start.pt")], tmp_path)
        assert result.returncode == 0, result.stderr
        now = torch.load(tmp_path / str(iteration) / "start.pt", weights_only=True)  # a resumed run writes there
        assert now["iteration"] == iteration
        agent_moved = any(not torch.equal(v, agent_params(previous)[k]) for k, v in agent_params(now).items())
        adversary_moved = any(not torch.equal(v, previous["resume"]["adversaries"][0][k])
                              for k, v in now["resume"]["adversaries"][0].items())
        assert (agent_moved, adversary_moved) == ((True, False) if iteration == 5 else (False, True))
        previous = now
    one = previous["resume"]  # a checkpoint from before --adv-population, its one adversary alone, resumes
    one["adversary"], one["adversary_optimizer"] = one.pop("adversaries")[0], one.pop("adversary_optimizers")[0]
    torch.save(dict(previous, args=dict(previous["args"], total_timesteps=7 * 128)), tmp_path / "old.pt")
    result = run(["--resume", str(tmp_path / "old.pt")], tmp_path)
    assert result.returncode == 0 and len(torch.load(tmp_path / "old.pt", weights_only=True)["resume"][
        "adversaries"]) == 1, result.stderr
    del previous["resume"]["adversary"]
    torch.save(previous, tmp_path / "no_adversary.pt")
    result = run(["--resume", str(tmp_path / "no_adversary.pt")], tmp_path)
    assert result.returncode == 2 and "holds no adversary that fits" in result.stderr
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("flags, message", [
    (["--adv-share", "1.5"], "--adv-share must be in [0, 1]"),
    (["--eps-warmup", "-0.1"], "--eps-warmup must be in [0, 1]"),
    (["--agent-iterations", "0"], "--agent-iterations must be >= 1"),
    (["--adversary-iterations", "-1"], "--adversary-iterations must be a finite number >= 0"),
    (["--adv-learning-rate", "0"], "--adv-learning-rate must be a finite number > 0"),
    (["--adv-num-minibatches", "3"], "--adv-num-minibatches 3 must divide the batch of 2048 steps"),
    (["--adv-log-std-init", "nan"], "--adv-log-std-init must be finite"),
    (["--clean-share", "1.2"], "--clean-share must be in [0, 1]"),
    (["--adv-value-learning-rate", "0"], "--adv-value-learning-rate must be a finite number > 0"),
    (["--adv-ent-coef", "-1"], "--adv-ent-coef must be a finite number >= 0"),
    (["--sa-kappa", "inf"], "--sa-kappa must be a finite number >= 0"),
    (["--sa-steps", "0"], "--sa-steps must be >= 1"),
    (["--adv-agent-phase-actions", "max"], "adv-agent-phase-actions"),
    (["--adv-population", "0"], "--adv-population must be >= 1"),
    (["--adv-reset-every", "-1"], "--adv-reset-every must be a finite number >= 0"),
    (["--adv-victim-actions", "max"], "adv-victim-actions"),
    (["--adv-final-iterations", "-2"], "--adv-final-iterations must be a finite number >= 0"),
    (["--adv-lag", "-1"], "--adv-lag must be a finite number >= 0"),
    (["--adv-final-reset"], "--adv-final-reset needs --adv-final-iterations > 0"),
])
def test_bad_adversary_flags_are_refused_in_one_line(flags, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, err = parse_and_check(atla, flags, capsys, monkeypatch)
    assert code == 2 and message in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not os.path.exists(tmp_path / "runs")


def test_a_population_trains_its_adversaries_in_turn_and_writes_each(tmp_path):
    """--adv-population 2: the first cycle's adversary phase moves adversary 0 alone, the second's adversary 1 alone;
    each is written, and a resumed run goes on with both (its third cycle trains adversary 0 again)."""
    flags = [*TINY_FLAGS["trident_atla"][:-6], "--adv-update-epochs", "1", "--adv-population", "2", "--accel", "off",
             "--clean-share", "0"]  # every env attacked: each phase has steps to learn from
    with torch.random.fork_rng():  # the adversaries' initial weights, as the script draws them (seed 1)
        torch.manual_seed(2)
        initial = [atla.Adversary(OBS_DIM).state_dict() for _ in range(2)]
    moved = []
    for iterations in (2, 4):
        path, _ = finished_run([*flags, "--total-timesteps", str(iterations * 128)], tmp_path / str(iterations))
        states = torch.load(path, weights_only=True)["resume"]["adversaries"]
        moved.append([any(not torch.equal(s[k], i[k]) for k in i) for s, i in zip(states, initial)])
        for name in ("adversary.pt", "adversary_1.pt"):
            assert torch.load(os.path.join(os.path.dirname(path), name), weights_only=True)["kind"] == "sa-rl"
    assert moved == [[True, False], [True, True]]
    longer = torch.load(path, weights_only=True)
    torch.save(dict(longer, args=dict(longer["args"], total_timesteps=6 * 128)), tmp_path / "start.pt")
    result = run(["--resume", str(tmp_path / "start.pt")], tmp_path)
    assert result.returncode == 0, result.stderr
    again = torch.load(tmp_path / "start.pt", weights_only=True)["resume"]["adversaries"]
    assert [any(not torch.equal(a[k], b[k]) for k in a) for a, b in zip(again, states)] == [True, False]


def test_adv_reset_every_starts_the_adversaries_afresh_counted_back_from_the_last_cycle(tmp_path):
    """Two cycles. --adv-reset-every 1 re-initializes the adversary at the second cycle's start: it ends with one
    phase's Adam steps, not two, and other weights; a run resumed before the reset makes it too; 2 (the whole run)
    never resets."""
    flags = [*TINY_FLAGS["trident_atla"][:-6], "--adv-update-epochs", "1", "--accel", "off", "--clean-share", "0",
             "--total-timesteps", "512"]

    def adversary_after(extra, folder):
        path, _ = finished_run([*flags, *extra], tmp_path / folder)
        saved = torch.load(path, weights_only=True)["resume"]
        return saved["adversaries"][0], int(saved["adversary_optimizers"][0]["state"][0]["step"]), path

    per_phase = 32  # --adv-num-minibatches 32 x 1 epoch
    never, never_steps, _ = adversary_after([], "never")
    reset, reset_steps, _ = adversary_after(["--adv-reset-every", "1"], "reset")
    whole, whole_steps, _ = adversary_after(["--adv-reset-every", "2"], "whole")
    assert (never_steps, reset_steps, whole_steps) == (2 * per_phase, per_phase, 2 * per_phase)
    assert any(not torch.equal(reset[k], never[k]) for k in never)
    assert all(torch.equal(whole[k], never[k]) for k in never)
    _, _, half = adversary_after(["--adv-reset-every", "1", "--total-timesteps", "256"], "half")  # cycle 0 alone
    first = torch.load(half, weights_only=True)
    torch.save(dict(first, args=dict(first["args"], total_timesteps=512)), tmp_path / "start.pt")
    result = run(["--resume", str(tmp_path / "start.pt")], tmp_path)
    assert result.returncode == 0, result.stderr
    resumed = torch.load(tmp_path / "start.pt", weights_only=True)["resume"]
    assert int(resumed["adversary_optimizers"][0]["state"][0]["step"]) == per_phase


def test_adv_victim_actions_mean_changes_only_what_the_adversary_learns_from(tmp_path):
    """One agent phase, then one adversary phase: with the agent acting by its mean in the adversary's phase the agent
    ends the same (it does not learn there) and the adversary, trained on other trajectories, does not."""
    flags = [*TINY_FLAGS["trident_atla"][:-6], "--adv-update-epochs", "1", "--accel", "off", "--clean-share", "0",
             "--total-timesteps", "256"]
    ends = {}
    for mode in ("sample", "mean"):
        path, _ = finished_run([*flags, "--adv-victim-actions", mode], tmp_path / mode)
        ends[mode] = torch.load(path, weights_only=True)
    agents = [agent_params(ends[mode]) for mode in ("sample", "mean")]
    assert all(torch.equal(agents[0][k], agents[1][k]) for k in agents[0])
    adversaries = [ends[mode]["resume"]["adversaries"][0] for mode in ("sample", "mean")]
    assert any(not torch.equal(adversaries[0][k], adversaries[1][k]) for k in adversaries[0])


def test_the_final_adversary_phase_trains_the_adversary_alone_against_the_agent_held_as_it_ended(tmp_path):
    """--adv-final-iterations 2 after a run of two cycles: the agent ends bit for bit as the run without them, its
    observation statistics included (eval.py holds them too), and the adversary goes on learning for 2 more phases;
    with --adv-final-reset it starts afresh there, so it ends with those 2 phases' Adam steps alone."""
    flags = [*TINY_FLAGS["trident_atla"][:-6], "--adv-update-epochs", "1", "--accel", "off", "--clean-share", "0",
             "--total-timesteps", "512"]
    ends = {}
    for name, final, extra in (("none", 0, []), ("final", 2, []), ("reset", 2, ["--adv-final-reset"])):
        path, printed = finished_run([*flags, "--adv-final-iterations", str(final), *extra], tmp_path / name)
        assert f"iter {4 + final}/{4 + final} adversary step {(4 + final) * 128}" in printed
        ends[name] = torch.load(path, weights_only=True)
    assert all(torch.equal(v, ends[name]["state_dict"][k]) for name in ("final", "reset")
               for k, v in ends["none"]["state_dict"].items())
    steps = [int(ends[name]["resume"]["adversary_optimizers"][0]["state"][0]["step"]) for name in ends]
    assert steps == [2 * 32, 4 * 32, 2 * 32]  # 32 minibatches x 1 epoch per adversary phase
    adversaries = [ends[name]["resume"]["adversaries"][0] for name in ends]
    assert all(any(not torch.equal(a[k], b[k]) for k in a) for a, b in
               ((adversaries[0], adversaries[1]), (adversaries[1], adversaries[2])))


def test_adv_lag_attacks_the_agents_phases_with_the_adversary_as_it_was_cycles_ago(tmp_path):
    """Three iterations: agent, adversary, agent. With --adv-lag 1 the second agent phase is attacked by the
    adversary as it was before it learned, so the agent ends otherwise than at lag 0 while the adversary (which learned
    once, from the same data) ends the same; the snapshots are saved, and a resumed run goes on with them."""
    flags = [*TINY_FLAGS["trident_atla"][:-6], "--adv-update-epochs", "1", "--accel", "off", "--clean-share", "0"]
    with torch.random.fork_rng():  # the adversary's initial weights, as the script draws them (seed 1)
        torch.manual_seed(2)
        initial = atla.Adversary(OBS_DIM).state_dict()

    def end(extra, folder):
        path, _ = finished_run([*flags, *extra], tmp_path / folder)
        return torch.load(path, weights_only=True), path

    now, _ = end(["--total-timesteps", "384"], "now")
    lag, _ = end(["--total-timesteps", "384", "--adv-lag", "1"], "lag")
    same = lambda a, b: all(torch.equal(a[k], b[k]) for k in a)  # noqa: E731
    assert same(now["resume"]["adversaries"][0], lag["resume"]["adversaries"][0])
    assert not same(agent_params(now), agent_params(lag))
    oldest, newest = (s[0] for s in lag["resume"]["adversary_snapshots"])
    assert same(oldest, initial) and same(newest, lag["resume"]["adversaries"][0]) and not same(newest, initial)
    first, path = end(["--total-timesteps", "256", "--adv-lag", "1"], "first")  # agent, adversary; then resumed
    torch.save(dict(first, args=dict(first["args"], total_timesteps=384)), tmp_path / "start.pt")
    result = run(["--resume", str(tmp_path / "start.pt")], tmp_path)
    assert result.returncode == 0, result.stderr
    resumed = torch.load(tmp_path / "start.pt", weights_only=True)["resume"]["adversary_snapshots"]
    assert len(resumed) == 2 and same(resumed[0][0], initial)


def test_the_adversary_learns_to_lower_the_agents_reward():
    """Its reward is minus the agent's: from a batch where the agent lost reward exactly when the adversary's action
    pointed along w, one PPO phase moves the adversary's mean along w (a flipped sign moves it away)."""
    torch.manual_seed(0)
    adversary, args = atla.Adversary(OBS_DIM, 16), atla.Args(adv_update_epochs=4)
    optimizer = torch.optim.Adam(adversary.parameters(), lr=3e-3)
    obs, w = torch.randn(512, OBS_DIM), torch.nn.functional.normalize(torch.randn(OBS_DIM), dim=0)
    with torch.no_grad():
        dist = adversary.dist(obs)
        actions = dist.sample()
        logprobs, values = dist.log_prob(actions).sum(-1), adversary.get_value(obs)
    agent_rewards = -(actions @ w)  # (512,): the agent loses what the adversary's action puts along w
    steps = (512, 1)  # each step its own one-step episode: the return is the step's reward
    advantages, returns = atla.adversary_gae(agent_rewards.view(steps), torch.zeros(steps), values.view(steps),
                                             torch.ones(steps), torch.zeros(1), torch.ones(1), args)
    assert (returns.flatten() * agent_rewards < 0).all() or torch.allclose(returns.flatten(), -agent_rewards)
    before = (adversary.dist(obs).mean @ w).mean().item()
    atla.adversary_update(adversary, optimizer, obs, actions, logprobs, advantages.flatten(), returns.flatten(), args)
    assert (adversary.dist(obs).mean @ w).mean().item() > before + 0.05


def test_sgld_stays_in_the_eps_ball_and_finds_a_larger_gap_than_random_deltas():
    torch.manual_seed(0)
    agent = atla.Agent(OBS_DIM, ACT_DIM, hidden=32)
    obs = torch.randn(16, 4, OBS_DIM)  # (T, B, obs_dim) normalized
    starts, init = torch.zeros(16, 4), agent.zero_state(4)
    starts[0], starts[9, 1] = 1.0, 1.0  # an episode starts inside lane 1's sequence
    with torch.no_grad():
        clean_mean = agent.action_dist(agent.unroll(obs, starts, init)).mean

    def gap(delta):
        with torch.no_grad():
            mean = agent.action_dist(agent.unroll(obs + delta, starts, init)).mean
        return (((mean - clean_mean) / agent.actor_logstd.exp()) ** 2).sum(-1).mean().item()

    delta = atla.sgld_delta(agent, obs, starts, init, clean_mean, 0.15, 2)
    assert delta.abs().max() <= 0.15 + 1e-6 and delta.abs().max() > 0.1
    random_gaps = [gap((torch.rand_like(obs) * 2 - 1) * 0.15) for _ in range(20)]
    assert gap(delta) > 2 * max(random_gaps)
    value = atla.sa_regularizer(agent, obs, starts, init, clean_mean, 0.15, 2)
    value.backward()  # its gradient reaches the policy
    assert value.item() > max(random_gaps) and agent.lstm.weight_ih_l0.grad.abs().sum() > 0


def test_the_sa_regularizer_pushes_sigma_up_unless_its_sigma_is_detached():
    torch.manual_seed(0)
    agent = atla.Agent(OBS_DIM, ACT_DIM, hidden=32)
    with torch.no_grad():
        agent.actor_mean[2].weight.mul_(100.0)  # a policy whose mean moves within the ball
    obs, starts, init = torch.randn(16, 4, OBS_DIM), torch.zeros(16, 4), agent.zero_state(4)
    with torch.no_grad():
        clean_mean = agent.action_dist(agent.unroll(obs, starts, init)).mean
    torch.manual_seed(1)
    atla.sa_regularizer(agent, obs, starts, init, clean_mean, 0.15, 2).backward()
    # gradient descent on the term raises every log-std: a wider sigma makes the same mean gap cheaper
    assert (agent.actor_logstd.grad < 0).all()
    agent.zero_grad()
    torch.manual_seed(1)
    atla.sa_regularizer(agent, obs, starts, init, clean_mean, 0.15, 2, detach_std=True).backward()
    assert agent.actor_logstd.grad is None or (agent.actor_logstd.grad == 0).all()


def test_the_co_trained_adversary_is_scored_by_eval(tiny_checkpoints, tmp_path, capsys):
    from conftest import run_eval_in_process

    path = tiny_checkpoints["trident_atla"]
    adversary = os.path.join(os.path.dirname(path), "adversary.pt")
    saved = torch.load(adversary, weights_only=True)
    assert saved["algo"] == "adversary" and saved["kind"] == "sa-rl" and saved["global_step"] == 512
    done = torch.load(path, weights_only=True)
    w = done["resume"]["adversaries"][0]
    assert torch.equal(saved["state_dict"]["action_net.weight"], w["actor_mean.4.weight"])
    assert torch.equal(saved["state_dict"]["log_std"], w["actor_logstd"][0])
    out = tmp_path / "scored.json"
    code, _, err = run_eval_in_process([path, "--attack", "adversary", "--adversary", adversary, "--episodes", "2",
                                        "--max-steps", "5", "--calibration-episodes", "2", "--json", str(out)], capsys)
    assert code == 0, err
    import json

    (row,) = json.loads(out.read_text())["checkpoints"][0]["results"]
    assert row["attack"] == "adversary" and row["eps"] == saved["eps"] and row["detection"]["recall"] is not None


def test_resume_goes_on_with_the_eps_ramp_where_it_stopped(tmp_path):
    """The ramp scales the regularizer's ball (and with --attack-warmup every attack's eps: without it they attack at
    full eps from the start, as ATLA's); a resumed run takes it up at its iteration."""
    flags = [*TINY_FLAGS["trident_atla"], "--eps-warmup", "1.0", "--checkpoint-every", "1"]
    result = run(flags, tmp_path)
    assert result.returncode == 0, result.stderr

    def read(stdout, key):
        return [float(line.split(f"{key} ")[1].split()[0]) for line in stdout.splitlines() if line.startswith("iter ")]

    scales = read(result.stdout, "eps_scale")
    assert scales == [0.0, 0.25, 0.5, 0.75] and read(result.stdout, "attack_scale") == [1.0] * 4
    (tmp_path / "ramped").mkdir()
    ramped = run([*flags, "--attack-warmup"], tmp_path / "ramped")
    assert ramped.returncode == 0, ramped.stderr
    assert read(ramped.stdout, "attack_scale") == scales
    (path,) = glob.glob(str(tmp_path / "runs" / "*" / "trident.pt"))
    done = torch.load(path, weights_only=True)
    assert done["iteration"] == 4 and done["resume"]["adversary_curve"]["step"] == [128, 256, 384, 512]
    longer = dict(done, args=dict(done["args"], total_timesteps=6 * 128, accel="off"))
    torch.save(longer, tmp_path / "start.pt")
    result = run(["--resume", str(tmp_path / "start.pt")], tmp_path)
    assert result.returncode == 0, result.stderr
    scales = read(result.stdout, "eps_scale")
    assert scales == [4 / 6, 5 / 6] or np.allclose(scales, [0.667, 0.833], atol=1e-3)
    now = torch.load(tmp_path / "start.pt", weights_only=True)
    assert len(now["resume"]["adversary_curve"]["step"]) == 6


def test_the_training_curve_plots_from_the_co_trained_adversary(tiny_checkpoints, tmp_path, monkeypatch):
    import runpy

    adversary = os.path.join(os.path.dirname(tiny_checkpoints["trident_atla"]), "adversary.pt")
    out = tmp_path / "curve.png"
    monkeypatch.setattr(sys, "argv", ["atla_curve.py", adversary, "--png", str(out)])
    runpy.run_path(script(os.path.join("experiments", "atla_curve.py")), run_name="__main__")
    assert out.stat().st_size > 5000
    both = tmp_path / "arms.png"  # the study's arms side by side, on the agent's own steps
    monkeypatch.setattr(sys, "argv", ["atla_curve.py", adversary, adversary, "--labels", "a", "b", "--png", str(both)])
    runpy.run_path(script(os.path.join("experiments", "atla_curve.py")), run_name="__main__")
    assert both.stat().st_size > 5000
    monkeypatch.setattr(sys, "argv", ["atla_curve.py", adversary, adversary, "--labels", "a", "--png", str(both)])
    with pytest.raises(SystemExit) as e:
        runpy.run_path(script(os.path.join("experiments", "atla_curve.py")), run_name="__main__")
    assert "1 labels for 2 files" in str(e.value)
    monkeypatch.setattr(sys, "argv", ["atla_curve.py", tiny_checkpoints["trident_atla"], "--png", str(out)])
    with pytest.raises(SystemExit) as e:  # the agent's checkpoint is not the adversary's
        runpy.run_path(script(os.path.join("experiments", "atla_curve.py")), run_name="__main__")
    assert "not a trident_atla adversary.pt" in str(e.value)


def test_the_study_table_averages_each_million_env_steps_and_marks_the_unfinished_one():
    import runpy

    curve = runpy.run_path(script(os.path.join("experiments", "atla_curve.py")))
    steps = 2048.0 * np.arange(1, 1201)  # 2.46M env steps: two millions done, the third not
    values = np.where(steps <= 1e6, 1.0, np.where(steps <= 2e6, 3.0, 5.0))
    values[:5] = np.nan  # the first iterations have no finished episode yet
    assert curve["per_bin"](steps, values) == ["1", "3", "(5)"]
    assert curve["per_bin"](steps[:490], values[:490]) == ["1"]  # 2 iterations into the next: left out
    table = curve["table"]([(steps, values + 1, values, {})], ["arm"]).splitlines()
    assert table[2] == "| arm | clean | 1 | 3 | (5) |"
    assert table[3] == "|  | under the co-trained adversary | 2 | 4 | (6) |"
    # finer bins from a resumed leg's start: 1.0-1.5M is all 3s, 1.5-2M too, 2-2.5M the unfinished 5s
    assert curve["per_bin"](steps, values, start=1e6, size=0.5e6) == ["3", "3", "(5)"]
    fine = curve["table"]([(steps, values + 1, values, {})], ["arm"], start=1e6, size=0.5e6).splitlines()
    assert fine[0] == "| run | episodes | 1-1.5M | 1.5-2M | 2-2.5M |"


def test_train_on_copies_a_run_with_new_flags_and_resume_goes_on_under_them(tiny_checkpoints, tmp_path, capsys):
    """experiments/train_on.py: the tiny run (4 iterations) copied with a longer budget and --adv-lag 1 resumes
    from the copy, under those flags, and leaves the source as it was; bad input is one line and exit 2."""
    import runpy

    train_on = runpy.run_path(script(os.path.join("experiments", "train_on.py")))["main"]
    source, target = tiny_checkpoints["trident_atla"], tmp_path / "leg" / "trident.pt"
    train_on([source, str(target), "--set", "total_timesteps=640", "adv_lag=1", "accel=off"])
    result = run(["--resume", str(target)], tmp_path)
    assert result.returncode == 0, result.stderr
    now, before = (torch.load(p, weights_only=True) for p in (target, source))
    assert now["iteration"] == 5 and before["iteration"] == 4
    assert now["args"]["adv_lag"] == 1 and before["args"]["adv_lag"] == 0
    assert len(now["resume"]["adversary_snapshots"]) == 1  # the lag's snapshot of the cycle it began
    older = tmp_path / "older.pt"  # saved before --adv-lag existed: its args lack the flag, which still takes a value
    torch.save(dict(before, args={k: v for k, v in before["args"].items() if k != "adv_lag"}), older)
    train_on([str(older), str(tmp_path / "older_leg.pt"), "--set", "adv_lag=2"])
    assert torch.load(tmp_path / "older_leg.pt", weights_only=True)["args"]["adv_lag"] == 2
    stripped, foreign = tmp_path / "stripped.pt", tmp_path / "foreign.pt"
    torch.save(dict(before, resume=None), stripped)
    torch.save(dict(before, args={**before["args"], "no_such_flag": 1}), foreign)
    for argv, message in (([source, str(tmp_path / "a.pt"), "--set", "adv_lag=-1"], "--adv-lag must be"),
                          ([source, str(tmp_path / "a.pt"), "--set", "adv_lagg=1"], "not one of trident_atla.py"),
                          ([source, str(tmp_path / "a.pt"), "--set", "adv_lag=0.5"], "not a value of that flag"),
                          ([source, str(tmp_path / "a.pt"), "--set", "attack_space=pixels"], "not one of raw"),
                          ([str(stripped), str(tmp_path / "a.pt")], "holds no resume state"),
                          ([str(foreign), str(tmp_path / "a.pt")], "its args are not trident_atla.py's flags"),
                          ([source, str(target)], "exists already")):
        with pytest.raises(SystemExit) as e:
            train_on(argv)
        err = capsys.readouterr().err
        assert e.value.code == 2 and message in err and len(err.strip().splitlines()) == 1
        assert not (tmp_path / "a.pt").exists()


def test_train_on_gives_a_list_flag_missing_from_an_older_run_its_default_factory(tiny_checkpoints, tmp_path,
                                                                                    monkeypatch):
    """A flag whose default is a factory (adversary.py's list flags are) and that an older run's args lack still takes
    its default, and --set can change it: the script is seen here with one such flag added to its Args."""
    import dataclasses
    import importlib
    import runpy
    import types
    from typing import List

    Args = dataclasses.make_dataclass("Args", [("extra", List[int], dataclasses.field(default_factory=lambda: [1]))],
                                      bases=(atla.Args,))
    variant = types.SimpleNamespace(Args=Args, check_args=lambda args: None)
    real_import = importlib.import_module
    monkeypatch.setattr(importlib, "import_module",
                        lambda name: variant if name == "trident_atla" else real_import(name))
    train_on = runpy.run_path(script(os.path.join("experiments", "train_on.py")))["main"]
    train_on([tiny_checkpoints["trident_atla"], str(tmp_path / "kept.pt"), "--set", "adv_lag=1"])
    train_on([tiny_checkpoints["trident_atla"], str(tmp_path / "set.pt"), "--set", "extra=[2, 3]"])
    assert torch.load(tmp_path / "kept.pt", weights_only=True)["args"]["extra"] == [1]
    assert torch.load(tmp_path / "set.pt", weights_only=True)["args"]["extra"] == [2, 3]
