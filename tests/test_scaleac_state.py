import dataclasses
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn as nn

import sac_rr
import scaleac_state as sa
from conftest import assert_console_lines, read_scalars, resolved_args, trained


def tiny_args(**overrides):
    values = dict(env_id="Hopper-v5", total_timesteps=300, learning_starts=200, batch_size=32, hidden_dim=32,
                  replay_ratio=4, eval_interval=0, dormant_interval=0, progress_bar=False, log_interval=50)
    values.update(overrides)
    return sa.Args(**values)


def make_agent(args=None, obs_dim=5, act_dim=2):
    args = args or tiny_args()
    args = dataclasses.replace(resolved_args(sa, args, act_dim), target_entropy=-float(act_dim))
    return sa.ScaleAC(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), args, torch.device("cpu"))


def random_batch(batch_size=32, obs_dim=5, act_dim=2):
    return {"obs": torch.randn(batch_size, obs_dim), "actions": torch.rand(batch_size, act_dim) * 2 - 1,
            "rewards": torch.randn(batch_size), "next_obs": torch.randn(batch_size, obs_dim),
            "terminations": (torch.rand(batch_size) < 0.2).float()}


def filled_buffer(n=400, obs_dim=5, act_dim=2):
    rb = sa.ReplayBuffer(n, obs_dim, act_dim, "cpu")
    for _ in range(n):
        rb.add(np.random.randn(obs_dim), np.random.uniform(-1, 1, act_dim), np.random.randn(), np.random.randn(obs_dim),
               False)
    return rb


def snapshot(module):
    return [p.detach().clone() for p in module.parameters()]


def train_a_little(agent, steps=5):
    for _ in range(steps):
        data = random_batch()
        agent.update_critic(data)
        agent.update_target()
        agent.update_actor(data)


# ------------------------------------------------------------------------------------------
# Shrink & Perturb, Eq. (6)-(7)
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("alpha", [1.0, 0.0, 0.8])
def test_shrink_perturb_matches_eq_6_7(alpha):
    torch.manual_seed(0)
    agent = make_agent(tiny_args(shrink_perturb_alpha=alpha, shrink_perturb_networks="critic+actor"))
    train_a_little(agent)
    before = {"actor": snapshot(agent.actor), "qf": snapshot(agent.qf), "qf_target": snapshot(agent.qf_target)}
    agent.shrink_perturb()
    for name, module, initial in [("actor", agent.actor, agent.initial_params["actor"]),
                                  ("qf", agent.qf, agent.initial_params["qf"]),
                                  ("qf_target", agent.qf_target, agent.initial_params["qf"])]:
        for p, p_before, p0 in zip(module.parameters(), before[name], initial):
            if alpha == 1.0:
                assert torch.equal(p, p_before), name
            elif alpha == 0.0:
                assert torch.equal(p, p0), name
            else:
                torch.testing.assert_close(p, alpha * p_before + (1 - alpha) * p0, rtol=1e-6, atol=1e-7)
                assert not torch.equal(p, p_before)


def test_shrink_perturb_moves_only_the_chosen_networks():
    torch.manual_seed(0)
    agent = make_agent(tiny_args(shrink_perturb_targets="keep", shrink_perturb_networks="critic"))
    train_a_little(agent)
    actor_before, qf_before, target_before = snapshot(agent.actor), snapshot(agent.qf), snapshot(agent.qf_target)
    adam_before = [v.clone() for s in agent.q_optimizer.state.values() for v in s.values()]
    agent.shrink_perturb()
    assert all(torch.equal(a, b) for a, b in zip(agent.actor.parameters(), actor_before))
    assert all(torch.equal(a, b) for a, b in zip(agent.qf_target.parameters(), target_before))
    assert not any(torch.equal(a, b) for a, b in zip(agent.qf.parameters(), qf_before))
    assert all(torch.equal(a, b) for a, b in zip([v for s in agent.q_optimizer.state.values() for v in s.values()],
                                                  adam_before)), "Adam moments kept by default"
    agent.args = dataclasses.replace(agent.args, shrink_perturb_networks="actor")
    agent.shrink_perturb()
    assert not any(torch.equal(a, b) for a, b in zip(agent.actor.parameters(), actor_before))

    agent = make_agent(tiny_args(shrink_perturb_optimizer="reset", shrink_perturb_networks="critic"))
    train_a_little(agent)
    agent.shrink_perturb()
    assert all(torch.count_nonzero(v) == 0 for s in agent.q_optimizer.state.values() for v in s.values())
    assert any(torch.count_nonzero(v) > 0 for s in agent.actor_optimizer.state.values() for v in s.values())


