"""What the paper's figures compare must be what the scripts compute: measurement order, measuring
without side effects, the baselines' schedules and defaults, uniform replay, and the paper's
pieces checked where the training loop uses them."""
import dataclasses
import itertools
import math
import os
import signal
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

import sac_rr
import scaleac_pixel as px
import scaleac_state as sa
from conftest import ROOT, checkpoints_doc_snippet, fill_pixel_buffer, read_scalars, resolved_args, trained

sys.path.insert(0, os.path.join(ROOT, "benchmark"))
from timeline import reset_steps  # noqa: E402  train's reset bookkeeping, as the timeline figure replays it

SCRIPTS = {"sac_rr": sac_rr, "scaleac_state": sa, "scaleac_pixel": px}


def state_args(module, **overrides):
    values = dict(env_id="Hopper-v5", total_timesteps=200, learning_starts=100, batch_size=32, hidden_dim=32,
                  replay_ratio=2, eval_interval=0, dormant_interval=0, progress_bar=False, log_interval=50,
                  max_episode_steps=40)
    values.update(overrides)
    return module.Args(**values)


def pixel_args(**overrides):
    values = dict(env_id="cartpole-swingup", total_timesteps=60, learning_starts=40, batch_size=8, hidden_dim=32,
                  feature_dim=16, replay_ratio=1.0, num_critics=4, eval_interval=0, dormant_interval=0,
                  progress_bar=False, log_interval=10, max_episode_steps=25)
    values.update(overrides)
    return px.Args(**values)


def params_of(agent) -> dict:
    """Every parameter of an agent, by network."""
    if isinstance(agent, sa.ScaleAC):
        groups = {"actor": agent.actor.parameters(), "critic": agent.qf.parameters(),
                  "critic_target": agent.qf_target.parameters(), "log_alpha": [agent.log_alpha]}
    elif isinstance(agent, px.VisualScaleAC):
        groups = {**{name: m.parameters() for name, m in agent.networks().items()},
                  "critic_target": agent.critic_target.parameters()}
    else:
        groups = agent.param_groups()
    return {name: [p.detach().clone() for p in params] for name, params in groups.items()}


def assert_same_params(a: dict, b: dict):
    assert a.keys() == b.keys()
    for name in a:
        for x, y in zip(a[name], b[name]):
            assert torch.equal(x, y), name


def last_value(scalars, tag, step):
    values = [v for s, v in scalars[tag] if s == step]
    assert values, (tag, step)
    return values[-1]


# ------------------------------------------------------------------------------------------
# Measurement order: an evaluation or dormant measurement on an event's step sees the agent
# before the event (S&P, SR-SAC reset), compared with a run whose event never happens
# ------------------------------------------------------------------------------------------
def test_state_measurements_at_an_sp_step_see_the_agent_before_sp():
    common = dict(total_timesteps=200, shrink_perturb_interval=200, dormant_interval=200, eval_interval=200,
                  eval_episodes=1, shrink_perturb_networks="critic+actor")
    with_sp = trained(sa, state_args(sa, **common))
    without = trained(sa, state_args(sa, **common, shrink_perturb=False))
    assert with_sp["shrink_perturb_steps"] == [200]
    a, b = read_scalars(with_sp["run_dir"]), read_scalars(without["run_dir"])
    for tag in ["dormant/critic", "dormant/actor", "eval/episodic_return"]:
        assert last_value(a, tag, 200) == last_value(b, tag, 200), tag
    # the event did happen, after the measurements: the critics are the other run's, shrunk
    alpha = with_sp["agent"].args.shrink_perturb_alpha
    for p, q, p0 in zip(with_sp["agent"].qf.parameters(), without["agent"].qf.parameters(),
                        with_sp["agent"].initial_params["qf"]):
        torch.testing.assert_close(p, torch.lerp(q, p0, 1.0 - alpha), rtol=0, atol=1e-6)
        assert not torch.equal(p, q)
    # and what it changed is logged on its own tags, before and after, on the same samples
    for tag in ["dormant/critic_before_shrink_perturb", "dormant/critic_after_shrink_perturb"]:
        assert [s for s, _ in a[tag]] == [200], tag


def test_sac_measurements_at_a_reset_step_see_the_agent_before_the_reset():
    common = dict(total_timesteps=200, dormant_interval=200, eval_interval=200, eval_episodes=1)
    with_reset = trained(sac_rr, state_args(sac_rr, **common, reset_interval=50, reset_check_interval=200))
    without = trained(sac_rr, state_args(sac_rr, **common))
    assert with_reset["reset_steps"] == [200]
    a, b = read_scalars(with_reset["run_dir"]), read_scalars(without["run_dir"])
    for tag in ["dormant/critic", "dormant/actor", "eval/episodic_return"]:
        assert last_value(a, tag, 200) == last_value(b, tag, 200), tag
    # the reset did happen: every parameter is back at its initial value, unlike the other run's
    agent = with_reset["agent"]
    for name, params in agent.param_groups().items():
        for p, p0 in zip(params, agent.initial_params[name]):
            assert torch.equal(p, p0), name
    assert not torch.equal(without["agent"].qf.fc1.weight, agent.qf.fc1.weight)
    for tag in ["dormant/critic_before_reset", "dormant/critic_after_reset", "dormant/actor_after_reset"]:
        assert [s for s, _ in a[tag]] == [200], tag


@pytest.mark.slow
def test_pixel_measurements_at_an_sp_step_see_the_agent_before_sp(rendering):
    common = dict(total_timesteps=50, shrink_perturb_interval=50, dormant_interval=50, eval_interval=50,
                  eval_episodes=1)
    with_sp = trained(px, pixel_args(**common))
    without = trained(px, pixel_args(**common, shrink_perturb=False))
    assert with_sp["shrink_perturb_steps"] == [50]
    a, b = read_scalars(with_sp["run_dir"]), read_scalars(without["run_dir"])
    for tag in ["dormant/encoder", "dormant/critic", "dormant/actor", "eval/episodic_return"]:
        assert last_value(a, tag, 50) == last_value(b, tag, 50), tag
    assert "dormant/critic_after_shrink_perturb" in a
    assert not torch.equal(with_sp["agent"].encoder.convs[0].weight, without["agent"].encoder.convs[0].weight)


# ------------------------------------------------------------------------------------------
# Measuring does not change the run
# ------------------------------------------------------------------------------------------
def test_state_scripts_measuring_leaves_the_run_bit_identical():
    for module, extra in [(sa, dict(shrink_perturb_interval=60)), (sac_rr, dict(reset_interval=60, reset_check_interval=30))]:
        quiet = trained(module, state_args(module, **extra))
        busy = trained(module, state_args(module, **extra, dormant_interval=30, eval_interval=70, eval_episodes=1))
        other = trained(module, state_args(module, **extra, dormant_interval=50, eval_interval=40, eval_episodes=2))
        assert "dormant/critic" in read_scalars(busy["run_dir"])
        assert_same_params(params_of(quiet["agent"]), params_of(busy["agent"]))
        assert_same_params(params_of(quiet["agent"]), params_of(other["agent"]))


@pytest.mark.slow
def test_pixel_measuring_leaves_the_run_bit_identical(rendering):
    quiet = trained(px, pixel_args(shrink_perturb_interval=45))
    busy = trained(px, pixel_args(shrink_perturb_interval=45, dormant_interval=20, eval_interval=30, eval_episodes=1))
    assert "dormant/critic_before_shrink_perturb" in read_scalars(busy["run_dir"])
    assert_same_params(params_of(quiet["agent"]), params_of(busy["agent"]))


