"""--compile computes what the eager update computes, for all three scripts (CPU; inductor needs a C compiler)."""
from dataclasses import replace

import numpy as np
import pytest
import torch

import sac_rr
import scaleac_state as sa
from conftest import fill_pixel_buffer, fill_state_buffer


@pytest.fixture
def inductor_uses_torch_random():
    """Inductor would otherwise draw its own random numbers; with this it uses torch's, as eager does."""
    with torch._inductor.config.patch(fallback_random=True):
        yield


def optimizer_tensors(optimizers) -> list:
    return [v for opt in optimizers for state in opt.state.values() for v in state.values() if torch.is_tensor(v)]


def assert_state_agents_close(eager, compiled) -> None:
    """Every network (actor too), the temperature, and every Adam moment and step count. Adam
    divides by sqrt(v): fp32 rounding differences of ~1e-7 can move a weight by up to lr."""
    for name in ["qf", "actor", "qf_target"]:
        for p, q in zip(getattr(eager, name).parameters(), getattr(compiled, name).parameters()):
            torch.testing.assert_close(q, p, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(compiled.log_alpha, eager.log_alpha, rtol=1e-5, atol=1e-6)
    opts = [[agent.q_optimizer, agent.actor_optimizer, agent.alpha_optimizer] for agent in (eager, compiled)]
    moments_e, moments_c = optimizer_tensors(opts[0]), optimizer_tensors(opts[1])
    assert len(moments_e) == len(moments_c) > 0
    for m, n in zip(moments_e, moments_c):
        torch.testing.assert_close(n, m, rtol=1e-3, atol=1e-6)


def build_scaleac(compile_flag):
    torch.manual_seed(0)
    args = sa.resolve(sa.Args(num_critics=4, hidden_dim=32, batch_size=32, replay_ratio=3,
                                     policy_update_interval=2, compile=compile_flag))
    args = replace(args, target_entropy=-2.0)
    agent = sa.ScaleAC(5, 2, -np.ones(2), np.ones(2), args, torch.device("cpu"))
    rb = fill_state_buffer(sa.ReplayBuffer(200, 5, 2, "cpu"), 200, 5, 2)
    return agent, rb, args


@pytest.mark.slow
def test_compiled_scaleac_update_matches_eager(inductor_uses_torch_random):
    eager, rb_e, args_e = build_scaleac(False)
    compiled, rb_c, args_c = build_scaleac(True)
    for p, q in zip(eager.qf.parameters(), compiled.qf.parameters()):
        assert torch.equal(p, q)
    def env_steps(agent, rb, args):  # 4 env steps of the training loop's Lines 5 and 14
        update = sa.make_update_step(agent, rb, args)
        for _ in range(4):
            for n in range(1, args.replay_ratio + 1):
                stats = update(n % args.policy_update_interval == 0 or n == args.replay_ratio)
        return stats

    torch.manual_seed(1)
    stats_e = env_steps(eager, rb_e, args_e)
    torch.manual_seed(1)
    stats_c = env_steps(compiled, rb_c, args_c)
    # qf_loss is the critics' mean MSE: their sum within the same tolerances as before
    torch.testing.assert_close(stats_c["losses/qf_loss"], stats_e["losses/qf_loss"], rtol=1e-4,
                               atol=1e-5 / args_e.num_critics)
    torch.testing.assert_close(stats_c["losses/actor_loss"], stats_e["losses/actor_loss"], rtol=1e-4, atol=1e-5)
    assert_state_agents_close(eager, compiled)


@pytest.mark.slow
def test_compiled_sac_update_matches_eager(inductor_uses_torch_random):
    agents = []
    for compile_flag in (False, True):
        torch.manual_seed(0)
        args = sac_rr.resolve(sac_rr.Args(hidden_dim=32, batch_size=32, compile=compile_flag))
        args = replace(args, target_entropy=-2.0)
        agent = sac_rr.SAC(5, 2, -np.ones(2), np.ones(2), args, torch.device("cpu"))
        rb = fill_state_buffer(sac_rr.ReplayBuffer(200, 5, 2, "cpu"), 200, 5, 2)
        torch.manual_seed(1)
        update = sac_rr.make_update_step(agent, rb, args)
        for _ in range(6):
            stats = update(True)
        agents.append((agent, stats))
    (eager, stats_e), (compiled, stats_c) = agents

    def qf_losses(stats):  # each critic's MSE
        return torch.stack([stats["losses/qf1_loss"], stats["losses/qf2_loss"]])

    torch.testing.assert_close(qf_losses(stats_c), qf_losses(stats_e), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(stats_c["losses/actor_loss"], stats_e["losses/actor_loss"], rtol=1e-4, atol=1e-5)
    assert_state_agents_close(eager, compiled)


@pytest.mark.slow
def test_compiled_pixel_update_matches_eager(inductor_uses_torch_random):
    import scaleac_pixel as px

    results = []
    for compile_flag in (False, True):
        torch.manual_seed(0)
        args = px.resolve(px.Args(num_critics=3, hidden_dim=32, feature_dim=16, batch_size=8,
                                        compile=compile_flag))
        agent = px.VisualScaleAC((9, 32, 32), 2, args, torch.device("cpu"))  # small frames: a quick compile
        rb = fill_pixel_buffer(px.FrameReplayBuffer(200, (3, 32, 32), 2, 3, 3, 0.99, torch.device("cpu")), act_dim=2)
        torch.manual_seed(1)
        update = px.make_update_step(agent, rb, args)
        for _ in range(3):
            stats = update(True)
        results.append((agent, stats))
    (eager, stats_e), (compiled, stats_c) = results
    # qf_loss is the heads' mean MSE: their sum within the same tolerances as before
    torch.testing.assert_close(stats_c["losses/qf_loss"], stats_e["losses/qf_loss"], rtol=1e-4,
                               atol=1e-5 / eager.args.num_critics)
    torch.testing.assert_close(stats_c["losses/actor_loss"], stats_e["losses/actor_loss"], rtol=1e-4, atol=1e-5)
    # an Adam step moves a weight by at most about lr: a rounding-level gradient of the other sign
    # can put the two runs 2 lr apart per step on such a weight, and no further
    bound = 2 * eager.args.lr * 3
    for name in ["encoder", "critic", "actor"]:
        far, total = 0, 0
        for p, q in zip(getattr(eager, name).parameters(), getattr(compiled, name).parameters()):
            torch.testing.assert_close(q, p, rtol=0, atol=bound)
            far, total = far + int((q - p).abs().gt(1e-5).sum()), total + p.numel()
        assert far / total < 0.001, name  # and only a handful of the network's weights get there
    moments_e = optimizer_tensors(eager.optimizers().values())
    moments_c = optimizer_tensors(compiled.optimizers().values())
    assert len(moments_e) == len(moments_c) > 0
    # step counts equal; each moment within 5% of its tensor's scale (measured: up to 1.1% after 3
    # updates, the conv gradients being taken at weights that already differ by up to 2 lr)
    for m, n in zip(moments_e, moments_c):
        assert (n - m).abs().max() <= 5e-2 * m.abs().max(), (float((n - m).abs().max()), float(m.abs().max()))


# (graphs, breaks) of one critic + actor update today (docs/scaleac_state.md): breaks at each zero_grad,
# each backward and the critics' requires_grad_ switch; the counts may fall, never rise. sac_rr's were
# (8, 7) while it sampled outside `SAC.update`: sampling inside it (Line 6 in the update, as scaleac_state)
# puts the breaks one frame deeper, which costs one resume graph, as scaleac_state has always had
MAX_GRAPHS_AND_BREAKS = {"sac_rr": (9, 8), "scaleac_state": (9, 8)}


@pytest.mark.parametrize("module", [sac_rr, sa], ids=["sac_rr", "scaleac_state"])
def test_dynamo_splits_an_update_into_a_bounded_number_of_graphs(module):
    """torch._dynamo.explain traces the update step (no inductor compile): a change that adds graph
    breaks (a host read, an untraceable call) raises the count above today's."""
    torch.manual_seed(0)
    args = module.Args(hidden_dim=16, batch_size=16, **({"num_critics": 3} if module is sa else {}))
    args = replace(module.resolve(args), target_entropy=-2.0)
    cls = module.SAC if module is sac_rr else module.ScaleAC
    agent = cls(5, 2, -np.ones(2), np.ones(2), args, torch.device("cpu"))
    rb = fill_state_buffer(module.ReplayBuffer(100, 5, 2, "cpu"), 100, 5, 2)
    update = module.make_update_step(agent, rb, args)  # eager: explain does the tracing
    update(True)
    explained = torch._dynamo.explain(lambda: update(True))()
    max_graphs, max_breaks = MAX_GRAPHS_AND_BREAKS[module.SCRIPT]
    assert explained.graph_count <= max_graphs and explained.graph_break_count <= max_breaks, explained.break_reasons
    assert explained.graph_count >= 1
