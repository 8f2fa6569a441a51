"""--cudagraphs (CUDA only; skipped without a GPU, so never in CI): every replay of a captured
update is a real update and computes what the eager update computes from the same state and
random-number state, also while the replay buffer is still filling (a graph that froze the
buffer's size at capture would sample other rows than eager); an update makes no host
synchronisation; a short training run trains. `benchmark/gpu_session.sh` runs this file on a GPU."""

import numpy as np
import pytest
import torch

import sac_rr
import scaleac_pixel as px
import scaleac_state as sa
from conftest import fill_pixel_buffer, fill_state_buffer, read_scalars, resolved_args, trained

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a GPU")
CUDA = torch.device("cuda")


def state_tensors(agent) -> list:
    """Everything an update writes: parameters, buffers, optimizer state, loose tensors (log alpha,
    the exploration std)."""
    tensors = []
    for value in vars(agent).values():
        if isinstance(value, torch.nn.Module):
            tensors += list(value.parameters()) + list(value.buffers())
        elif isinstance(value, torch.optim.Optimizer):
            tensors += [v for state in value.state.values() for v in state.values() if torch.is_tensor(v)]
        elif torch.is_tensor(value):
            tensors.append(value)
    return tensors


def check_replays_match_eager(agent, step, replays=3, add_rows=None):
    """`add_rows()` (when given) adds transitions before each replay: the buffer grows under the graph."""
    for _ in range(5):  # 3 eager warm-ups, the capture with its replay, one more replay
        step()
    assert step.graph is not None
    tensors = state_tensors(agent)
    for _ in range(replays):
        if add_rows is not None:
            add_rows()
        before = [t.detach().clone() for t in tensors]
        rng = torch.cuda.get_rng_state()
        graph_stats = {k: v.detach().clone() for k, v in step().items()}
        after_graph = [t.detach().clone() for t in tensors]
        assert any(not torch.equal(a, b) for a, b in zip(before, after_graph)), "a replay changed nothing"
        with torch.no_grad():  # the same update, eagerly, from the same state and random numbers
            for t, saved in zip(tensors, before):
                t.copy_(saved)
        torch.cuda.set_rng_state(rng)
        eager_stats = step.fn()
        for key, value in graph_stats.items():
            torch.testing.assert_close(eager_stats[key], value, rtol=1e-4, atol=1e-5, msg=key)
        for t, graphed in zip(tensors, after_graph):
            torch.testing.assert_close(t, graphed, rtol=1e-4, atol=1e-4)


def check_no_host_sync(step):
    step.fn()  # lazy state (Adam moments) first
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")  # any .item(), nonzero, host copy ... raises
    try:
        step.fn()
    finally:
        torch.cuda.set_sync_debug_mode("default")


def scaleac_step(with_actor):
    torch.manual_seed(0)
    args = resolved_args(sa, sa.Args(num_critics=4, hidden_dim=32, batch_size=32, cudagraphs=True), 2)
    agent = sa.ScaleAC(5, 2, -np.ones(2), np.ones(2), args, CUDA)
    rb = sa.ReplayBuffer(600, 5, 2, CUDA)
    fill_state_buffer(rb, 100, 5, 2)
    return agent, sa.make_update_step(agent, rb, args).steps[with_actor], rb


def sac_step():
    torch.manual_seed(0)
    args = resolved_args(sac_rr, sac_rr.Args(hidden_dim=32, batch_size=32, cudagraphs=True), 2)
    agent = sac_rr.SAC(5, 2, -np.ones(2), np.ones(2), args, CUDA)
    rb = sac_rr.ReplayBuffer(600, 5, 2, CUDA)
    fill_state_buffer(rb, 100, 5, 2)
    return agent, sac_rr.make_update_step(agent, rb, args).steps[True], rb


def pixel_step(initial_capacity=16_384):
    torch.manual_seed(0)
    # deterministic cuDNN: the eager replay of the same update must agree to the tolerance below,
    # which a non-deterministic convolution backward can exceed after an Adam step
    torch.backends.cudnn.deterministic, torch.backends.cudnn.benchmark = True, False
    args = px.resolve(px.Args(num_critics=3, hidden_dim=32, feature_dim=16, batch_size=8, cudagraphs=True))
    agent = px.VisualScaleAC((9, 32, 32), 2, args, CUDA)
    rb = px.FrameReplayBuffer(2000, (3, 32, 32), 2, 3, 3, 0.99, CUDA, initial_capacity=initial_capacity)
    fill_pixel_buffer(rb, act_dim=2)
    return agent, px.make_update_step(agent, rb, args).steps[True], rb