# ------------------------------------------------------------------------------------------
# SR-SAC's reset schedule (its train_parallel.py) and the exact alternative
# ------------------------------------------------------------------------------------------
def test_sr_sac_resets_at_the_first_check_after_the_interval_passed():
    # 2 updates per step from step 201: 20 updates by step 210 (not > 25), 40 by step 220: reset,
    # count restarts; 20 by 230, 40 by 240: reset; ... as SR-SAC's code with its 10-step eval interval
    out = trained(sac_rr, state_args(sac_rr, total_timesteps=300, learning_starts=200, reset_interval=25,
                                  reset_check_interval=10))
    assert out["reset_steps"] == [220, 240, 260, 280, 300]
    assert out["reset_at_updates"] == [40, 80, 120, 160, 200]


def test_exact_reset_schedule_follows_multiples_of_the_interval():
    out = trained(sac_rr, state_args(sac_rr, total_timesteps=230, learning_starts=200, replay_ratio=3, reset_interval=7,
                                  reset_check_interval=0))
    # 3 updates per step: the steps whose updates reach 7, 14, 21, ... (update counts 9, 15, 21, ...)
    assert out["reset_at_updates"] == [9, 15, 21, 30, 36, 42, 51, 57, 63, 72, 78, 84]
    assert out["critic_updates"] == 90


def sr_sac_reset_steps(replay_ratio: int, start_training: int, last_step: int, reset_interval: int = 2_560_000,
                       eval_interval: int = 5000, first_update_step=None) -> list:
    """The env steps at which SR-SAC's train_parallel.py resets, its loop's bookkeeping line by line:
    `for i in range(1, max_steps + 1)`: random actions while `i < start_training`, updates when
    `i >= start_training`, then `if update_count > reset_interval and i % eval_interval == 0`.
    `first_update_step` start_training + 1: the same rule in REDQ's loop (the paper's SR-SAC on
    MuJoCo, App. B.1), whose first updates come at its (start_steps + 1)-th env step, as ours."""
    first_update_step = start_training if first_update_step is None else first_update_step
    update_count, resets = 0, []
    for i in range(1, last_step + 1):
        if i >= first_update_step:
            update_count += replay_ratio
        if update_count > reset_interval and i % eval_interval == 0:
            resets.append(i)
            update_count = 0
    return resets


@pytest.mark.parametrize("replay_ratio", [8, 16, 32, 64, 128])
@pytest.mark.parametrize("env_id", ["humanoid-run", "Humanoid-v5"])
def test_sr_sac_reset_points_equal_the_reference_loops_at_every_ratio_of_its_sweep(replay_ratio, env_id):
    """The suite defaults (DMC: 10000 random steps, MuJoCo: 5000; 2.56M updates, checks every 5000
    steps): on DMC the steps SR-SAC's own loop gives, on MuJoCo those of its rule in REDQ's loop
    (RR 128: 30000, 55000, 80000 on both; without the head start DMC would wait for 35000, and with
    it MuJoCo would reset at 25000)."""
    args = sac_rr.Args(env_id=env_id, replay_ratio=replay_ratio, reset_interval=2_560_000)
    learning_starts = sac_rr.resolve(args).learning_starts
    last_step = learning_starts + 3 * 2_560_000 // replay_ratio + 20_000  # three resets and more
    dmc = env_id == "humanoid-run"
    expected = sr_sac_reset_steps(replay_ratio, start_training=learning_starts, last_step=last_step,
                                  first_update_step=None if dmc else learning_starts + 1)
    assert reset_steps(args, last_step) == expected and len(expected) >= 3
    if replay_ratio == 128:
        assert expected[:3] == [30_000, 55_000, 80_000]


def test_a_reset_interval_below_the_ratio_keeps_sr_sacs_first_reset():
    """100 updates at RR 128: SR-SAC resets at its first update step, 10000, and every check after;
    a head start counted during the warm-up would reset at 5000, before any update, and skip 10000."""
    args = sac_rr.Args(env_id="humanoid-run", replay_ratio=128, reset_interval=100)
    expected = sr_sac_reset_steps(128, start_training=10_000, last_step=30_000, reset_interval=100)
    assert reset_steps(args, 30_000) == expected == [10_000, 15_000, 20_000, 25_000, 30_000]


@pytest.mark.parametrize("env_id, loop", [("cartpole-swingup", "SR-SAC's"), ("Hopper-v5", "REDQ's")])
def test_sr_sac_reset_points_in_a_run_equal_the_reference_loops(env_id, loop):
    """Real runs, scaled down (RR 4, 80 updates = 20 env steps, checks every 10 steps, 30 random
    steps): DMC resets where SR-SAC's loop does (50, 80, 110), MuJoCo where REDQ's loop with
    SR-SAC's rule does (60, 90, 120)."""
    out = trained(sac_rr, state_args(sac_rr, env_id=env_id, total_timesteps=120, learning_starts=30, replay_ratio=4,
                                  reset_interval=80, reset_check_interval=10))
    first_update_step = 30 if loop == "SR-SAC's" else 31
    expected = sr_sac_reset_steps(4, start_training=30, last_step=120, reset_interval=80, eval_interval=10,
                                  first_update_step=first_update_step)
    assert out["reset_steps"] == expected == ([50, 80, 110] if loop == "SR-SAC's" else [60, 90, 120])


# ------------------------------------------------------------------------------------------
# Figure 1's SAC: the critic's replay ratio raised as Chen et al. (policy delay)
# ------------------------------------------------------------------------------------------
def test_sac_policy_update_interval_follows_redq(monkeypatch):
    calls = []
    for name in ["update_critic", "update_actor"]:
        original = getattr(sac_rr.SAC, name)

        def counted(self, *a, _name=name, _original=original, **k):
            calls.append(_name)
            return _original(self, *a, **k)

        monkeypatch.setattr(sac_rr.SAC, name, counted)
    out = trained(sac_rr, state_args(sac_rr, total_timesteps=202, learning_starts=200, replay_ratio=10,
                                  policy_update_interval=4))
    assert out["critic_updates"] == 20 and out["actor_updates"] == 6  # after critic updates 4, 8, 10 of each step
    positions = [calls[:i].count("update_critic") for i, c in enumerate(calls) if c == "update_actor"]
    assert positions == [4, 8, 10, 14, 18, 20]
    out = trained(sac_rr, state_args(sac_rr, total_timesteps=202, learning_starts=200, replay_ratio=3))
    assert out["actor_updates"] == 6  # the default: SAC's actor update after every critic update


# ------------------------------------------------------------------------------------------
# Suite defaults of the codebases the paper ran on
# ------------------------------------------------------------------------------------------
def suite_defaults_with_entropy(module, args, act_dim: int) -> dict:
    return {**vars(module.resolve(args, act_dim)), "dmc": module.is_dmc(args.env_id)}


def test_suite_defaults_learning_starts_and_target_entropy(monkeypatch):
    for module in (sac_rr, sa):
        mujoco = suite_defaults_with_entropy(module, module.Args(env_id="Hopper-v5"), act_dim=3)
        assert (mujoco["learning_starts"], mujoco["target_entropy"]) == (5000, -1.0)  # REDQ's code
        other = suite_defaults_with_entropy(module, module.Args(env_id="InvertedPendulum-v5"), act_dim=1)
        assert other["target_entropy"] == -1.0  # -|A| where REDQ's table has no entry
        dmc = suite_defaults_with_entropy(module, module.Args(env_id="humanoid-run"), act_dim=21)
        assert (dmc["dmc"], dmc["learning_starts"], dmc["target_entropy"]) == (True, 10_000, -10.5)  # SR-SAC's
        given = suite_defaults_with_entropy(
            module, module.Args(env_id="humanoid-run", learning_starts=7, target_entropy=-3.0), act_dim=21)
        assert (given["learning_starts"], given["target_entropy"]) == (7, -3.0)
    # the run uses what resolve resolves (a stand-in resolves 37 for the 10000 above, checked there)
    resolve = sac_rr.resolve
    monkeypatch.setattr(sac_rr, "resolve", lambda args, act_dim=None: dataclasses.replace(resolve(args, act_dim),
                                                                                        learning_starts=37))
    out = trained(sac_rr, state_args(sac_rr, env_id="cartpole-swingup", total_timesteps=40, learning_starts=None,
                                  batch_size=16, replay_ratio=1))
    assert out["critic_updates"] == 3 and out["resolved"]["learning_starts"] == 37
    assert out["agent"].args.target_entropy == -0.5


