"""The optimised updates compute what the plain reference of benchmark/update_speed.py computes."""
import importlib.util
import os
from dataclasses import replace

import numpy as np
import pytest
import torch

import sac_rr
import scaleac_state as sa

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
spec = importlib.util.spec_from_file_location("update_speed", os.path.join(ROOT, "benchmark", "update_speed.py"))
update_speed = importlib.util.module_from_spec(spec)
spec.loader.exec_module(update_speed)


def copy_into_plain(agent, plain):
    plain.actor.load_state_dict({k: v for k, v in agent.actor.state_dict().items() if not k.startswith("action_")})
    with torch.no_grad():
        for stacked_module, modules in [(agent.qf, plain.qs), (agent.qf_target, plain.q_targets)]:
            for i, mlp in enumerate(modules):
                for linear, stacked in zip([mlp[0], mlp[2], mlp[4]],
                                           [stacked_module.fc1, stacked_module.fc2, stacked_module.fc3]):
                    linear.weight.copy_(stacked.weight[i].T)
                    linear.bias.copy_(stacked.bias[i, 0])
    plain.log_alpha.data.copy_(agent.log_alpha.data)


def assert_same(agent, plain, rtol=1e-4, atol=1e-5):
    for i, mlp in enumerate(plain.qs):
        for linear, stacked in zip([mlp[0], mlp[2], mlp[4]], [agent.qf.fc1, agent.qf.fc2, agent.qf.fc3]):
            torch.testing.assert_close(stacked.weight[i].T, linear.weight, rtol=rtol, atol=atol)
            torch.testing.assert_close(stacked.bias[i, 0], linear.bias, rtol=rtol, atol=atol)
    for i, mlp in enumerate(plain.q_targets):
        torch.testing.assert_close(agent.qf_target.fc2.weight[i].T, mlp[2].weight, rtol=rtol, atol=atol)
    for name, p in plain.actor.named_parameters():
        torch.testing.assert_close(dict(agent.actor.named_parameters())[name], p, rtol=rtol, atol=atol)
    torch.testing.assert_close(agent.log_alpha, plain.log_alpha, rtol=rtol, atol=atol)


def batch(g, obs_dim, act_dim, batch_size=64):
    return {"obs": torch.randn(batch_size, obs_dim, generator=g), "actions": torch.rand(batch_size, act_dim, generator=g) * 2 - 1,
            "rewards": torch.randn(batch_size, generator=g), "next_obs": torch.randn(batch_size, obs_dim, generator=g),
            "terminations": (torch.rand(batch_size, generator=g) < 0.2).float()}


@pytest.mark.parametrize("policy_update_interval", [1, 3])
def test_scaleac_update_equals_plain_redq(policy_update_interval):
    torch.manual_seed(0)
    obs_dim, act_dim, n = 6, 2, 5
    args = replace(sa.resolve(sa.Args(num_critics=n, num_min_critics=2, hidden_dim=32)), target_entropy=-2.0)
    agent = sa.ScaleAC(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), args, torch.device("cpu"))
    plain = update_speed.PlainREDQ(obs_dim, act_dim, num_critics=n, num_min=2, hidden=32, target_entropy=-2.0)
    copy_into_plain(agent, plain)
    g = torch.Generator().manual_seed(1)
    for step in range(1, 9):
        data = batch(g, obs_dim, act_dim)
        members = torch.randperm(n, generator=g)[:2]
        target_noise, policy_noise = torch.randn(64, act_dim, generator=g), torch.randn(64, act_dim, generator=g)
        update_policy = step % policy_update_interval == 0
        agent.update_critic(data, members, target_noise)
        agent.update_target()
        if update_policy:
            agent.update_actor(data, policy_noise)
        plain.update(data, update_policy, members.tolist(), target_noise, policy_noise)
        assert_same(agent, plain)


@pytest.mark.parametrize("actor_q", ["mean", "min"])
def test_sac_update_equals_plain_sac(actor_q):
    """mean: REDQ's Naive SAC (REDQ with N = M = 2, its policy loss on the critics' average), the
    MuJoCo default; min: SR-SAC's and CleanRL's SAC, the DMC default."""
    torch.manual_seed(0)
    obs_dim, act_dim = 5, 3
    args = replace(sac_rr.resolve(sac_rr.Args(hidden_dim=32, actor_q=actor_q)), target_entropy=-3.0)
    agent = sac_rr.SAC(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), args, torch.device("cpu"))
    plain = update_speed.PlainREDQ(obs_dim, act_dim, num_critics=2, num_min=2, hidden=32, target_entropy=-3.0,
                                   min_policy=actor_q == "min")
    copy_into_plain(agent, plain)
    g = torch.Generator().manual_seed(1)
    for _ in range(8):
        data = batch(g, obs_dim, act_dim)
        target_noise, policy_noise = torch.randn(64, act_dim, generator=g), torch.randn(64, act_dim, generator=g)
        agent.update_critic(data, target_noise)
        agent.update_target()
        agent.update_actor(data, policy_noise)
        plain.update(data, True, [0, 1], target_noise, policy_noise)
        assert_same(agent, plain)


@pytest.mark.slow
def test_the_benchmarks_run_throughput_row_runs():
    """benchmark/update_speed.py's whole-run row drives sac_rr.train as a user would (it broke once
    when a run without updates became bad input)."""
    raw, loop, whole, updates = update_speed.run_throughput(threads=1, learning=40)
    assert min(raw, loop, whole) > 0 and updates == 40  # the whole run made its 40 updates (replay ratio 1)
