"""Strict checks for the first GPU session (benchmark/gpu_session.sh, stage 3). Each runs on the
training device: CUDA where there is one; on CPU the same code runs (so a typo fails here, not on
the GPU's minutes), the CUDA-only parts skipped.

- deterministic algorithms without `warn_only`, warnings as errors: eager (and on CUDA graphed)
  updates of all three agents;
- two short runs with the same seed end bit for bit equal;
- S&P, SR-SAC's reset and the optimizer reset between graph replays: the next replay computes what
  an eager update computes from the state the event left (CUDA);
- peak memory of a 1M-row state buffer (Humanoid sizes) and of the pixel buffer at a run's capacity
  (CUDA: allocated bytes; CPU: the bytes the tensors take);
- resume across devices: a CPU checkpoint continued on CUDA and a CUDA one on CPU (CUDA).
"""
import os
import warnings

import numpy as np
import pytest
import torch

import sac_rr
import scaleac_pixel as px
import scaleac_state as sa
from conftest import fill_pixel_buffer, fill_state_buffer, resolved_args, trained
from test_checkpoint import agent_tensors

CUDA = torch.cuda.is_available()
DEVICE = torch.device("cuda" if CUDA else "cpu")
needs_cuda = pytest.mark.skipif(not CUDA, reason="CUDA only")


def report(line: str) -> None:
    """A number for the GPU session's summary: pytest captures prints, so it is also appended to the
    file $SCALEAC_GPU_NUMBERS names (benchmark/gpu_session.sh sets it)."""
    print(line)
    if os.environ.get("SCALEAC_GPU_NUMBERS"):
        with open(os.environ["SCALEAC_GPU_NUMBERS"], "a") as f:
            f.write(line + "\n")


def state_agent(module, **extra):
    torch.manual_seed(0)
    args = resolved_args(module, module.Args(hidden_dim=32, batch_size=32, **extra), 2)
    cls = module.SAC if module is sac_rr else module.ScaleAC
    agent = cls(5, 2, -np.ones(2), np.ones(2), args, DEVICE)
    rb = fill_state_buffer(module.ReplayBuffer(600, 5, 2, DEVICE), 300, 5, 2)
    return agent, rb, args


def pixel_agent(**extra):
    torch.manual_seed(0)
    args = px.resolve(px.Args(num_critics=3, hidden_dim=32, feature_dim=16, batch_size=8, **extra))
    agent = px.VisualScaleAC((9, 32, 32), 2, args, DEVICE)
    rb = fill_pixel_buffer(px.FrameReplayBuffer(2000, (3, 32, 32), 2, 3, 3, 0.99, DEVICE), act_dim=2)
    return agent, rb, args


BUILDS = {"sac_rr": lambda **e: state_agent(sac_rr, **e), "scaleac_state": lambda **e: state_agent(sa, **e),
          "scaleac_pixel": pixel_agent}
MODULES = {"sac_rr": sac_rr, "scaleac_state": sa, "scaleac_pixel": px}


@pytest.fixture
def strict_determinism():
    """Deterministic algorithms that raise (not warn) where none exists, every warning an error."""
    torch.use_deterministic_algorithms(True)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            yield
    finally:
        torch.use_deterministic_algorithms(False)


@pytest.mark.parametrize("name", list(BUILDS))
@pytest.mark.parametrize("graphed", [False, pytest.param(True, marks=needs_cuda)])
def test_updates_under_strict_determinism(name, graphed, strict_determinism):
    agent, rb, args = BUILDS[name](cudagraphs=graphed)
    module = MODULES[name]
    update = module.make_update_step(agent, rb, args)
    for _ in range(6):  # with --cudagraphs: warm-ups, the capture, replays
        stats = update(True)
    assert all(bool(torch.isfinite(v).all()) for v in stats.values())


def short_run_args(module, **extra):
    if module is px:
        return px.Args(env_id="cartpole-swingup", total_timesteps=50, learning_starts=30, batch_size=8, hidden_dim=32,
                       feature_dim=16, num_critics=3, replay_ratio=1.0, eval_interval=0, dormant_interval=0,
                       progress_bar=False, max_episode_steps=25, shrink_perturb_interval=40, **extra)
    values = dict(env_id="Hopper-v5", total_timesteps=150, learning_starts=100, batch_size=32, hidden_dim=32,
                  replay_ratio=2, eval_interval=0, dormant_interval=0, progress_bar=False, max_episode_steps=40)
    return module.Args(**values, **({"reset_interval": 60} if module is sac_rr else
                                     {"num_critics": 3, "shrink_perturb_interval": 120}), **extra)