BUILDS = {"scaleac_state critic": lambda: scaleac_step(False), "scaleac_state critic+actor": lambda: scaleac_step(True),
          "sac_rr": sac_step, "scaleac_pixel": pixel_step}


def adder(rb):
    """50 more transitions (state) or 20 more agent steps (pixels) into `rb` at each call."""
    calls = []

    def add_rows():
        calls.append(1)
        if isinstance(rb, px.FrameReplayBuffer):
            fill_pixel_buffer(rb, act_dim=2, steps=20, seed=len(calls))
        else:
            fill_state_buffer(rb, 50, 5, 2, seed=len(calls))
    return add_rows


@pytest.mark.parametrize("name", list(BUILDS))
def test_graph_replays_match_eager_updates_while_the_buffer_fills(name):
    agent, step, rb = BUILDS[name]()
    size = rb.size
    check_replays_match_eager(agent, step, add_rows=adder(rb))
    assert rb.size > size


@pytest.mark.parametrize("name", list(BUILDS))
def test_an_update_makes_no_host_synchronisation(name):
    check_no_host_sync(BUILDS[name]()[1])


def test_short_cudagraphs_runs(tmp_path):
    common = dict(env_id="InvertedPendulum-v5", total_timesteps=600, learning_starts=300, batch_size=64,
                  eval_interval=300, dormant_interval=300, progress_bar=False, log_interval=100, cudagraphs=True)
    out = trained(sac_rr, sac_rr.Args(replay_ratio=2, **common), run_dir=str(tmp_path / "sac"))
    assert out["critic_updates"] == 2 * 300
    assert_trained(out["agent"], out["agent"].initial_params)
    out = trained(sa, sa.Args(replay_ratio=4, policy_update_interval=2, **common), run_dir=str(tmp_path / "scaleac"))
    assert out["critic_updates"] == 4 * 300
    assert_trained(out["agent"], out["agent"].initial_params)
    peak = read_scalars(str(tmp_path / "scaleac"))["charts/gpu_peak_memory_gib"]  # on CUDA, at every log step
    assert len(peak) == 3 and all(0 < value < torch.cuda.get_device_properties(0).total_memory / 2**30
                                  for _, value in peak)


def assert_trained(agent, initial: dict):
    """Every network the graphs update moved from its initial parameters and is finite: a graph
    that replays nothing, or the wrong tensors, leaves them where they started."""
    networks = {"actor": agent.actor, "qf": agent.qf, "qf_target": agent.qf_target}
    groups = {**{name: list(m.parameters()) for name, m in networks.items()}, "log_alpha": [agent.log_alpha]}
    for name, params in groups.items():
        assert all(torch.isfinite(p).all() for p in params), name
        if name in initial:
            assert any(not torch.equal(p, p0) for p, p0 in zip(params, initial[name])), f"{name} never moved"


def test_pixel_graph_is_recorded_again_after_the_storage_grows():
    """The replay storage doubles while graphs replay: the wrapper drops the graph, warms up on the
    new tensors and records again; replays then still match eager updates."""
    agent, step, rb = pixel_step(initial_capacity=128)
    check_replays_match_eager(agent, step)
    version = rb.version
    fill_pixel_buffer(rb, act_dim=2, steps=200, seed=1)  # past 128 slots: reallocated
    assert rb.version != version
    check_replays_match_eager(agent, step)


def test_resume_with_cudagraphs_from_an_eager_checkpoint(tmp_path):
    """A run checkpointed without --cudagraphs continues with it: the optimizers are made capturable
    again after loading (the checkpoint's param groups say capturable=False)."""
    # small sizes: what is tested is the optimizers' flag after loading (ScaleAC's default RR 64 made 6,400 updates)
    common = dict(env_id="InvertedPendulum-v5", learning_starts=300, batch_size=64, eval_interval=0, replay_ratio=2,
                  hidden_dim=32, dormant_interval=0, progress_bar=False, log_interval=100)
    for module, name in ((sac_rr, "sac"), (sa, "scaleac")):
        first = trained(module, module.Args(total_timesteps=400, **common), run_dir=str(tmp_path / name))
        resumed = trained(module, module.Args(total_timesteps=500, resume=first["checkpoint_path"], cudagraphs=True,
                                           **common))
        optimizers = [resumed["agent"].q_optimizer, resumed["agent"].actor_optimizer]
        assert all(group["capturable"] for opt in optimizers for group in opt.param_groups)