@pytest.mark.parametrize("env_id, expected", [("Hopper-v5", "mean"), ("cartpole-swingup", "min")])
def test_sac_actor_q_follows_the_suites_codebase(env_id, expected, tmp_path):
    """SAC's actor loss: the critics' mean on MuJoCo (REDQ's code), their min on DMC (SR-SAC's);
    the run uses it and logs it with the resolved hyperparameters; the flag overrides it."""
    out = trained(sac_rr, state_args(sac_rr, env_id=env_id, total_timesteps=102, learning_starts=100, replay_ratio=1),
                       run_dir=str(tmp_path / "run"))
    assert out["resolved"]["actor_q"] == out["agent"].args.actor_q == expected
    from tbparse import SummaryReader

    text = SummaryReader(str(tmp_path / "run")).text
    table = text[text.tag == "hyperparameters"].value.iloc[0]
    assert f"|resolved_actor_q|{expected}|" in table
    other = {"mean": "min", "min": "mean"}[expected]
    assert sac_rr.resolve(sac_rr.Args(env_id=env_id, actor_q=other)).actor_q == other


# ------------------------------------------------------------------------------------------
# DrQ-v2's per-task configuration
# ------------------------------------------------------------------------------------------
def is_orthogonal(weight: torch.Tensor, gain: float) -> bool:
    """weight [rows, cols] with orthonormal rows or columns (the shorter side), scaled by gain."""
    w = weight if weight.shape[0] <= weight.shape[1] else weight.T
    return torch.allclose(w @ w.T, gain**2 * torch.eye(w.shape[0]), atol=1e-4)


@pytest.mark.parametrize("module", [sac_rr, sa])
def test_dmc_networks_are_sr_sacs_and_mujoco_networks_redqs(module):
    """On DMC (SR-SAC's code, jaxrl): orthogonal weights of gain sqrt(2) in every layer (log-sigma
    head: gain 1), zero biases, log sigma squashed into [-10, 2] by a tanh. On MuJoCo (REDQ's code):
    Xavier-uniform weights, log sigma clamped into [-20, 2]. An explicit --network-style wins."""
    torch.manual_seed(0)
    assert module.resolve(module.Args(env_id="cheetah-run")).network_style == "sr-sac"
    assert module.resolve(module.Args(env_id="Hopper-v5")).network_style == "redq"
    assert module.resolve(module.Args(env_id="cheetah-run", network_style="redq")).network_style == "redq"
    actor = module.Actor(17, 6, 64, -np.ones(6), np.ones(6), "sr-sac")
    for layer, gain in [(actor.fc1, math.sqrt(2)), (actor.fc2, math.sqrt(2)), (actor.fc_mean, math.sqrt(2)),
                        (actor.fc_log_std, 1.0)]:
        assert is_orthogonal(layer.weight.detach(), gain) and not layer.bias.any()
    critic = module.EnsembleCritic(3, 17, 6, 64, "sr-sac")
    for layer in (critic.fc1, critic.fc2, critic.fc3):
        assert all(is_orthogonal(member, math.sqrt(2)) for member in layer.weight.detach()) and not layer.bias.any()
    assert not is_orthogonal(module.Actor(17, 6, 64, -np.ones(6), np.ones(6)).fc2.weight.detach(), math.sqrt(2))
    # log sigma: -10 + 6 (1 + tanh(x)) for SR-SAC, clamp(x, -20, 2) for REDQ
    with torch.no_grad():
        for style, expected in [("sr-sac", lambda x: -10.0 + 6.0 * (1.0 + torch.tanh(x))),
                                ("redq", lambda x: x.clamp(-20.0, 2.0))]:
            net = module.Actor(17, 6, 64, -np.ones(6), np.ones(6), style)
            obs = 30.0 * torch.randn(64, 17)  # large inputs reach both ends
            raw = net.fc_log_std(net.hidden_activations(obs)[-1])
            log_std = net(obs)[1]
            assert torch.allclose(log_std, expected(raw)) and log_std.min() < -5 and log_std.max() > 1
    # a run uses the resolved style, and a saved model keeps it
    out = trained(module, state_args(module, env_id="cartpole-swingup", total_timesteps=110, learning_starts=100,
                                  save_model=True))
    assert out["agent"].actor.style == "sr-sac" and out["resolved"]["network_style"] == "sr-sac"
    load_model = checkpoints_doc_snippet()["load_model"]
    actor, _ = load_model(module, os.path.join(out["run_dir"], f"{out['agent'].args.exp_name}.model"))
    assert actor.style == "sr-sac"
    assert trained(module, state_args(module, total_timesteps=110, learning_starts=100))["agent"].actor.style == "redq"


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_a_run_resolves_its_settings_one_way(tmp_path, name, rendering):
    """Issue 12, then 44: the check, the run's logs and the agent see one resolution of the flags: the
    harness's Args (config.json's), the Args the agent trains with and `resolve` called here agree."""
    module = SCRIPTS[name]
    args = pixel_args(total_timesteps=45) if module is px else state_args(module, total_timesteps=110)
    out = trained(module, args, run_dir=str(tmp_path / "run"))
    expected = resolved_args(module, args, act_dim=out["agent"].actor.fc_mean.out_features if module is not px
                             else 1)
    assert out["resolved"] == vars(expected) == vars(out["agent"].args)
    assert all(value is not None and value != "auto" for name, value in vars(expected).items()
               if name in {"replay_ratio", "total_timesteps", "exp_name", "learning_starts"})


def test_drqv2_exploration_schedule_and_the_noise_act_adds(monkeypatch, tmp_path, rendering):
    """DrQ-v2's linear(1.0, 0.1, duration) std over agent steps; the loop sets it every step (the
    std of a run's last step), and act() adds unclipped Gaussian noise of that std to mu(s)."""
    assert [px.std_schedule(t, 1000) for t in (0, 250, 500, 1000, 5000)] == pytest.approx([1.0, 0.775, 0.55, 0.1, 0.1])
    durations = []
    real = px.std_schedule
    monkeypatch.setattr(px, "std_schedule", lambda step, duration, *a: durations.append(duration) or real(step, 90))
    out = trained(px, pixel_args(total_timesteps=45, env_id="cartpole-swingup"), run_dir=str(tmp_path / "run"))
    assert set(durations) == {100_000} and len(durations) == 45  # cartpole-swingup is easy: 100k; every step
    agent = out["agent"]
    assert float(agent.std) == pytest.approx(real(45, 90))  # 0.55
    torch.manual_seed(0)
    obs = np.random.default_rng(0).integers(0, 256, (9, 84, 84), dtype=np.uint8)
    with torch.no_grad():
        agent.std.fill_(0.2)
        mu = agent.act(obs, deterministic=True)
        noise = np.stack([agent.act(obs) for _ in range(2000)]) - mu
    assert np.all(np.abs(mu) < 0.6)  # away from the bounds, so the clamp into (-1, 1) cuts nothing
    assert noise.std() == pytest.approx(0.2, rel=0.05) and abs(noise.mean()) < 0.02
    assert np.abs(noise).max() > 0.3  # unclipped: the target's clip (0.3) is not applied when acting