def test_initial_parameters_are_the_ones_built_not_a_fresh_draw():
    torch.manual_seed(0)
    agent = make_agent()
    phi_0 = snapshot(agent.qf)
    train_a_little(agent, steps=3)
    for p0, stored in zip(phi_0, agent.initial_params["qf"]):
        assert torch.equal(p0, stored)


def test_shrink_perturb_fires_at_multiples_of_the_interval():
    out = trained(sa, tiny_args(total_timesteps=250, learning_starts=230, shrink_perturb_interval=60, replay_ratio=1))
    assert out["shrink_perturb_steps"] == [60, 120, 180, 240]
    out = trained(sa, tiny_args(total_timesteps=50, learning_starts=49, shrink_perturb=False, shrink_perturb_interval=10))
    assert out["shrink_perturb_steps"] == []


def test_suite_defaults_follow_appendix_c():
    resolved = ("learning_starts", "policy_update_interval", "shrink_perturb_networks", "network_style")
    mujoco = sa.resolve(tiny_args(env_id="Hopper-v5"))
    assert [getattr(mujoco, name) for name in resolved] == [200, 20, "critic", "redq"]
    assert sa.resolve(tiny_args(env_id="Hopper-v5"), act_dim=3).target_entropy == -1.0
    dmc = sa.resolve(tiny_args(env_id="dog-run"))
    assert [getattr(dmc, name) for name in resolved] == [200, 1, "critic+actor", "sr-sac"]
    assert sa.resolve(tiny_args(env_id="dog-run"), act_dim=38).target_entropy == -19.0
    override = tiny_args(env_id="dog-run", policy_update_interval=5, shrink_perturb_networks="critic", target_entropy=-2.5)
    assert (sa.resolve(override).policy_update_interval, sa.resolve(override).shrink_perturb_networks,
            sa.resolve(override, act_dim=38).target_entropy) == (5, "critic", -2.5)


# ------------------------------------------------------------------------------------------
# Random amplitude scaling, Eq. (8)
# ------------------------------------------------------------------------------------------
def test_random_amplitude_scaling():
    torch.manual_seed(0)
    data = random_batch(batch_size=512)
    data["obs"] = data["obs"].abs() + 0.1  # nonzero, so z can be read back
    data["next_obs"] = data["next_obs"].abs() + 0.1
    out = sa.random_amplitude_scaling(data, 0.8, 1.2)
    z = out["obs"] / data["obs"]
    z_next = out["next_obs"] / data["next_obs"]
    torch.testing.assert_close(z, z[:, :1].expand_as(z))  # one z per row, for every coordinate
    torch.testing.assert_close(z_next, z)  # the same z on s and s'
    assert z.min() >= 0.8 - 1e-6 and z.max() <= 1.2 + 1e-6
    assert z[:, 0].unique().numel() > 500  # z varies across rows
    assert z[:, 0].std() > 0.1
    for key in ["actions", "rewards", "terminations"]:
        assert torch.equal(out[key], data[key])


