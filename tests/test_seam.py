"""The one seam between each script's algorithm and its harness (issue 37): how many names the
algorithm part takes from below the `# Appendix:` banner, the swap of the whole appendix for the few
lines of docs/copying.md, and the pieces a copier lifts alone."""
import ast
import dataclasses
import json
import os
import re
import subprocess
import sys

import pytest
import torch
import torch.nn as nn

import sac_rr
import scaleac_pixel as px
import scaleac_state as sa
from conftest import ROOT, fill_pixel_buffer, fill_state_buffer, read_scalars

SCRIPTS = ("sac_rr.py", "scaleac_state.py", "scaleac_pixel.py")
MAX_ENTRY_POINTS = {"sac_rr.py": 7, "scaleac_state.py": 7, "scaleac_pixel.py": 7}
MODULES = {"sac_rr.py": sac_rr, "scaleac_state.py": sa, "scaleac_pixel.py": px}
AGENTS = {"sac_rr.py": "SAC", "scaleac_state.py": "ScaleAC", "scaleac_pixel.py": "VisualScaleAC"}
MAX_HARNESS_LINES = {"state": 40, "pixel": 60}


def split_at_the_banner(script: str) -> tuple:
    """(the algorithm part, the appendix) of a script: the appendix starts at its banner's first line."""
    with open(os.path.join(ROOT, script)) as f:
        lines = f.read().splitlines(keepends=True)
    at = next(i for i, line in enumerate(lines) if line.startswith("# Appendix:"))
    while at > 0 and lines[at - 1].startswith("# ="):
        at -= 1
    return "".join(lines[:at]), "".join(lines[at:])


def entry_points(script: str) -> set:
    """Top-level names the appendix defines that the algorithm part names, and each attribute the
    algorithm part reads on an object of an appendix class, bound by `=` or by `with ... as`."""
    algorithm, appendix = (ast.parse(part) for part in split_at_the_banner(script))
    defined = {node.name for node in appendix.body if isinstance(node, (ast.FunctionDef, ast.ClassDef))}
    defined |= {target.id for node in appendix.body if isinstance(node, ast.Assign) for target in node.targets
                if isinstance(target, ast.Name)}
    classes = {node.name for node in appendix.body if isinstance(node, ast.ClassDef)}
    names = {node.id for node in ast.walk(algorithm) if isinstance(node, ast.Name) and node.id in defined}
    bound = set()
    for node in ast.walk(algorithm):
        made = [(node.value, node.targets)] if isinstance(node, ast.Assign) else []
        made += [(item.context_expr, [item.optional_vars]) for item in getattr(node, "items", []) if item.optional_vars]
        for value, targets in made:
            if isinstance(value, ast.Call) and isinstance(value.func, ast.Name) and value.func.id in classes:
                bound |= {target.id for target in targets if isinstance(target, ast.Name)}
    members = {f"{node.value.id}.{node.attr}" for node in ast.walk(algorithm)
               if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in bound}
    return names | members


@pytest.mark.parametrize("script", SCRIPTS)
def test_the_algorithm_crosses_into_the_appendix_through_few_names(script):
    found = entry_points(script)
    assert {"Run", "make_update_step", "run.restore", "run.end_step"} <= found  # the counter sees the seam
    assert len(found) <= MAX_ENTRY_POINTS[script], sorted(found)


def harness(kind: str) -> str:
    """docs/copying.md's minimal harness for the state scripts or the pixel script."""
    with open(os.path.join(ROOT, "docs", "copying.md")) as f:
        blocks = re.findall(r"```python\n(.*?)```", f.read(), re.S)
    return next(block for block in blocks if ("class PixelEnv" in block) == (kind == "pixel"))