def test_drqv2_task_overrides_and_difficulty():
    walker = px.resolve(px.Args(env_id="walker-stand"))
    assert (walker.n_step, walker.batch_size, px.difficulty("walker-stand"), walker.std_schedule_steps) == (
        1, 512, "easy", 100_000)
    hopper = px.resolve(px.Args(env_id="hopper-hop"))
    assert (hopper.n_step, hopper.batch_size, px.difficulty("hopper-hop"), hopper.std_schedule_steps) == (
        3, 256, "medium", 500_000)
    reacher = px.resolve(px.Args(env_id="reacher-hard"))
    assert (reacher.n_step, reacher.batch_size, px.difficulty("reacher-hard")) == (3, 256, "medium")
    assert px.difficulty("reacher-easy") == "medium"
    assert px.resolve(px.Args(env_id="quadruped-run")).buffer_size == 100_000
    assert px.resolve(px.Args(env_id="walker-run")).n_step == 1
    humanoid = px.resolve(px.Args(env_id="humanoid-walk"))
    assert (humanoid.lr, humanoid.feature_dim, px.difficulty("humanoid-walk")) == (8e-5, 100, "hard")
    given = px.resolve(px.Args(env_id="walker-stand", n_step=3, batch_size=64))
    assert (given.n_step, given.batch_size) == (3, 64)


def _grid_lengths(name: str) -> dict:  # a paper grid's explicit --total-timesteps per task
    import json

    with open(os.path.join(ROOT, "benchmark", "sweeps", name)) as f:
        grid = json.load(f)
    flags = grid.get("env_flags") or {env: grid["flags"] for env in grid["env_ids"]}  # per task, or the grid's
    return {env: int(flags.split()[-1]) for env, flags in flags.items()}


@pytest.mark.parametrize("module", [sac_rr, sa], ids=["sac_rr", "scaleac_state"])
def test_the_run_length_is_the_tasks_in_the_papers_codebases(module, tmp_path, monkeypatch):
    """--total-timesteps not given: REDQ's lengths on MuJoCo (mbpo_epoches x 1000; 300k, our choice, where
    REDQ has none), Appendix D's 0.2M on the DMC walker series, SR-SAC's 1M on the rest of DMC, as the paper
    grids give them; a given flag wins; the length and the replay it sizes are in config.json."""
    lengths = {env: module.resolve(module.Args(env_id=env)).total_timesteps for env in
               ("Hopper-v5", "HalfCheetah-v5", "Walker2d-v5", "Ant-v5", "Humanoid-v5", "InvertedPendulum-v5",
                "dog-run", "humanoid-run", "walker-walk", "walker-run", "walker-stand")}
    assert lengths == {"Hopper-v5": 125_000, "HalfCheetah-v5": 400_000, "Walker2d-v5": 300_000, "Ant-v5": 300_000,
                       "Humanoid-v5": 300_000, "InvertedPendulum-v5": 300_000, "dog-run": 1_000_000,
                       "humanoid-run": 1_000_000, "walker-walk": 200_000, "walker-run": 200_000,
                       "walker-stand": 200_000}
    for grid in ("paper_fig2.json", "paper_fig4.json", "paper_appD_walker.json"):
        assert all(module.resolve(module.Args(env_id=env)).total_timesteps == steps
                   for env, steps in _grid_lengths(grid).items()), grid
    assert module.resolve(module.Args(env_id="Hopper-v5", total_timesteps=5000)).total_timesteps == 5000
    monkeypatch.chdir(tmp_path)
    import json

    for env_id, length in [("InvertedPendulum-v5", 300_000), ("walker-walk" if module is sac_rr else "walker-run",
                                                               200_000)]:
        with module.Run(module.Args(env_id=env_id, progress_bar=False), str(tmp_path / env_id)) as run:
            assert run.args.total_timesteps == length and run.flags.total_timesteps is None
            run.stop = signal.SIGINT  # leave without the final checkpoint
        config = json.loads((tmp_path / env_id / "config.json").read_text())
        assert config["flags"]["total_timesteps"] is None and config["resolved"]["total_timesteps"] == length
        assert config["replay_capacity"] == length  # min(--buffer-size 1M, the run's length)


def test_the_pixel_run_length_is_drqv2s_frames_for_the_tasks_difficulty():
    """DrQ-v2's num_train_frames (easy 1.1M, medium 3.1M, hard 30.1M) over the action repeat, as the Figure 7
    grid gives them; a given flag wins."""
    steps = {env: px.resolve(px.Args(env_id=env)).total_timesteps for env in
             ("walker-stand", "reacher-hard", "hopper-hop", "humanoid-run")}
    assert steps == {"walker-stand": 550_000, "reacher-hard": 1_550_000, "hopper-hop": 1_550_000,
                     "humanoid-run": 15_050_000}
    assert _grid_lengths("paper_fig7.json") == {env: steps[env] for env in ("walker-stand", "reacher-hard",
                                                                               "hopper-hop")}
    assert px.resolve(px.Args(env_id="walker-stand", action_repeat=4)).total_timesteps == 275_000
    assert px.resolve(px.Args(env_id="walker-stand", total_timesteps=60)).total_timesteps == 60


def test_the_update_step_samples_the_resolved_batch_size(monkeypatch):
    args = pixel_args(env_id="walker-stand", batch_size=None, num_critics=2)
    resolved = px.resolve(args)
    agent = px.VisualScaleAC((9, 32, 32), 6, resolved, torch.device("cpu"))
    rb = fill_pixel_buffer(px.FrameReplayBuffer(200, (3, 32, 32), 6, 3, resolved.n_step, 0.99, "cpu"), act_dim=6)
    sizes = []
    original = px.FrameReplayBuffer.sample
    monkeypatch.setattr(px.FrameReplayBuffer, "sample", lambda self, b, g=None: sizes.append(b) or original(self, b, g))
    px.make_update_step(agent, rb, resolved)(True)
    assert sizes == [512] and rb.n_step == 1


# ------------------------------------------------------------------------------------------
# Uniform replay sampling
# ------------------------------------------------------------------------------------------
def dispersion(indices: torch.Tensor, size: int) -> float:
    """Variance / mean of the per-index counts: 1 for a uniform draw (Poisson counts), larger when
    some indices are favoured."""
    counts = torch.bincount(indices, minlength=size).double()
    return float(counts.var() / counts.mean())


def test_uniform_indices_are_unbiased_at_ten_million():
    size, draws = 10_000_000, 20_000_000
    # the statistic sees the old float32 draw's bias (indices hit by one or two of 2^24 floats)
    old = (torch.rand(draws, generator=torch.Generator().manual_seed(0)) * size).long().clamp_(max=size - 1)
    assert dispersion(old, size) > 1.1
    size_tensor = torch.tensor(size)
    for name, module in SCRIPTS.items():
        new = module.uniform_indices(draws, size_tensor, torch.Generator().manual_seed(1))
        assert int(new.min()) >= 0 and int(new.max()) < size
        assert abs(dispersion(new, size) - 1.0) < 0.005, name  # 10 standard errors of a Poisson's dispersion
        del new
    # the bias bound the draw guarantees: 2^62 residues spread over `size` indices
    assert size / 2 ** module.RANDOM_BITS < 1e-6


def test_buffers_sample_what_they_hold_uniformly():
    for module in (sac_rr, sa):
        rb = module.ReplayBuffer(1000, 1, 1, "cpu")
        for i in range(10):
            rb.add(np.array([float(i)]), np.zeros(1), 0.0, np.zeros(1), False)
        obs = rb.sample(50_000, torch.Generator().manual_seed(0))["obs"][:, 0].long()
        counts = torch.bincount(obs, minlength=10).double()
        assert counts.numel() == 10 and (counts / 5000 - 1).abs().max() < 0.06
        # the measurement generator is its own: sampling with it leaves torch's global stream untouched
        torch.manual_seed(3)
        expected = torch.rand(1)
        torch.manual_seed(3)
        rb.sample(8, torch.Generator().manual_seed(5))
        assert torch.equal(torch.rand(1), expected)