# ------------------------------------------------------------------------------------------
# The stacked ensemble and the REDQ target
# ------------------------------------------------------------------------------------------
def test_stacked_ensemble_equals_separate_mlps():
    torch.manual_seed(0)
    num_critics, obs_dim, act_dim, hidden = 5, 7, 3, 16
    ensemble = sa.EnsembleCritic(num_critics, obs_dim, act_dim, hidden)
    separate = []
    for i in range(num_critics):
        mlp = nn.Sequential(nn.Linear(obs_dim + act_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                            nn.Linear(hidden, 1))
        with torch.no_grad():
            for linear, stacked in zip([mlp[0], mlp[2], mlp[4]], [ensemble.fc1, ensemble.fc2, ensemble.fc3]):
                linear.weight.copy_(stacked.weight[i].T)
                linear.bias.copy_(stacked.bias[i, 0])
        separate.append(mlp)
    obs, act = torch.randn(64, obs_dim), torch.randn(64, act_dim)
    target = torch.randn(64)
    q_stacked = ensemble(obs, act)
    ((q_stacked - target).pow(2).mean(dim=1).sum()).backward()
    for i, mlp in enumerate(separate):
        q_i = mlp(torch.cat([obs, act], -1)).squeeze(-1)
        torch.testing.assert_close(q_stacked[i], q_i, rtol=1e-5, atol=1e-6)
        (q_i - target).pow(2).mean().backward()
        for linear, stacked in zip([mlp[0], mlp[2], mlp[4]], [ensemble.fc1, ensemble.fc2, ensemble.fc3]):
            torch.testing.assert_close(stacked.weight.grad[i], linear.weight.grad.T, rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(stacked.bias.grad[i, 0], linear.bias.grad, rtol=1e-5, atol=1e-6)
    # a subset of members computes what those members compute
    members = torch.tensor([3, 1])
    torch.testing.assert_close(ensemble(obs, act, members), q_stacked.detach()[members])


def test_target_indices_are_distinct_and_the_target_uses_them():
    torch.manual_seed(0)
    seen = set()
    for _ in range(200):
        idx = sa.sample_target_indices(10, 2, "cpu")
        assert idx.numel() == 2 and idx.unique().numel() == 2 and idx.min() >= 0 and idx.max() < 10
        seen.add(tuple(sorted(idx.tolist())))
    assert len(seen) > 30  # the draws vary
    assert sorted(sa.sample_target_indices(10, 10, "cpu").tolist()) == list(range(10))
    agent = make_agent(tiny_args(num_critics=6, num_min_critics=2))
    with torch.no_grad():  # make the targets differ from each other
        for p in agent.qf_target.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    data = random_batch()
    members = torch.tensor([4, 1])
    noise = torch.randn(32, 2)
    y = agent.critic_target(data, members, noise)
    next_action, next_log_prob = agent.actor.sample(data["next_obs"], noise)
    all_q = agent.qf_target(data["next_obs"], next_action).detach()
    expected = data["rewards"] + 0.99 * (1 - data["terminations"]) * (
        torch.minimum(all_q[4], all_q[1]) - agent.alpha * next_log_prob.detach())
    torch.testing.assert_close(y, expected)


# ------------------------------------------------------------------------------------------
# Update counts (Lines 5 and 14)
# ------------------------------------------------------------------------------------------
def test_update_counts_per_env_step(monkeypatch):
    calls = []
    for name in ["update_critic", "update_actor"]:
        original = getattr(sa.ScaleAC, name)

        def counted(self, *a, _name=name, _original=original, **k):
            calls.append(_name)
            return _original(self, *a, **k)

        monkeypatch.setattr(sa.ScaleAC, name, counted)
    # one learning step of the training loop at N_RR = 64, T_theta = 20 (MuJoCo's)
    out = trained(sa, tiny_args(total_timesteps=201, learning_starts=200, replay_ratio=64, batch_size=8, hidden_dim=8))
    assert (out["critic_updates"], out["actor_updates"]) == (64, 4)
    assert calls.count("update_critic") == 64 and calls.count("update_actor") == 4
    # the actor follows critic updates 20, 40, 60 and 64
    actor_positions = [calls[:i].count("update_critic") for i, c in enumerate(calls) if c == "update_actor"]
    assert actor_positions == [20, 40, 60, 64]
    out = trained(sa, tiny_args(total_timesteps=201, learning_starts=200, replay_ratio=3, policy_update_interval=1))
    assert (out["critic_updates"], out["actor_updates"]) == (3, 3)


def test_update_counts_in_a_run():
    out = trained(sa, tiny_args(total_timesteps=210, learning_starts=200, replay_ratio=6, policy_update_interval=4))
    assert out["critic_updates"] == 60 and out["actor_updates"] == 20  # 4 and 6 each step


# ------------------------------------------------------------------------------------------
# The dormant metric is the same in both scripts
# ------------------------------------------------------------------------------------------
def hand_dormant(layers: list, tau: float):
    """Eq. (5) from scratch in float64 NumPy: a neuron's mean |activation| over the batch, divided by
    its layer's mean; pooled fraction <= tau over all layers, and each layer's."""
    flags = []
    for a in layers:  # [..., B, H]
        score = np.abs(a).mean(axis=-2)
        flags.append(score / (score.mean(axis=-1, keepdims=True) + 1e-9) <= tau)
    return sum(int(f.sum()) for f in flags) / sum(f.size for f in flags), [float(f.mean()) for f in flags]


def hand_critic_activations(qf, obs, actions):
    x = np.concatenate([obs, actions], axis=-1)
    w1, b1, w2, b2 = (t.detach().double().numpy() for t in (qf.fc1.weight, qf.fc1.bias, qf.fc2.weight, qf.fc2.bias))
    h1 = np.maximum(np.einsum("bi,nio->nbo", x, w1) + b1, 0.0)
    return [h1, np.maximum(np.einsum("nbi,nio->nbo", h1, w2) + b2, 0.0)]


def hand_actor_activations(actor, obs):
    h1 = np.maximum(obs @ actor.fc1.weight.detach().double().numpy().T + actor.fc1.bias.detach().double().numpy(), 0)
    return [h1, np.maximum(h1 @ actor.fc2.weight.detach().double().numpy().T + actor.fc2.bias.detach().double().numpy(),
                           0)]


@pytest.mark.parametrize("module", [sa, sac_rr])
def test_logged_dormant_ratios_are_those_of_the_online_critics_and_the_actor_on_obs(module):
    """agent.dormant(sample) against Eq. (5) computed from scratch on the online critics' and the
    actor's hidden activations at (obs, actions): per network and per layer. Neurons are silenced
    differently in the online critics, the target critics and the actor, and obs != next_obs, so
    measuring the targets, scoring next_obs or swapping actor and critic would give other values."""
    torch.manual_seed(0)
    if module is sa:
        agent = module.ScaleAC(6, 2, -np.ones(2), np.ones(2), resolved_args(sa, tiny_args(num_critics=3), 2),
                               torch.device("cpu"))
    else:
        agent = module.SAC(6, 2, -np.ones(2), np.ones(2), resolved_args(sac_rr, sac_rr.Args(hidden_dim=32), 2),
                           torch.device("cpu"))
    with torch.no_grad():
        agent.qf.fc1.bias[:, :, :8] = -50.0  # online critics: 8 of 32 first-layer neurons silent
        agent.qf_target.fc2.bias[:, :, :16] = -50.0  # target critics: half the second layer
        agent.actor.fc2.bias[:4] = -50.0  # actor: 4 second-layer neurons
    g = torch.Generator().manual_seed(1)
    data = {"obs": torch.randn(256, 6, generator=g), "actions": torch.rand(256, 2, generator=g) * 2 - 1,
            "next_obs": 5.0 + torch.randn(256, 6, generator=g)}
    tau = 0.1
    out = agent.dormant(data, tau)
    obs, actions = data["obs"].double().numpy(), data["actions"].double().numpy()
    critic, critic_layers = hand_dormant(hand_critic_activations(agent.qf, obs, actions), tau)
    actor, actor_layers = hand_dormant(hand_actor_activations(agent.actor, obs), tau)
    assert out["dormant/critic"] == critic and out["dormant/actor"] == actor
    assert [out["dormant/critic_layer1"], out["dormant/critic_layer2"]] == critic_layers
    assert [out["dormant/actor_layer1"], out["dormant/actor_layer2"]] == actor_layers
    # the bugs named above would be seen: each wrong input gives other values
    assert hand_dormant(hand_critic_activations(agent.qf_target, obs, actions), tau)[1] != critic_layers
    assert hand_dormant(hand_critic_activations(agent.qf, data["next_obs"].double().numpy(), actions), tau) != (
        critic, critic_layers)
    assert actor != critic


# ------------------------------------------------------------------------------------------
# Bad input
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("overrides, flag", [
    (dict(num_min_critics=11), "--num-min-critics"),
    (dict(num_critics=0, num_min_critics=0), "--num-critics"),
    (dict(replay_ratio=0), "--replay-ratio"),
    (dict(shrink_perturb_alpha=1.5), "--shrink-perturb-alpha"),
    (dict(shrink_perturb_alpha=-0.1), "--shrink-perturb-alpha"),
    (dict(ras_low=1.3, ras_high=1.2), "--ras-low"),
    (dict(ras_low=-0.1), "--ras-low"),
    (dict(shrink_perturb_interval=0), "--shrink-perturb-interval"),
    (dict(policy_update_interval=0), "--policy-update-interval"),
    (dict(env_id="dog-runn"), "--env-id"),
])
def test_bad_input_names_the_flag(overrides, flag):
    with pytest.raises(ValueError, match=flag):
        sa.validate_args(tiny_args(**overrides))


def test_bad_input_cli(tmp_path, script_path):
    result = subprocess.run([sys.executable, script_path("scaleac_state.py"), "--num-min-critics", "12"],
                            cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "--num-min-critics" in lines[0] and "10" in lines[0]
    assert not (tmp_path / "runs").exists()


# ------------------------------------------------------------------------------------------
# End to end
# ------------------------------------------------------------------------------------------
SMOKE_TAGS = ["charts/episodic_return", "charts/SPS", "charts/gradient_updates", "charts/actor_updates",
              "losses/qf_loss", "losses/q_ensemble_std", "losses/actor_loss", "losses/alpha",
              "eval/episodic_return", "dormant/critic", "dormant/actor", "dormant/critic_layer2"]


@pytest.mark.slow
def test_smoke_cli_hopper(tmp_path, script_path):
    cmd = [sys.executable, script_path("scaleac_state.py"), "--env-id", "Hopper-v5", "--total-timesteps", "340",
           "--learning-starts", "300", "--batch-size", "64", "--replay-ratio", "8", "--shrink-perturb-interval", "320",
           "--eval-interval", "340", "--eval-episodes", "1", "--dormant-interval", "330", "--log-interval", "20",
           "--num-threads", "1"]
    result = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    (run_dir,) = (tmp_path / "runs").iterdir()
    scalars = read_scalars(str(run_dir))
    assert_console_lines(result.stdout, run_dir, 340)
    for tag in SMOKE_TAGS + ["charts/shrink_perturb_events"]:
        assert tag in scalars, tag
    assert scalars["charts/gradient_updates"][-1] == (340, 320.0)
    assert scalars["charts/actor_updates"][-1] == (340, 40.0)  # T_theta = 20 on MuJoCo: 8 < 20, the last one only
    assert scalars["charts/shrink_perturb_events"] == [(320, 1.0)]


@pytest.mark.slow
def test_smoke_dmc_and_hyperparameters_logged(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = trained(sa, tiny_args(env_id="cartpole-swingup", total_timesteps=260, learning_starts=240, replay_ratio=3,
                             shrink_perturb_interval=250, eval_interval=260, eval_episodes=1, dormant_interval=250,
                             max_episode_steps=100, log_interval=10))
    assert out["resolved"]["policy_update_interval"] == 1
    assert out["actor_updates"] == 60 and out["shrink_perturb_steps"] == [250]
    scalars = read_scalars(out["run_dir"])
    for tag in SMOKE_TAGS:
        assert tag in scalars, tag
    accumulator = EventAccumulator(out["run_dir"], size_guidance={"tensors": 0})
    accumulator.Reload()
    text = accumulator.Tensors("hyperparameters/text_summary")[0].tensor_proto.string_val[0].decode()
    assert "|resolved_shrink_perturb_networks|critic+actor|" in text
    assert "|resolved_policy_update_interval|1|" in text


@pytest.mark.slow
def test_smoke_redq_preset():
    out = trained(sa, tiny_args(total_timesteps=215, learning_starts=200, replay_ratio=20, shrink_perturb=False,
                             amplitude_scaling=False, shrink_perturb_interval=5, eval_interval=215, eval_episodes=1,
                             dormant_interval=210))
    assert out["critic_updates"] == 300 and out["actor_updates"] == 15  # REDQ's policy delay of 20
    assert out["shrink_perturb_steps"] == []
    assert "eval/episodic_return" in read_scalars(out["run_dir"])


@pytest.mark.slow
def test_scaleac_learns_inverted_pendulum():
    """ScaleAC (S&P, RAS and the REDQ ensemble all on) balances the pendulum for the whole episode
    (1000) by 5000 env steps; random play scores about 25. A check that learning works, with margin:
    `python benchmark/learning_margin.py scaleac_state` over seeds 1-5 (AVX2 CPU, 1 and 2 torch threads
    alike) evaluated every 1000 steps: 15-143 up to 3000, 941-1000 at 4000 (the length this test had),
    1000 for every seed at 5000. T_theta = 1 instead of MuJoCo's 20, so that the actor gets enough
    updates within a CI-sized budget; N = 5 critics of width 64, not 10 of 256."""
    args = sa.Args(env_id="InvertedPendulum-v5", seed=1, total_timesteps=5000, learning_starts=1000, replay_ratio=8,
                   num_critics=5, hidden_dim=64, policy_update_interval=1, eval_interval=5000, eval_episodes=5,
                   dormant_interval=0, progress_bar=False)
    out = trained(sa, args)
    assert out["shrink_perturb_steps"] == [2000, 4000]  # the last one followed by 1000 learning steps
    assert out["last_eval"] >= 500.0
