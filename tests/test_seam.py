"""The one seam between each script's algorithm and its harness (issue 37): how many names the
algorithm part takes from below the `# Appendix:` banner, the swap of the whole appendix for the few
lines of docs/copying.md, and the pieces a copier lifts alone."""
import ast
import os
import re
import subprocess
import sys

import pytest
import torch
import torch.nn as nn

import scaleac_pixel as px
import scaleac_state as sa
from conftest import ROOT, read_scalars

SCRIPTS = ("sac_rr.py", "scaleac_state.py", "scaleac_pixel.py")
MAX_ENTRY_POINTS = {"sac_rr.py": 8, "scaleac_state.py": 8, "scaleac_pixel.py": 10}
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


@pytest.mark.slow
@pytest.mark.parametrize("script, flags", [
    ("sac_rr.py", ["--env-id", "InvertedPendulum-v5", "--learning-starts", "100"]),
    ("scaleac_state.py", ["--env-id", "InvertedPendulum-v5", "--learning-starts", "100", "--num-critics", "3",
                          "--shrink-perturb-interval", "150"]),
    ("scaleac_pixel.py", ["--env-id", "cartpole-swingup", "--learning-starts", "30", "--batch-size", "8",
                          "--hidden-dim", "32", "--feature-dim", "16", "--num-critics", "3",
                          "--shrink-perturb-interval", "40", "--action-repeat", "8"]),
])
def test_the_appendix_can_be_swapped_for_the_documented_harness(tmp_path, script, flags, request):
    """The script cut at its banner plus docs/copying.md's harness runs as a script to its end and
    writes TensorBoard scalars: nothing above the banner needs more from the appendix."""
    pixel = script == "scaleac_pixel.py"
    if pixel:
        request.getfixturevalue("rendering")
    block = harness("pixel" if pixel else "state")
    assert len(block.splitlines()) <= MAX_HARNESS_LINES["pixel" if pixel else "state"]
    algorithm, _ = split_at_the_banner(script)
    copied = tmp_path / f"copied_{script}"
    copied.write_text(algorithm + "\n\n" + block)
    total = 130 if pixel else 200  # cartpole: 1000 steps / repeat 8 = 125 to an episode's end
    common = ["--total-timesteps", str(total), "--eval-interval", str(total), "--eval-episodes", "1",
              "--dormant-interval", str(total // 2), "--log-interval", "10", "--batch-size", "32" if not pixel else "8",
              "--run-name", "copied"]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    result = subprocess.run([sys.executable, str(copied), *common, *flags], cwd=tmp_path, capture_output=True,
                            text=True, timeout=600, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    assert f"global_step={total}, eval/episodic_return=" in result.stdout
    scalars = read_scalars(str(tmp_path / "runs" / "copied"))
    assert {"charts/episodic_return", "losses/qf_loss", "eval/episodic_return", "dormant/critic"} <= set(scalars)
    if script != "sac_rr.py":
        assert "charts/shrink_perturb_events" in scalars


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