# ------------------------------------------------------------------------------------------
# The paper's pieces where training uses them
# ------------------------------------------------------------------------------------------
class StepHook(gym.Wrapper):
    def __init__(self, env, hook):
        super().__init__(env)
        self.hook = hook

    def step(self, action):
        self.hook()
        return self.env.step(action)


def record_around_events(monkeypatch, module, train_seed):
    """Snapshots of every parameter after each env step's updates (the non-finite guard runs there) and
    before the next env step (the training env's step): whatever changes in between is the
    step's event (S&P or reset), and nothing else."""
    after_updates, before_next_step, holder = {}, {}, {}
    original_guard = module.Run.after_updates

    def guard(run, *a, **k):
        agent, global_step = run.state["agent"], run.progress.global_step
        holder["agent"], holder["step"] = agent, global_step
        after_updates[global_step] = params_of(agent)
        return original_guard(run, *a, **k)

    def hook():
        if "agent" in holder:
            before_next_step[holder["step"]] = params_of(holder["agent"])

    original_make_env = module.make_env

    def make_env(*a, **k):
        env = original_make_env(*a, **k)
        seed = a[1] if len(a) > 1 else k["seed"]
        return StepHook(env, hook) if seed == train_seed else env

    monkeypatch.setattr(module.Run, "after_updates", guard)
    monkeypatch.setattr(module, "make_env", make_env)
    return after_updates, before_next_step


@pytest.mark.parametrize("env_id, touched", [("Hopper-v5", {"critic", "critic_target"}),
                                             ("cartpole-swingup", {"critic", "critic_target", "actor"})])
def test_state_sp_in_a_run_moves_only_the_resolved_networks_at_multiples_of_t_r(monkeypatch, env_id, touched):
    after, before_next = record_around_events(monkeypatch, sa, train_seed=1)
    out = trained(sa, state_args(sa, env_id=env_id, total_timesteps=100, learning_starts=20, shrink_perturb_interval=30,
                              policy_update_interval=1))
    agent, alpha = out["agent"], 0.8
    initial = {"actor": agent.initial_params["actor"], "critic": agent.initial_params["qf"],
               "critic_target": agent.initial_params["qf"]}
    checked = 0
    for step in range(21, 100):
        for name in after[step]:
            moved = not all(torch.equal(x, y) for x, y in zip(after[step][name], before_next[step][name]))
            if step % 30 == 0 and name in touched:  # Line 18: t mod T_R = 0; Eq. (6)-(7) towards theta_0 / phi_0
                for x, y, x0 in zip(after[step][name], before_next[step][name], initial[name]):
                    torch.testing.assert_close(y, torch.lerp(x, x0, 1.0 - alpha), rtol=0, atol=1e-6)
                    assert (y - x0).norm() <= alpha * (x - x0).norm() * (1 + 1e-5)
                checked += 1
            else:
                assert not moved, (step, name)  # log_alpha never moves at S&P
    assert checked == 3 * len(touched) and out["shrink_perturb_steps"] == [30, 60, 90]


@pytest.mark.slow
def test_pixel_sp_in_a_run_moves_encoder_critic_actor_at_multiples_of_t_r(monkeypatch, rendering):
    after, before_next = record_around_events(monkeypatch, px, train_seed=1)
    out = trained(px, pixel_args(total_timesteps=55, learning_starts=20, shrink_perturb_interval=25,
                              shrink_perturb_networks="encoder+critic"))
    agent = out["agent"]
    for step in range(21, 55):
        for name in after[step]:
            moved = not all(torch.equal(x, y) for x, y in zip(after[step][name], before_next[step][name]))
            if step % 25 == 0 and name in ("encoder", "critic", "critic_target"):
                init = agent.initial_params["critic" if name == "critic_target" else name]
                for x, y, x0 in zip(after[step][name], before_next[step][name], init):
                    torch.testing.assert_close(y, torch.lerp(x, x0, 0.2), rtol=0, atol=1e-6)
            else:
                assert not moved, (step, name)


def test_sac_reset_in_a_run_happens_only_at_its_steps(monkeypatch):
    after, before_next = record_around_events(monkeypatch, sac_rr, train_seed=1)
    out = trained(sac_rr, state_args(sac_rr, total_timesteps=100, learning_starts=20, reset_interval=30,
                                  reset_check_interval=20))
    assert out["reset_steps"] == [40, 60, 80, 100]
    agent = out["agent"]
    for step in range(21, 100):
        for name in after[step]:
            same = all(torch.equal(x, y) for x, y in zip(after[step][name], before_next[step][name]))
            if step in out["reset_steps"]:
                assert all(torch.equal(y, y0) for y, y0 in zip(before_next[step][name], agent.initial_params[name]))
            else:
                assert same, (step, name)