def used_from_above(script: str) -> set:
    """The top-level names of the algorithm part that the appendix names (entry_points.py's other direction)."""
    algorithm, appendix = split_at_the_banner(script)
    above = {node.name for node in ast.parse(algorithm).body if isinstance(node, (ast.FunctionDef, ast.ClassDef))}
    above |= {target.id for node in ast.parse(algorithm).body if isinstance(node, ast.Assign)
              for target in node.targets if isinstance(target, ast.Name)}
    return {node.id for node in ast.walk(ast.parse(appendix)) if isinstance(node, ast.Name) and node.id in above}


@pytest.mark.parametrize("script", SCRIPTS)
def test_copying_md_lists_every_name_the_appendix_takes_from_the_algorithm(script):
    """docs/copying.md's table says why the harness needs each name it uses from above the banner; a
    name the appendix starts to use (or stops using) changes the table with it."""
    with open(os.path.join(ROOT, "docs", "copying.md")) as f:
        text = f.read()
    section = text[text.index("## What the appendix takes from the algorithm part"):text.index("## The harness")]
    listed = set()
    for row in re.findall(r"^\| (.+?) \| (.+?) \|", section, re.M)[1:]:  # past the header
        names, scripts = row
        if scripts in ("all", script) or (scripts == "state scripts" and script != "scaleac_pixel.py") or \
                f"`{script}`" == scripts:
            listed |= set(re.findall(r"`(\w+)`", names))
    assert used_from_above(script) == listed
    assert {"Args", "train", "resolve"} <= listed and "METHODS" not in listed


SWAP_FLAGS = {
    "sac_rr.py": ["--env-id", "InvertedPendulum-v5", "--learning-starts", "100"],
    "scaleac_state.py": ["--env-id", "InvertedPendulum-v5", "--learning-starts", "100", "--num-critics", "3",
                         "--shrink-perturb-interval", "110"],
    "scaleac_pixel.py": ["--env-id", "cartpole-swingup", "--learning-starts", "110", "--hidden-dim", "32", "--feature-dim", "16", "--shrink-perturb-interval", "40",
                         "--action-repeat", "8", "--num-min-critics", "1"],
}
# the agent records the Args it trains with: what train() resolved under the copier's harness
RECORD_AGENT_ARGS = """
_built = {agent}.__init__
def _record_args(self, *args, **kwargs):
    _built(self, *args, **kwargs)
    with open("agent_args.json", "w") as f:
        json.dump(vars(self.args), f)
{agent}.__init__ = _record_args
"""


@pytest.mark.slow
@pytest.mark.parametrize("script, method", [(script, method) for script in SCRIPTS
                                            for method in MODULES[script].METHODS])
def test_the_appendix_can_be_swapped_for_the_documented_harness(tmp_path, script, method, request):
    """The script cut at its banner plus docs/copying.md's harness runs as a script to its end and
    writes TensorBoard scalars, for every --method: nothing above the banner needs more from the
    appendix, and the settings train() uses are those the full script resolves for the same flags
    (sr-sac's replay ratio 128, redq's missing S&P events), with no settings call in the harness."""
    pixel = script == "scaleac_pixel.py"
    if pixel:
        request.getfixturevalue("rendering")
    block = harness("pixel" if pixel else "state")
    assert len(block.splitlines()) <= MAX_HARNESS_LINES["pixel" if pixel else "state"]
    assert not re.search(r"resolve|method_settings|suite_defaults|task_defaults|target_entropy", block)
    algorithm, _ = split_at_the_banner(script)
    copied = tmp_path / f"copied_{script}"
    copied.write_text(algorithm + RECORD_AGENT_ARGS.format(agent=AGENTS[script]) + "\n\n" + block)
    total = 130 if pixel else 120  # cartpole: 1000 steps / repeat 8 = 125 to an episode's end
    flags = ["--method", method, "--total-timesteps", str(total), "--eval-interval", str(total), "--eval-episodes",
             "1", "--dormant-interval", str(total // 2), "--log-interval", "10", "--batch-size",
             "32" if not pixel else "8", "--run-name", "copied", *SWAP_FLAGS[script]]
    # one torch thread (the minimal harness reads no --num-threads): two beside a busy core run 10x slower
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, str(copied), *flags], cwd=tmp_path, capture_output=True,
                            text=True, timeout=600, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    assert f"global_step={total}, eval/episodic_return=" in result.stdout
    module = MODULES[script]
    full = module.parse_args(flags)
    expected = module.resolve(full) if pixel else module.resolve(full, act_dim=1)  # both tasks: |A| = 1
    used = json.loads((tmp_path / "agent_args.json").read_text())
    assert used == json.loads(json.dumps(vars(expected)))
    assert used["method"] == method and used["replay_ratio"] == module.METHODS[method]["replay_ratio"]
    scalars = read_scalars(str(tmp_path / "runs" / "copied"))
    assert {"charts/episodic_return", "losses/qf_loss", "eval/episodic_return", "dormant/critic"} <= set(scalars)
    assert ("charts/shrink_perturb_events" in scalars) == bool(used.get("shrink_perturb"))
    if pixel:  # the frame axis, logged by train() at step x action repeat
        steps = [step for step, _ in scalars["eval/episodic_return_by_frame"]]
        assert steps == [total * used["action_repeat"]]


