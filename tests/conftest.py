import os
import sys

# Headless rendering for the video and pixel tests; must be set before dm_control is imported.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
# deterministic cuBLAS needs its workspace set before the process's first cuBLAS call (torch checks
# once), so here, before torch is imported: the scripts' own setting comes too late in a test process
os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

# pytest-xdist runs one worker per core: more torch threads than cores slows everything down 10x
torch.set_num_threads(1)


@pytest.fixture
def script_path():
    def path(name):
        return os.path.join(ROOT, name)

    return path


def read_scalars(run_dir):
    """{tag: [(step, value), ...]} of every scalar in a TensorBoard run directory."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    accumulator = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    accumulator.Reload()
    return {tag: [(e.step, e.value) for e in accumulator.Scalars(tag)] for tag in accumulator.Tags()["scalars"]}


def checkpoints_doc_snippet() -> dict:
    """The functions docs/checkpoints.md defines for loading --save-model files (load_model,
    load_pixel_model), so that the tests load model files with the documented code."""
    import re

    with open(os.path.join(ROOT, "docs", "checkpoints.md")) as f:
        block = next(b for b in re.findall(r"```python\n(.*?)```", f.read(), re.S) if "def load_model" in b)
    namespace = {}
    exec(compile(block, "docs/checkpoints.md", "exec"), namespace)
    return namespace


def fill_state_buffer(rb, n, obs_dim, act_dim, seed=0):
    """n random transitions (none terminal) into a state replay buffer of any of the scripts."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        rb.add(rng.standard_normal(obs_dim), rng.uniform(-1, 1, act_dim), rng.standard_normal(),
               rng.standard_normal(obs_dim), False)
    return rb


def fill_pixel_buffer(rb, act_dim, frame_size=32, steps=60, episode_length=20, seed=0):
    """Random frames into scaleac_pixel's FrameReplayBuffer, in episodes of `episode_length` steps."""
    rng = np.random.default_rng(seed)

    def frame():
        return rng.integers(0, 256, (3, frame_size, frame_size), dtype=np.uint8)

    rb.add_first(frame())
    for t in range(steps):
        episode_end = t % episode_length == episode_length - 1
        rb.add(rng.uniform(-1, 1, act_dim), rng.standard_normal(), False, episode_end, frame())
        if episode_end:
            rb.add_first(frame())
    return rb


@pytest.fixture(autouse=True)
def _run_in_tmp_dir(tmp_path, monkeypatch):
    """Runs, videos and checkpoints of a test land in its own temporary directory."""
    monkeypatch.chdir(tmp_path)


def _can_render():
    try:
        import mujoco

        model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
        with mujoco.Renderer(model, 8, 8) as renderer:
            renderer.update_scene(mujoco.MjData(model))
            renderer.render()
        return True, ""
    except Exception as error:  # no OpenGL backend for MUJOCO_GL
        return False, f"{type(error).__name__}: {error}"


@pytest.fixture(scope="session")
def rendering():
    """Skips a test that needs headless OpenGL when none works, unless CI requires it."""
    ok, why = _can_render()
    if not ok:
        message = f"no headless OpenGL for MUJOCO_GL={os.environ.get('MUJOCO_GL')} ({why}); install libegl1 libegl-mesa0 libgl1-mesa-dri"
        if os.environ.get("SCALEAC_REQUIRE_RENDERING") == "1":
            pytest.fail(message)
        pytest.skip(message)


def assert_console_lines(stdout: str, run_dir, total: int) -> None:
    """Without a terminal the scripts print CleanRL-style lines (issue 13): where they log, episodes,
    evaluations, checkpoints and a last line with the final evaluation and the wall time."""
    lines = stdout.strip().splitlines()
    assert lines[0] == f"run directory: runs/{run_dir.name}"
    assert any(line.startswith("global_step=") and ", episodic_return=" in line for line in lines)
    assert any(line.startswith(f"global_step={total}, eval/episodic_return=") and "SPS=" in line for line in lines)
    assert f"global_step={total}, checkpoint written: runs/{run_dir.name}/checkpoint.pt" in lines
    assert lines[-1].startswith(f"done: global_step={total}, last eval/episodic_return=") and "wall time" in lines[-1]


def trained(module, args, run_dir=None) -> dict:
    """Runs `module.train(args, run_dir)` and returns what its run object holds at the end (train returns
    only the stop signal): the agent, the buffer, the loop's counters, the resolved Args, the run
    directory, the checkpoint path and the stop signal; for the pixel script the update schedule too."""
    runs = []

    class Recorded(module.Run):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            runs.append(self)

    original, module.Run = module.Run, Recorded
    try:
        stopped_by = module.train(args, run_dir=run_dir)
    finally:
        module.Run = original
    run = runs[-1]
    out = {**vars(run.progress), **run.state, "stopped_by": stopped_by, "resolved": vars(run.args),
           "args": run.args, "run_dir": run.dir, "checkpoint_path": run.path}
    if "schedule" in run.state:
        out["adaptive_rr_switch"] = run.state["schedule"].switched_at
    return out


def resolved_args(module, args, act_dim: int):
    """The Args a run of `module` makes for an env of `act_dim` action dimensions (its `resolve`, as train()
    calls it), for tests that build an agent without a run."""
    import inspect

    return module.resolve(args, act_dim) if "act_dim" in inspect.signature(module.resolve).parameters \
        else module.resolve(args)


@pytest.fixture(autouse=True)
def no_wandb_tags_from_the_environment(monkeypatch):
    """W&B's WANDB_TAGS joins a tracked run's tags (the scripts read it): the tests that check the tags set
    their own, so one set on the machine running the tests does not leak in."""
    monkeypatch.delenv("WANDB_TAGS", raising=False)