@pytest.mark.parametrize("amplitude_scaling, low, high", [(True, 0.8, 1.2), (True, 1.5, 1.5), (False, 0.8, 1.2)])
def test_state_updates_consume_amplitude_scaled_minibatches(monkeypatch, amplitude_scaling, low, high):
    seen = []
    original = sa.ScaleAC.update_critic

    def recording(self, data, *a, **k):
        seen.append({key: value.clone() for key, value in data.items()})
        return original(self, data, *a, **k)

    monkeypatch.setattr(sa.ScaleAC, "update_critic", recording)
    out = trained(sa, state_args(sa, total_timesteps=110, learning_starts=100, amplitude_scaling=amplitude_scaling,
                              ras_low=low, ras_high=high))
    rb = out["buffer"]
    stored_actions = rb.actions[: rb.size]
    assert len(seen) == 20
    for data in seen:
        # find each sampled transition in the buffer by its action (continuous random actions are unique)
        rows = torch.cdist(data["actions"], stored_actions).argmin(dim=1)
        assert torch.equal(data["actions"], stored_actions[rows])
        obs, next_obs = rb.obs[rows], rb.next_obs[rows]
        assert torch.equal(data["rewards"], rb.rewards[rows])
        if not amplitude_scaling:
            assert torch.equal(data["obs"], obs) and torch.equal(data["next_obs"], next_obs)
            continue
        z = data["obs"][:, 0] / obs[:, 0]  # Hopper's first entry, the torso height, is never 0
        torch.testing.assert_close(data["obs"], obs * z[:, None], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(data["next_obs"], next_obs * z[:, None], rtol=1e-5, atol=1e-6)  # the same z
        assert z.min() >= low - 1e-6 and z.max() <= high + 1e-6
        if low < high:
            assert z.std() > 0.05  # one z per transition
        else:
            torch.testing.assert_close(z, torch.full_like(z, low))


def find_shift(shifted: torch.Tensor, image: torch.Tensor, pad: int = 4):
    """The one (dx, dy) in [0, 2 pad]^2 whose window of the replicate-padded image equals `shifted`."""
    padded = F.pad(image[None], (pad,) * 4, mode="replicate")[0]
    size = image.shape[-1]
    found = [(dx, dy) for dy in range(2 * pad + 1) for dx in range(2 * pad + 1)
             if torch.allclose(shifted, padded[:, dy:dy + size, dx:dx + size], atol=1e-2, rtol=0)]
    return found[0] if len(found) == 1 else None


@pytest.mark.parametrize("augmentation", [True, False])
def test_pixel_updates_consume_independently_shifted_minibatches(monkeypatch, augmentation):
    torch.manual_seed(0)
    args = pixel_args(augmentation=augmentation, batch_size=16)
    agent = px.VisualScaleAC((9, 32, 32), 2, px.resolve(args), torch.device("cpu"))
    rb = fill_pixel_buffer(px.FrameReplayBuffer(200, (3, 32, 32), 2, 3, 3, 0.99, "cpu"), act_dim=2)
    samples, encoder_inputs = [], []
    original_sample = px.FrameReplayBuffer.sample
    monkeypatch.setattr(px.FrameReplayBuffer, "sample",
                        lambda self, b, g=None: samples.append(original_sample(self, b, g)) or samples[-1])
    original_forward = px.Encoder.forward
    monkeypatch.setattr(px.Encoder, "forward", lambda self, obs: encoder_inputs.append(obs.clone()) or
                        original_forward(self, obs))
    px.make_update_step(agent, rb, args)(True)
    (data,) = samples
    obs_in, next_obs_in = encoder_inputs  # the update encodes obs, then next obs
    if not augmentation:
        assert torch.equal(obs_in, data["obs"].float()) and torch.equal(next_obs_in, data["next_obs"].float())
        return
    obs_shifts = [find_shift(obs_in[i], data["obs"][i].float()) for i in range(16)]
    next_shifts = [find_shift(next_obs_in[i], data["next_obs"][i].float()) for i in range(16)]
    assert None not in obs_shifts and None not in next_shifts  # each an integer shift within +-4 pixels
    assert obs_shifts != next_shifts  # drawn independently for obs and next obs
    assert len(set(obs_shifts)) > 5  # and per sample


def chi_square_uniform(counts: list) -> float:
    expected = sum(counts) / len(counts)
    return sum((c - expected) ** 2 / expected for c in counts)


# 99.9% quantiles of the chi-square distribution (dof = number of subsets - 1)
CHI2_999 = {5: 20.52, 9: 27.88}


def subset_counts(draws, n, m):
    subsets = {frozenset(c): 0 for c in itertools.combinations(range(n), m)}
    for d in draws:
        assert len(set(d)) == m
        subsets[frozenset(d)] += 1
    return list(subsets.values())


def test_state_target_critics_are_redrawn_uniformly_for_every_update(monkeypatch):
    draws = []
    original = sa.EnsembleCritic.forward

    def recording(self, obs, action, members=None):
        if members is not None:  # only the target computation evaluates a subset
            draws.append(tuple(members.tolist()))
        return original(self, obs, action, members)

    monkeypatch.setattr(sa.EnsembleCritic, "forward", recording)
    out = trained(sa, state_args(sa, total_timesteps=120, learning_starts=20, num_critics=5, num_min_critics=2,
                              replay_ratio=20, batch_size=8, hidden_dim=8, shrink_perturb=False))
    assert len(draws) == out["critic_updates"] == 2000  # one draw per critic update
    counts = subset_counts(draws, 5, 2)
    assert chi_square_uniform(counts) < CHI2_999[9], counts
    assert sum(a != b for a, b in zip(draws, draws[1:])) > 1500  # redrawn, not reused


def test_pixel_target_heads_are_redrawn_uniformly_for_every_update(monkeypatch):
    torch.manual_seed(0)
    args = pixel_args(num_critics=4, num_min_critics=2, batch_size=4, hidden_dim=8, feature_dim=4)
    agent = px.VisualScaleAC((9, 16, 16), 2, px.resolve(args), torch.device("cpu"))
    rb = fill_pixel_buffer(px.FrameReplayBuffer(200, (3, 16, 16), 2, 3, 3, 0.99, "cpu"), act_dim=2, frame_size=16)
    draws = []
    original = px.Critic.forward

    def recording(self, h, action, members=None):
        if members is not None:
            draws.append(tuple(members.tolist()))
        return original(self, h, action, members)

    monkeypatch.setattr(px.Critic, "forward", recording)
    update = px.make_update_step(agent, rb, args)
    for _ in range(600):
        update(False)
    assert len(draws) == 600
    assert chi_square_uniform(subset_counts(draws, 4, 2)) < CHI2_999[5]


# ------------------------------------------------------------------------------------------
# The pixel update against a plain DrQ-v2 update, written separately from its description
# ------------------------------------------------------------------------------------------
class PlainDrQv2:
    """DrQ-v2's networks as its paper and code describe them: an encoder, an actor and a critic with
    their own trunks (Linear, LayerNorm, Tanh), twin Q heads, a target critic."""

    def __init__(self, ours: px.VisualScaleAC, lr: float):
        def head(source, i):
            layers = []
            for ensemble in [source.fc1, source.fc2, source.fc3]:
                layer = nn.Linear(*ensemble.weight.shape[1:])
                with torch.no_grad():
                    layer.weight.copy_(ensemble.weight[i].T)
                    layer.bias.copy_(ensemble.bias[i, 0])
                layers.append(layer)
            return nn.Sequential(layers[0], nn.ReLU(), layers[1], nn.ReLU(), layers[2])

        def critic(source):
            linear = source.trunk[0]
            trunk = nn.Sequential(nn.Linear(linear.in_features, linear.out_features),
                                  nn.LayerNorm(linear.out_features), nn.Tanh())
            trunk.load_state_dict(source.trunk.state_dict())
            return nn.ModuleDict({"trunk": trunk, "q1": head(source, 0), "q2": head(source, 1)})

        import copy
        self.encoder = copy.deepcopy(ours.encoder)
        self.actor = copy.deepcopy(ours.actor)
        self.critic = critic(ours.critic)
        self.critic_target = critic(ours.critic_target)
        self.encoder_opt = torch.optim.Adam(self.encoder.parameters(), lr=lr)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=lr)

    @staticmethod
    def q(critic, h, action):
        x = torch.cat([critic["trunk"](h), action], dim=-1)
        return critic["q1"](x).squeeze(-1), critic["q2"](x).squeeze(-1)

    @staticmethod
    def policy_action(actor, h, std, clip, eps):
        mu = torch.tanh(actor.fc_mu(F.relu(actor.fc2(F.relu(actor.fc1(actor.trunk(h)))))))
        x = mu + torch.clamp(eps * std, -clip, clip)
        clamped = torch.clamp(x, -1.0 + 1e-6, 1.0 - 1e-6)
        return x - x.detach() + clamped.detach()  # DrQ-v2's TruncatedNormal: gradient straight through

    def update(self, obs, next_obs, batch, std, clip, eps_target, eps_actor, tau, actor_q="min"):
        h = self.encoder(obs)
        with torch.no_grad():
            next_h = self.encoder(next_obs)
            next_action = self.policy_action(self.actor, next_h, std, clip, eps_target)
            target_q1, target_q2 = self.q(self.critic_target, next_h, next_action)
            target = batch["rewards"] + batch["discounts"] * torch.min(target_q1, target_q2)
        q1, q2 = self.q(self.critic, h, batch["actions"])
        critic_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.encoder_opt.zero_grad()
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()
        self.encoder_opt.step()  # the encoder learns from the critic loss only
        h = h.detach()  # the actor sees detached features
        action = self.policy_action(self.actor, h, std, clip, eps_actor)
        q1, q2 = self.q(self.critic, h, action)
        actor_loss = -(torch.min(q1, q2) if actor_q == "min" else (q1 + q2) / 2).mean()  # DrQ-v2: min
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        with torch.no_grad():  # target <- tau * online + (1 - tau) * target
            for p, p_target in zip(self.critic.parameters(), self.critic_target.parameters()):
                p_target.copy_(tau * p + (1 - tau) * p_target)