# -- The agent from plain Args: the paper's method, or a clear refusal ----------------------
@pytest.mark.parametrize("script, env_id, networks", [
    ("scaleac_state.py", "Hopper-v5", {"qf", "qf_target"}), ("scaleac_state.py", "cartpole-swingup",
                                                             {"qf", "qf_target", "actor"})])
def test_a_scaleac_built_from_plain_args_is_scaleac(script, env_id, networks):
    """ScaleAC(..., Args(env_id=...)): the method's settings resolved by the agent (Appendix C's S&P networks:
    the critics on MuJoCo, critics and actor on DMC; the entropy target), it trains, and shrink_perturb()
    moves exactly the networks Appendix C names to alpha theta + (1 - alpha) theta_0 (Eq. (6)-(7))."""
    torch.manual_seed(0)
    obs_dim, act_dim = 5, 3
    agent = sa.ScaleAC(obs_dim, act_dim, -torch.ones(act_dim), torch.ones(act_dim), sa.Args(env_id=env_id),
                       torch.device("cpu"))
    settings = vars(agent.args)
    assert (settings["replay_ratio"], settings["shrink_perturb"], settings["amplitude_scaling"]) == (64, True, True)
    assert settings["shrink_perturb_networks"] == ("critic+actor" if env_id.startswith("cartpole") else "critic")
    assert settings["target_entropy"] == (-1.5 if env_id.startswith("cartpole") else -1.0)  # -|A|/2; MBPO's Hopper
    assert all(value is not None and value != "auto" for name, value in settings.items()
               if name not in ("run_name", "resume", "max_episode_steps", "wandb_entity", "wandb_tags"))
    rb = fill_state_buffer(sa.ReplayBuffer(300, obs_dim, act_dim, torch.device("cpu")), 300, obs_dim, act_dim)
    for i in range(30):
        stats = agent.update(rb, with_actor=i % 2 == 1)
    assert all(torch.isfinite(value).all() for value in stats.values())
    nets = {"qf": agent.qf, "qf_target": agent.qf_target, "actor": agent.actor}
    initial = {"qf": agent.initial_params["qf"], "qf_target": agent.initial_params["qf"],
               "actor": agent.initial_params["actor"]}
    before = {name: [p.detach().clone() for p in net.parameters()] for name, net in nets.items()}
    agent.shrink_perturb()
    alpha = agent.args.shrink_perturb_alpha
    for name, net in nets.items():
        for p, old, theta_0 in zip(net.parameters(), before[name], initial[name]):
            if name in networks:
                torch.testing.assert_close(p, alpha * old + (1 - alpha) * theta_0)
                assert not torch.equal(p, old)
            else:
                assert torch.equal(p, old)


