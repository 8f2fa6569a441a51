"""The GPU path's mechanisms that can be reached on CPU (issue 14): the CUDA-graph wrapper through a
change of its captured inputs (with a stand-in for the CUDA calls), resuming into capturable Adam,
deterministic mode without filled memory, checkpoints' buffer copies made straight on the host."""
import contextlib
import os

import numpy as np
import pytest
import torch

import sac_rr
import scaleac_pixel as px
import scaleac_state as sa
from conftest import fill_state_buffer, resolved_args
from test_scaleac_pixel import make_agent as make_pixel_agent
from test_scaleac_pixel import one_update as one_pixel_update

MODULES = [sac_rr, sa, px]


@pytest.fixture
def fake_cuda(monkeypatch):
    """torch.cuda's stream and graph calls as a stand-in that logs what runs eagerly, what is
    captured and what is replayed."""
    log, capturing = [], [False]

    class Stream:
        def wait_stream(self, other):
            pass

    class Graph:
        def replay(self):
            log.append("replay")

    @contextlib.contextmanager
    def graph(g):
        capturing[0] = True
        log.append("capture")
        yield
        capturing[0] = False

    monkeypatch.setattr(torch.cuda, "Stream", Stream)
    monkeypatch.setattr(torch.cuda, "current_stream", lambda: Stream())
    monkeypatch.setattr(torch.cuda, "stream", lambda s: contextlib.nullcontext())
    monkeypatch.setattr(torch.cuda, "CUDAGraph", Graph)
    monkeypatch.setattr(torch.cuda, "graph", graph)

    def fn():
        if not capturing[0]:
            log.append("eager")
        return {"loss": torch.zeros(())}

    return log, fn


def test_graph_is_dropped_and_warmed_up_again_when_its_inputs_change(fake_cuda):
    """The pixel replay grows (on CPU only, but the path is the same): its graph records again."""
    log, fn = fake_cuda
    version = [0]
    step = px.CudaGraphed(fn, warmup=2, key=lambda: version[0])
    for _ in range(4):
        step()
    assert log == ["eager", "eager", "capture", "replay", "replay"]
    log.clear()
    version[0] = 1  # the replay storage grew: new tensors, new shapes
    for _ in range(4):
        step()
    # eager calls first (a compiled fn recompiles there, outside any capture), then a new capture
    assert log == ["eager", "eager", "capture", "replay", "replay"]
    log.clear()
    step()
    assert log == ["replay"]


@pytest.mark.parametrize("module", MODULES)
def test_graph_is_recorded_once_after_its_warmup(module, fake_cuda):
    log, fn = fake_cuda
    step = module.CudaGraphed(fn, warmup=2)
    for _ in range(5):
        step()
    assert log == ["eager", "eager", "capture", "replay", "replay", "replay"]


def checkpointed_agent(module):
    """(agent, its state_dict) after two updates, so that Adam has moments and step counts."""
    torch.manual_seed(0)
    if module is px:
        agent, args = make_pixel_agent()
        one_pixel_update(agent, args)
        one_pixel_update(agent, args)
        return agent, agent.state_dict(), lambda: make_pixel_agent()[0]
    args = resolved_args(module, module.Args(env_id="Hopper-v5", batch_size=16, hidden_dim=16, num_threads=1), 2)

    def build():
        agent_class = module.SAC if module is sac_rr else module.ScaleAC
        return agent_class(4, 2, -np.ones(2), np.ones(2), args, torch.device("cpu"))

    agent = build()
    rb = fill_state_buffer(module.ReplayBuffer(64, 4, 2, "cpu"), 64, 4, 2)
    update = module.make_update_step(agent, rb, args)
    update(True), update(True)
    return agent, agent.state_dict(), build


def all_optimizers(module, agent):
    if module is px:
        return list(agent.optimizers().values())
    return [agent.q_optimizer, agent.actor_optimizer, agent.alpha_optimizer]


@pytest.mark.parametrize("module", MODULES)
def test_resume_keeps_this_runs_capturable_flag(module):
    """A checkpoint written without --cudagraphs, loaded by a run with it: the optimizers stay
    capturable (the checkpoint's param groups would turn it off and the capture of step() fail)."""
    agent, state, build = checkpointed_agent(module)
    saved = [opt.state_dict() for opt in all_optimizers(module, agent)]
    assert all(not group["capturable"] for s in saved for group in s["param_groups"])
    resumed = build()
    for opt in all_optimizers(module, resumed):
        for group in opt.param_groups:
            group["capturable"] = True  # what --cudagraphs builds
    resumed.load_state_dict(module.with_run_optimizer_flags(state, resumed.state_dict()))  # as Run.restore does
    for opt, before in zip(all_optimizers(module, resumed), saved):
        assert all(group["capturable"] for group in opt.param_groups)
        for param_state, saved_state in zip(opt.state.values(), before["state"].values()):
            torch.testing.assert_close(param_state["exp_avg"], saved_state["exp_avg"])  # the moments came back
            assert float(param_state["step"]) == float(saved_state["step"])
    again = build()  # and the other way: an eager run from a capturable checkpoint stays eager
    again.load_state_dict(module.with_run_optimizer_flags(resumed.state_dict(), again.state_dict()))
    assert all(not group["capturable"] for opt in all_optimizers(module, again) for group in opt.param_groups)


def resident_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.skipif(not os.path.exists("/proc/self/statm"), reason="Linux only")
@pytest.mark.parametrize("module", MODULES)
def test_deterministic_mode_leaves_new_memory_untouched(module):
    """--torch-deterministic: cuBLAS gets its fixed workspace, and new tensors are not filled, so a
    replay buffer's torch.empty storage stays unallocated until it is written."""
    module.seed_everything(1, torch_deterministic=True)
    assert torch.are_deterministic_algorithms_enabled()
    assert os.environ["CUBLAS_WORKSPACE_CONFIG"] in (":4096:8", ":16:8")
    assert torch.utils.deterministic.fill_uninitialized_memory is False
    before = resident_bytes()
    storage = torch.empty(256 * 2**20 // 4)  # 256 MB
    assert resident_bytes() - before < 64 * 2**20
    del storage


@pytest.mark.parametrize("module", [sac_rr, sa])
def test_checkpointed_buffer_is_a_compact_host_copy(module):
    rb = fill_state_buffer(module.ReplayBuffer(1000, 4, 2, "cpu"), 10, 4, 2)
    state = rb.state_dict()
    for name in module.BUFFER_FIELDS:
        tensor = state[name]
        assert tensor.device.type == "cpu" and tensor.shape[0] == 10
        assert tensor.untyped_storage().nbytes() == tensor.numel() * tensor.element_size()  # not the 1000 slots
        assert tensor.untyped_storage().data_ptr() != getattr(rb, name).untyped_storage().data_ptr()