@pytest.mark.parametrize("actor_q", ["min", "mean"])
def test_pixel_update_equals_a_plain_drqv2_update(monkeypatch, actor_q):
    """DrQ-v2's update (actor on the min of its twin Q) and ScaleAC's default (their mean)."""
    torch.manual_seed(0)
    args = pixel_args(num_critics=2, num_min_critics=2, actor_q=actor_q, batch_size=16, hidden_dim=32, feature_dim=8)
    resolved = px.resolve(args)
    ours = px.VisualScaleAC((9, 32, 32), 2, resolved, torch.device("cpu"))
    ours.std.fill_(0.6)
    with torch.no_grad():  # a target critic unlike the online one, so the update direction shows
        for p in ours.critic_target.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    plain = PlainDrQv2(ours, resolved.lr)
    rb = fill_pixel_buffer(px.FrameReplayBuffer(200, (3, 32, 32), 2, 3, 3, 0.99, "cpu"), act_dim=2, steps=80)
    g = torch.Generator().manual_seed(1)
    for _ in range(3):
        batch = rb.sample(16, g)
        assert (batch["discounts"] < 0.99 ** 2).any()  # n-step discounts (gamma^3) in the batch
        shifts = [torch.randint(0, 9, (16, 2), generator=g) for _ in range(2)]
        noises = [torch.randn(16, 2, generator=g) for _ in range(2)]
        queue_shifts, queue_noise = list(shifts), list(noises)
        monkeypatch.setattr(px.FrameReplayBuffer, "sample", lambda self, b, gen=None: batch)
        monkeypatch.setattr(px, "random_shift", lambda images, pad=4, shifts=None: px_random_shift(
            images, pad, queue_shifts.pop(0)))
        original_sample_action = px_sample_action
        monkeypatch.setattr(px, "sample_action", lambda mu, std, clip, noise=None: original_sample_action(
            mu, std, clip, queue_noise.pop(0)))
        px.make_update_step(ours, rb, args)(True)
        assert not queue_shifts and not queue_noise  # both shifts and both noises were used
        obs = px_random_shift(batch["obs"].float(), 4, shifts[0])
        next_obs = px_random_shift(batch["next_obs"].float(), 4, shifts[1])
        plain.update(obs, next_obs, batch, 0.6, args.std_clip, noises[0], noises[1], args.tau, actor_q)
        monkeypatch.undo()
    tol = dict(rtol=1e-4, atol=1e-5)
    for a, b in zip(ours.encoder.parameters(), plain.encoder.parameters()):
        torch.testing.assert_close(a, b, **tol)
    for a, b in zip(ours.actor.parameters(), plain.actor.parameters()):
        torch.testing.assert_close(a, b, **tol)
    for module, reference in [(ours.critic, plain.critic), (ours.critic_target, plain.critic_target)]:
        torch.testing.assert_close(module.trunk[0].weight, reference["trunk"][0].weight, **tol)
        for i, q in enumerate(["q1", "q2"]):
            torch.testing.assert_close(module.fc1.weight[i].T, reference[q][0].weight, **tol)
            torch.testing.assert_close(module.fc3.weight[i].T, reference[q][4].weight, **tol)


px_random_shift = px.random_shift
px_sample_action = px.sample_action


# ------------------------------------------------------------------------------------------
# The dormant metric, Eq. (5), against a hand computation
# ------------------------------------------------------------------------------------------
def test_dormant_scores_of_signed_activations_by_hand():
    rng = np.random.default_rng(0)
    # a tanh-like layer of width 3 with negative values and one nearly silent neuron, and a layer of width 5
    narrow = np.tanh(rng.standard_normal((7, 3)) * np.array([1.0, 0.001, 3.0]) - np.array([0.5, 0.0, 0.0]))
    wide = rng.standard_normal((7, 5)) * np.array([1.0, 2.0, 0.002, 0.5, 1.0])

    def by_hand(layer):
        mean_abs = [sum(abs(layer[b][j]) for b in range(len(layer))) / len(layer) for j in range(len(layer[0]))]
        layer_mean = sum(mean_abs) / len(mean_abs)
        return [m / layer_mean for m in mean_abs]

    tau = 0.01
    expected_scores = [by_hand(narrow.tolist()), by_hand(wide.tolist())]
    dormant = [sum(s <= tau for s in scores) for scores in expected_scores]
    assert dormant == [1, 1]
    for name, module in SCRIPTS.items():
        activations = [torch.tensor(narrow, dtype=torch.float32), torch.tensor(wide, dtype=torch.float32)]
        for activation, expected in zip(activations, expected_scores):
            torch.testing.assert_close(module.dormant_scores(activation), torch.tensor(expected, dtype=torch.float32),
                                       rtol=1e-5, atol=1e-7)
        total, per_layer = module.dormant_ratios(activations, tau)
        assert per_layer == pytest.approx([1 / 3, 1 / 5]), name
        assert total == pytest.approx(2 / 8), name  # pooled over the neurons of both layers, not averaged


# ------------------------------------------------------------------------------------------
# Termination versus truncation
# ------------------------------------------------------------------------------------------
def test_state_loop_terminations_and_truncations():
    out = trained(sa, state_args(sa, total_timesteps=400, learning_starts=399, max_episode_steps=25))
    rb, agent = out["buffer"], out["agent"]
    obs, next_obs = rb.obs[: rb.size].numpy(), rb.next_obs[: rb.size].numpy()
    terminations = rb.terminations[: rb.size].numpy()
    episode_end = np.array([not np.array_equal(next_obs[i], obs[i + 1]) for i in range(rb.size - 1)] + [True])
    assert terminations.sum() > 0 and (episode_end & (terminations == 0)).sum() > 0
    for i in range(rb.size):
        healthy = (next_obs[i][0] > 0.7) and (abs(next_obs[i][1]) < 0.2) and np.all(np.abs(next_obs[i][1:]) < 100.0)
        assert bool(terminations[i]) == (not healthy), i
    data = rb.gather(torch.arange(rb.size))
    target = agent.critic_target(data, torch.tensor([0, 1]))
    term = data["terminations"] == 1
    torch.testing.assert_close(target[term], data["rewards"][term])  # no bootstrap after a termination
    truncated = torch.as_tensor(episode_end) & ~term
    assert torch.all(target[truncated] != data["rewards"][truncated])  # a time-limit end bootstraps from s'


@pytest.mark.parametrize("module", [sac_rr, sa])
def test_state_dmc_wrapper_terminal_versus_time_limit(module):
    import dm_env

    env = module.DMCEnv("cartpole", "swingup", seed=0)
    obs = env._env.reset().observation
    assert env.time_step_to_gym(dm_env.TimeStep(dm_env.StepType.LAST, 2.0, 0.0, obs))[1:] == (2.0, True, False)
    assert env.time_step_to_gym(dm_env.TimeStep(dm_env.StepType.LAST, 2.0, 1.0, obs))[1:] == (2.0, False, True)
    assert env.time_step_to_gym(dm_env.TimeStep(dm_env.StepType.MID, 2.0, 1.0, obs))[1:] == (2.0, False, False)
    # the real time limit (discount 1) ends as a truncation, which the state loop stores as not terminated
    out = trained(module, state_args(module, env_id="cartpole-swingup", total_timesteps=60, learning_starts=59,
                                  max_episode_steps=20))
    rb = out["buffer"]
    assert rb.terminations[: rb.size].sum() == 0
    for end in (19, 39):  # s' of a time-limit end is the final state, not the next episode's first
        assert not torch.equal(rb.next_obs[end], rb.obs[end + 1])


class FakeDMC:
    """A dm_env-like task whose step k (1-based) returns reward k and ends as told."""

    def __init__(self, end_at: int, terminal: bool):
        import dm_env
        self.dm_env, self.end_at, self.terminal, self.k = dm_env, end_at, terminal, 0
        self.physics = type("P", (), {"render": lambda self, height, width, camera_id: np.zeros((height, width, 3),
                                                                                                   np.uint8)})()

    def step(self, action):
        self.k += 1
        last = self.k >= self.end_at
        step_type = self.dm_env.StepType.LAST if last else self.dm_env.StepType.MID
        discount = 0.0 if (last and self.terminal) else 1.0
        return self.dm_env.TimeStep(step_type, float(self.k), discount, {})