@pytest.mark.parametrize("name", list(MODULES))
def test_two_runs_with_one_seed_are_equal_bit_for_bit(name, tmp_path, request):
    module = MODULES[name]
    if module is px:  # the state scripts do not render
        request.getfixturevalue("rendering")
    outs = [trained(module, short_run_args(module, cuda=CUDA), run_dir=str(tmp_path / str(i))) for i in range(2)]
    first, second = (agent_tensors(out["checkpoint_path"]) for out in outs)
    assert first[0].keys() == second[0].keys()
    for key in first[0]:
        assert torch.equal(first[0][key], second[0][key]), key
    for key, value in first[1]["buffer"].items():
        other = second[1]["buffer"][key]
        assert torch.equal(value, other) if torch.is_tensor(value) else value == other


def event(name, agent):
    """The run's event between graph replays: S&P (with the optimizer reset) or SR-SAC's reset."""
    if name == "sac_rr":
        agent.reset()
    else:
        agent.shrink_perturb()


@needs_cuda
@pytest.mark.parametrize("name", list(BUILDS))
def test_a_replay_after_an_event_computes_the_eager_update(name):
    from test_cudagraphs import state_tensors

    extra = {"sac_rr": {}, "scaleac_state": {"shrink_perturb_optimizer": "reset", "shrink_perturb_networks": "critic+actor"},
             "scaleac_pixel": {"shrink_perturb_optimizer": "reset"}}[name]
    agent, rb, args = BUILDS[name](cudagraphs=True, **extra)
    step = MODULES[name].make_update_step(agent, rb, args).steps[True]
    for _ in range(5):
        step()
    event(name, agent)
    tensors = state_tensors(agent)
    before, rng = [t.detach().clone() for t in tensors], torch.cuda.get_rng_state()
    step()  # a replay of the graph recorded before the event
    graphed = [t.detach().clone() for t in tensors]
    with torch.no_grad():
        for t, saved in zip(tensors, before):
            t.copy_(saved)
    torch.cuda.set_rng_state(rng)
    step.fn()
    for t, g in zip(tensors, graphed):
        torch.testing.assert_close(t, g, rtol=1e-4, atol=1e-4)


def test_peak_memory_of_the_replay_buffers():
    """A 1M-row state buffer at Humanoid sizes and the pixel buffer at a 1M-step run's capacity: the
    bytes their tensors take (what the docs quote), and on CUDA what the allocator holds at the peak."""
    obs_dim, act_dim, rows = 348, 17, 1_000_000
    expected = rows * (2 * obs_dim + act_dim + 2) * 4  # obs, next obs, action, reward, termination (float32)
    if CUDA:
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    rb = sa.ReplayBuffer(rows, obs_dim, act_dim, DEVICE)
    held = sum(t.numel() * t.element_size() for t in (rb.obs, rb.next_obs, rb.actions, rb.rewards, rb.terminations))
    assert abs(held - expected) <= 0.01 * expected, (held, expected)
    if CUDA:
        peak = torch.cuda.max_memory_allocated() - base
        report(f"state buffer, 1M rows of Humanoid: {held / 2**30:.2f} GiB of tensors, CUDA peak {peak / 2**30:.2f} GiB")
        assert peak <= 1.1 * held
    else:
        report(f"state buffer, 1M rows of Humanoid: {held / 2**30:.2f} GiB of tensors (CPU: no CUDA peak)")
    del rb
    slots = 2_000_002  # a 1M-step run: T + 1 slots per episode, at most 2 T + 2
    pixel = px.FrameReplayBuffer(slots, (3, 84, 84), 6, 3, 3, 0.99, DEVICE)
    per_slot = pixel.bytes_per_slot()
    assert pixel.capacity == (slots if CUDA else px.CPU_INITIAL_SLOTS)  # CUDA: allocated whole, once
    if CUDA:
        peak = torch.cuda.max_memory_allocated() - base
        report(f"pixel buffer, {slots} slots: {slots * per_slot / 2**30:.2f} GiB of tensors, CUDA peak "
               f"{peak / 2**30:.2f} GiB")
        assert peak <= 1.1 * slots * per_slot
    else:
        report(f"pixel buffer, {slots} slots: {slots * per_slot / 2**30:.2f} GiB of tensors when full (CPU: it grows)")


@needs_cuda
@pytest.mark.parametrize("first, then", [(False, True), (True, False)], ids=["cpu-to-cuda", "cuda-to-cpu"])
def test_resume_across_devices(first, then, tmp_path):
    args = short_run_args(sa, cuda=first, checkpoint_interval=0)
    out = trained(sa, args, run_dir=str(tmp_path / "run"))
    resumed = trained(sa, short_run_args(sa, cuda=then, total_timesteps=180, resume=out["checkpoint_path"]))
    assert resumed["critic_updates"] == 2 * (180 - 100)
    assert next(resumed["agent"].qf.parameters()).device.type == ("cuda" if then else "cpu")
