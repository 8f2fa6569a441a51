"""Behaviour fingerprints: fixed-seed short CPU runs of each script, hashed (final parameters and
optimizer state, replay contents, every logged scalar but the timing ones). A reorganisation of a
script must leave its fingerprints unchanged.

The hashes hold for one CPU instruction set and torch build (float kernels differ between them), so
they are stored per platform in tests/fingerprints.json; on another platform the test skips, and
fails where SCALEAC_REQUIRE_FINGERPRINTS=1 (CI). Record them, at the commit whose behaviour is the
reference, with

    python tests/test_fingerprint.py --record
"""
import hashlib
import json
import os
import platform
import sys

import numpy as np
import pytest
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)
from conftest import read_scalars  # noqa: E402

FINGERPRINTS = os.path.join(HERE, "fingerprints.json")
TIMING_TAGS = {"charts/SPS"}

STATE = dict(total_timesteps=240, learning_starts=150, batch_size=32, hidden_dim=32, replay_ratio=3,
             eval_interval=120, eval_episodes=1, dormant_interval=60, progress_bar=False, log_interval=30,
             max_episode_steps=40, seed=3)
CASES = {
    "sac_rr-Hopper": ("sac_rr", dict(STATE, env_id="Hopper-v5", reset_interval=100, reset_check_interval=60,
                                     policy_update_interval=2)),
    "sac_rr-cartpole": ("sac_rr", dict(STATE, env_id="cartpole-swingup", learning_starts=150)),
    "scaleac_state-Hopper": ("scaleac_state", dict(STATE, env_id="Hopper-v5", num_critics=4,
                                                   shrink_perturb_interval=90)),
    "scaleac_state-cartpole": ("scaleac_state", dict(STATE, env_id="cartpole-swingup", learning_starts=150,
                                                     num_critics=4, shrink_perturb_interval=90)),
    # DMC with REDQ's networks: the DMC behaviour from before --network-style (SR-SAC's on DMC since)
    "sac_rr-cartpole-redq-networks": ("sac_rr", dict(STATE, env_id="cartpole-swingup", learning_starts=150,
                                                     network_style="redq")),
    "scaleac_state-cartpole-redq-networks": ("scaleac_state", dict(STATE, env_id="cartpole-swingup",
                                                                   learning_starts=150, num_critics=4,
                                                                   shrink_perturb_interval=90, network_style="redq")),
    "scaleac_pixel-cartpole": ("scaleac_pixel", dict(env_id="cartpole-swingup", total_timesteps=60, learning_starts=40,
                                                     batch_size=8, hidden_dim=32, feature_dim=16, replay_ratio=1.5,
                                                     num_critics=3, eval_interval=30, eval_episodes=1,
                                                     dormant_interval=20, shrink_perturb_interval=45,
                                                     progress_bar=False, log_interval=10, max_episode_steps=25,
                                                     seed=3)),
}


def platform_key() -> str:
    """What changes float results: the CPU's vector instructions as torch dispatches to them (not the
    CPU's model string, which differs between machines of one kind), and the torch and numpy builds."""
    return (f"{platform.machine()} {torch.backends.cpu.get_cpu_capability()} | torch {torch.__version__}"
            f" | numpy {np.__version__}")


def digest_tensors(items) -> str:
    h = hashlib.sha256()
    for name, tensor in items:
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def flatten(prefix, value, out):
    if torch.is_tensor(value):
        out.append((prefix, value))
    elif isinstance(value, dict):
        for k in sorted(value, key=str):
            flatten(f"{prefix}/{k}", value[k], out)
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            flatten(f"{prefix}/{i}", v, out)
    return out


def fingerprint(case: str, run_dir: str) -> dict:
    import importlib

    module_name, values = CASES[case]
    module = importlib.import_module(module_name)
    module.train(module.Args(**values), run_dir=run_dir)
    state = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True)
    scalars = read_scalars(run_dir)
    h = hashlib.sha256()
    for tag in sorted(set(scalars) - TIMING_TAGS):
        h.update(tag.encode())
        h.update(np.asarray(scalars[tag], dtype=np.float64).tobytes())
    return {"agent": digest_tensors(flatten("agent", state["agent"], [])),
            "buffer": digest_tensors(flatten("buffer", state["buffer"], [])),
            "scalars": h.hexdigest()[:16], "counters": json.dumps(state["run"], sort_keys=True, default=str)}


def stored() -> dict:
    if not os.path.exists(FINGERPRINTS):
        return {}
    with open(FINGERPRINTS) as f:
        return json.load(f)


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_behaviour_fingerprint_unchanged(case, tmp_path, rendering):
    expected = stored().get(platform_key(), {}).get(case)
    if expected is None:
        if os.environ.get("SCALEAC_REQUIRE_FINGERPRINTS") == "1":
            pytest.fail(f"no fingerprint recorded for this platform ({platform_key()}); CI requires one")
        pytest.skip(f"no fingerprint recorded for this platform ({platform_key()}); see the module docstring")
    assert fingerprint(case, str(tmp_path / "run")) == expected


if __name__ == "__main__" and "--record" in sys.argv:
    import tempfile

    os.environ.setdefault("MUJOCO_GL", "egl")
    torch.set_num_threads(1)
    table = stored()
    table[platform_key()] = {case: fingerprint(case, os.path.join(tempfile.mkdtemp(), "run")) for case in CASES}
    with open(FINGERPRINTS, "w") as f:
        json.dump(table, f, indent=1, sort_keys=True)
    print(json.dumps(table[platform_key()], indent=1))