def test_pixel_env_termination_inside_an_action_repeat():
    env = px.PixelDMCEnv("cartpole", "swingup", seed=0, action_repeat=2, camera_id=0, size=8)
    env._env = FakeDMC(end_at=3, terminal=True)
    _, reward, terminated, truncated, _ = env.step(np.zeros(1))
    assert (reward, terminated, truncated) == (1.0 + 2.0, False, False)  # rewards summed over the repeat
    _, reward, terminated, truncated, _ = env.step(np.zeros(1))
    assert (reward, terminated, truncated) == (3.0, True, False)  # stopped at the termination, mid-repeat
    assert env._env.k == 3
    env._env = FakeDMC(end_at=4, terminal=False)
    env.step(np.zeros(1))
    assert env.step(np.zeros(1))[2:4] == (False, True)  # the time limit: a truncation


@pytest.mark.slow
def test_pixel_loop_terminations_and_truncations(monkeypatch, rendering):
    """Terminations forced at every 12th agent step of the train env, truncations by the 10-step limit:
    the stored flags make the n-step target stop at a termination and bootstrap at a truncation."""
    original_step = px.PixelDMCEnv.step

    def step(self, action):
        frame, reward, terminated, truncated, info = original_step(self, action)
        self.count = getattr(self, "count", 0) + 1
        if self.terminate_every and self.count % self.terminate_every == 0:
            return frame, reward, True, False, info
        return frame, reward, terminated, truncated, info

    monkeypatch.setattr(px.PixelDMCEnv, "step", step)
    monkeypatch.setattr(px.PixelDMCEnv, "terminate_every", 0, raising=False)
    original_make_env = px.make_env

    def make_env(args, seed):
        env = original_make_env(args, seed)
        env.terminate_every = 12 if seed == args.seed else 0
        return env

    monkeypatch.setattr(px, "make_env", make_env)
    out = trained(px, pixel_args(total_timesteps=30, learning_starts=29, max_episode_steps=10, n_step=3))
    rb = out["buffer"]
    ends = rb.episode_ends[: rb.size].nonzero().flatten().tolist()
    terms = rb.terminations[: rb.size].nonzero().flatten().tolist()
    assert terms and set(terms) <= set(ends)  # every termination ends an episode
    slots = torch.arange(rb.size)[rb.valid[: rb.size]]
    _, discount, _ = rb.nstep(slots)
    for slot, d in zip(slots.tolist(), discount.tolist()):
        k = 0
        while k < 3:  # the n-step window stops at an episode's end or at the newest frame
            s = (slot + k) % rb.capacity
            k += 1
            if rb.episode_ends[s] or not rb.valid[(s + 1) % rb.capacity]:
                break
        if rb.terminations[(slot + k - 1) % rb.capacity]:
            assert d == 0.0, slot  # no bootstrap past a termination
        else:
            assert d == pytest.approx(0.99 ** k), slot  # truncation or mid-episode: gamma^k
    assert any(rb.episode_ends[s] and not rb.terminations[s] for s in range(rb.size))  # truncations seen too


def recorded_dormant(module, cls, monkeypatch) -> list:
    """Every agent.dormant call of a run: (the agent's parameters then, the sample, the result)."""
    calls, real = [], cls.dormant

    def record(self, data, tau):
        out = real(self, data, tau)
        params = {name: [p.detach().clone() for p in m.parameters()] for name, m in
                  [("actor", self.actor), ("qf", self.qf)]}
        calls.append((params, {k: v.clone() for k, v in data.items()}, out))
        return out

    monkeypatch.setattr(cls, "dormant", record)
    return calls


def load_params(agent, params: dict) -> None:
    with torch.no_grad():
        for name, tensors in params.items():
            for p, t in zip(getattr(agent, name).parameters(), tensors):
                p.copy_(t)


def test_sac_after_reset_dormant_is_a_fresh_agents_on_the_same_sample(monkeypatch):
    """dormant/*_after_reset, logged at an SR-SAC reset, equals the ratios of an agent holding the
    initial parameters on the same replay sample (and the *_before_reset ones those of the agent
    before the reset)."""
    calls = recorded_dormant(sac_rr, sac_rr.SAC, monkeypatch)
    out = trained(sac_rr, state_args(sac_rr, total_timesteps=160, learning_starts=100, replay_ratio=2, reset_interval=50,
                                  reset_check_interval=30, dormant_interval=1000))
    assert out["reset_steps"] == [150] and len(calls) == 2  # the pair at the reset, nothing else measured
    (before_params, data, before), (after_params, data_after, after) = calls
    assert all(torch.equal(data[k], data_after[k]) for k in data)  # one sample for both
    fresh = sac_rr.SAC(11, 3, -np.ones(3), np.ones(3), out["agent"].args, torch.device("cpu"))
    load_params(fresh, {name: out["agent"].initial_params[name] for name in ("actor", "qf")})
    monkeypatch.undo()
    assert after == fresh.dormant(data, 0.01)
    load_params(fresh, before_params)
    assert before == fresh.dormant(data, 0.01) and before != after


def test_state_after_shrink_perturb_dormant_is_that_of_the_lerped_parameters(monkeypatch):
    """dormant/*_after_shrink_perturb equals the ratios of the parameters alpha theta + (1 - alpha)
    theta_0, computed here from the parameters recorded just before the event, on the same sample."""
    calls = recorded_dormant(sa, sa.ScaleAC, monkeypatch)
    out = trained(sa, state_args(sa, total_timesteps=130, learning_starts=100, replay_ratio=2, num_critics=3,
                              shrink_perturb_interval=120, shrink_perturb_alpha=0.8,
                              shrink_perturb_networks="critic+actor", dormant_interval=1000))
    assert out["shrink_perturb_steps"] == [120] and len(calls) == 2
    (before_params, data, before), (measured_params, _, after) = calls
    monkeypatch.undo()
    agent = out["agent"]
    # alpha = 0.8, not 0.5: an interpolation the wrong way round (0.2 theta + 0.8 theta_0) must differ
    lerped = {name: [0.8 * p + 0.2 * p0 for p, p0 in zip(before_params[name], agent.initial_params[name])]
              for name in ("actor", "qf")}
    for name in lerped:  # what was measured: the lerped parameters (the ratios alone are too coarse to tell)
        for got, want in zip(measured_params[name], lerped[name]):
            torch.testing.assert_close(got, want)
    load_params(agent, lerped)
    assert after == agent.dormant(data, 0.01) and before != after


@pytest.mark.parametrize("method, env_id, replay_ratio", [
    ("scaleac", "humanoid-run", 256), ("scaleac-no-sp", "humanoid-walk", 256), ("scaleac", "dog-run", 64),
    ("redq", "humanoid-run", 20), ("scaleac", "Humanoid-v5", 64)])
def test_scaleacs_replay_ratio_is_section_4_3s_for_the_task(method, env_id, replay_ratio, tmp_path, monkeypatch):
    """Section 4.3: ScaleAC at 256 on the DMC humanoid series, 64 on the dog series (and MuJoCo); REDQ keeps 20;
    the command line shows it as the default and config.json records it; a typed ratio wins."""
    monkeypatch.chdir(tmp_path)
    assert sa.resolve(sa.Args(method=method, env_id=env_id)).replay_ratio == replay_ratio
    assert sa.parse_args(["--method", method, "--env-id", env_id]).replay_ratio == replay_ratio
    assert sa.parse_args(["--method", method, "--env-id", env_id, "--replay-ratio", "8"]).replay_ratio == 8
    with sa.Run(sa.Args(method=method, env_id=env_id, progress_bar=False), str(tmp_path / "run")) as run:
        run.stop = signal.SIGINT  # leave without the final checkpoint
    import json

    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert {**config["flags"], **config["resolved"]}["replay_ratio"] == replay_ratio