def test_a_pixel_agent_built_from_plain_args_is_visual_scaleac():
    """VisualScaleAC(..., Args(env_id=...)): 10 heads, S&P on encoder, critic (and its target) and actor."""
    torch.manual_seed(0)
    agent = px.VisualScaleAC((9, 32, 32), 2, px.Args(env_id="walker-walk", feature_dim=16, hidden_dim=32),
                             torch.device("cpu"))
    assert agent.args.num_critics == 10 and agent.args.batch_size == 512 and agent.args.exp_name == "visual-scaleac"
    agent.args = dataclasses.replace(agent.args, batch_size=8)
    rb = px.FrameReplayBuffer(200, (3, 32, 32), 2, 3, agent.args.n_step, agent.args.gamma, torch.device("cpu"))
    fill_pixel_buffer(rb, 2)
    for i in range(4):
        agent.update(rb, with_actor=True)
    nets = {**agent.networks(), "critic_target": agent.critic_target}
    before = {name: [p.detach().clone() for p in net.parameters()] for name, net in nets.items()}
    agent.shrink_perturb()
    for name, net in nets.items():
        theta_0 = agent.initial_params["critic" if name == "critic_target" else name]
        for p, old, initial in zip(net.parameters(), before[name], theta_0):
            torch.testing.assert_close(p, 0.8 * old + 0.2 * initial)


# -- Python callers and the command line run the same experiment ---------------------------
PYTHON_VS_COMMAND_LINE = {
    "sac_rr.py": dict(env_id="InvertedPendulum-v5", total_timesteps=110, learning_starts=100, batch_size=32,
                      hidden_dim=32, eval_interval=110, eval_episodes=1, dormant_interval=55, log_interval=2),
    "scaleac_state.py": dict(env_id="InvertedPendulum-v5", total_timesteps=110, learning_starts=100, batch_size=32,
                             hidden_dim=32, num_critics=3, eval_interval=110, eval_episodes=1, dormant_interval=55,
                             log_interval=2, shrink_perturb_interval=105),
    "scaleac_pixel.py": dict(env_id="cartpole-swingup", total_timesteps=50, learning_starts=30, batch_size=8,
                             hidden_dim=32, feature_dim=16, num_min_critics=1, action_repeat=8, eval_interval=50,
                             eval_episodes=1, dormant_interval=25, log_interval=2, shrink_perturb_interval=45),
}
TIMING_TAGS = {"charts/SPS"}


@pytest.mark.slow
@pytest.mark.parametrize("script, method", [(script, method) for script in SCRIPTS
                                            for method in MODULES[script].METHODS])
def test_python_and_the_command_line_run_the_same_experiment(tmp_path, monkeypatch, script, method, request):
    """train(Args(method=m, ...)) from Python and `python <script> --method m ...` with the same flags: the
    same effective settings in config.json (the flags merged with what they resolved to) and the same
    logged scalars, timing aside (the preset was once applied only on the command line)."""
    if script == "scaleac_pixel.py":
        request.getfixturevalue("rendering")
    module, values = MODULES[script], {**PYTHON_VS_COMMAND_LINE[script], "progress_bar": False}
    monkeypatch.chdir(tmp_path)
    module.train(module.Args(method=method, run_name="python", **values))
    flags = ["--method", method, "--run-name", "command-line", "--num-threads", "1"]
    for name, value in values.items():
        flags += [f"--{name.replace('_', '-')}"] if value is True else [f"--no-{name.replace('_', '-')}"] \
            if value is False else [f"--{name.replace('_', '-')}", str(value)]
    result = subprocess.run([sys.executable, os.path.join(ROOT, script), *flags], cwd=tmp_path, capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    configs = {}
    for name in ("python", "command-line"):
        config = json.loads((tmp_path / "runs" / name / "config.json").read_text())
        effective = {**config["flags"], **{k: v for k, v in config["resolved"].items() if k in config["flags"]}}
        configs[name] = {k: v for k, v in effective.items() if k not in ("run_name", "num_threads")}
    assert configs["python"] == configs["command-line"]
    assert configs["python"]["method"] == configs["python"]["exp_name"] == method
    assert configs["python"]["replay_ratio"] == module.METHODS[method]["replay_ratio"]
    python, command_line = (read_scalars(str(tmp_path / "runs" / name)) for name in ("python", "command-line"))
    assert set(python) == set(command_line)
    logged = sorted((step, tag) for tag in set(python) - TIMING_TAGS for step, _ in python[tag])
    assert len(logged) >= 50
    for tag in set(python) - TIMING_TAGS:
        assert python[tag] == command_line[tag], tag


# -- The pieces a copier lifts alone: torch and their arguments, nothing of this project ------
def test_shrink_perturb_on_a_network_that_is_not_this_projects():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv2d(3, 4, 3), nn.ReLU(), nn.Flatten(), nn.LazyLinear(2))
    net(torch.zeros(1, 3, 8, 8))  # the lazy layer takes its shape
    theta_0 = [p.detach().clone() for p in net.parameters()]
    with torch.no_grad():
        for p in net.parameters():
            p.add_(torch.randn_like(p))
    theta = [p.detach().clone() for p in net.parameters()]
    sa.shrink_perturb_(list(net.parameters()), theta_0, 0.8)
    for p, before, initial in zip(net.parameters(), theta, theta_0):
        torch.testing.assert_close(p, 0.8 * before + 0.2 * initial)  # Eq. (6), to float32 rounding
        assert not torch.equal(p, before)
    sa.shrink_perturb_(list(net.parameters()), theta_0, 1.0)  # the ends are exact
    sa.shrink_perturb_(list(net.parameters()), theta_0, 0.0)
    assert all(torch.equal(p, initial) for p, initial in zip(net.parameters(), theta_0))


def test_amplitude_scaling_dormant_neurons_ensembles_and_shifts_on_plain_tensors():
    torch.manual_seed(0)
    data = {"obs": torch.randn(64, 5), "next_obs": torch.randn(64, 5), "actions": torch.rand(64, 2)}
    scaled = sa.random_amplitude_scaling(data, 0.8, 1.2)
    z = scaled["obs"] / data["obs"]
    assert torch.allclose(z, z[:, :1].expand(-1, 5)) and torch.allclose(scaled["next_obs"] / data["next_obs"], z)
    assert z.min() >= 0.8 and z.max() <= 1.2 and torch.equal(scaled["actions"], data["actions"])

    layer = torch.relu(torch.randn(32, 6) - torch.tensor([0, 0, 0, 0, 9, 9.0]))  # the last two never fire
    ratio, per_layer = sa.dormant_ratios([layer], tau=0.01)
    assert ratio == pytest.approx(2 / 6) and per_layer == [pytest.approx(2 / 6)]

    ensemble = sa.EnsembleLinear(3, 4, 2)
    x = torch.randn(3, 7, 4)
    for i in range(3):
        torch.testing.assert_close(ensemble(x)[i], x[i] @ ensemble.weight[i] + ensemble.bias[i])

    images = torch.rand(2, 3, 84, 84)
    shifted = px.random_shift(images, pad=4, shifts=torch.tensor([[4, 4], [0, 8]]))
    # grid_sample's bilinear weights at whole pixels are 0 and 1 up to float32 rounding (~1e-5 on [0, 1])
    torch.testing.assert_close(shifted[0], images[0], rtol=0, atol=1e-4)  # offset (4, 4): the unshifted window
    padded = torch.nn.functional.pad(images, (4, 4, 4, 4), mode="replicate")
    torch.testing.assert_close(shifted[1], padded[1, :, 8:92, 0:84], rtol=0, atol=1e-4)  # x 0, y 8
