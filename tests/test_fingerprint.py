"""The behaviour guard: a change that is not meant to change behaviour leaves every script computing
bit for bit what it computed before.

Seven short fixed-seed CPU runs (CASES; each has a Shrink & Perturb event or a reset, and learning
steps after its last one) are run twice on this machine, in the same process environment: with the
scripts of this checkout, and with the scripts of the reference commit. What each run leaves is
hashed (final parameters and optimizer state, replay rows, every logged scalar but the timing ones,
the checkpoint's counters), and the two sides must agree (a scalar only the checkout logs, a new
measurement, changes nothing the reference computed and is no difference). Both sides run on the same CPU, so its
float kernels (AVX2, AVX-512, ...) cancel out: the guard means the same on every machine.

The reference commit is the last commit that changed tests/BEHAVIOUR_REFERENCE:

    git log -1 --format=%h -- tests/BEHAVIOUR_REFERENCE

A commit that changes behaviour on purpose rewrites that file's line in the same commit (what changed,
in a few words) and says why in its message; from then on it is the reference. The guard needs the
history: in a shallow clone, `git fetch --unshallow`. Without it the guard skips, and fails where
SCALEAC_REQUIRE_FINGERPRINTS=1 (CI).

One side by hand (what the test runs in each subprocess):

    python tests/test_fingerprint.py SCRIPTS_DIR OUT.json [CASE ...]
"""
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
SCRIPTS = ("sac_rr.py", "scaleac_state.py", "scaleac_pixel.py")
REFERENCE_FILE = "tests/BEHAVIOUR_REFERENCE"
TIMING_TAGS = {"charts/SPS"}
CASE_TIMEOUT_S = 300  # a side that hangs fails the test instead of holding CI

STATE = dict(total_timesteps=240, learning_starts=150, batch_size=32, hidden_dim=32, replay_ratio=3,
             eval_interval=120, eval_episodes=1, dormant_interval=60, progress_bar=False, log_interval=30,
             max_episode_steps=40, seed=3)
SR_SAC_RESETS = dict(reset_interval=100, reset_check_interval=50)  # one reset, at step 200: 40 learning steps follow
SHRINK_PERTURB = dict(num_critics=4, shrink_perturb_interval=90)  # S&P at steps 90 and 180: 60 learning steps follow
CASES = {
    "sac_rr-Hopper": ("sac_rr", dict(STATE, env_id="Hopper-v5", policy_update_interval=2, **SR_SAC_RESETS)),
    "sac_rr-cartpole": ("sac_rr", dict(STATE, env_id="cartpole-swingup", **SR_SAC_RESETS)),
    "scaleac_state-Hopper": ("scaleac_state", dict(STATE, env_id="Hopper-v5", **SHRINK_PERTURB)),
    "scaleac_state-cartpole": ("scaleac_state", dict(STATE, env_id="cartpole-swingup", **SHRINK_PERTURB)),
    # DMC with REDQ's networks: the DMC behaviour from before --network-style (SR-SAC's on DMC since)
    "sac_rr-cartpole-redq-networks": ("sac_rr", dict(STATE, env_id="cartpole-swingup", network_style="redq",
                                                     **SR_SAC_RESETS)),
    "scaleac_state-cartpole-redq-networks": ("scaleac_state", dict(STATE, env_id="cartpole-swingup",
                                                                   network_style="redq", **SHRINK_PERTURB)),
    # S&P at step 45, then 15 learning steps
    "scaleac_pixel-cartpole": ("scaleac_pixel", dict(env_id="cartpole-swingup", total_timesteps=60, learning_starts=40,
                                                     batch_size=8, hidden_dim=32, feature_dim=16, replay_ratio=1.5,
                                                     num_critics=3, eval_interval=30, eval_episodes=1,
                                                     dormant_interval=20, shrink_perturb_interval=45,
                                                     progress_bar=False, log_interval=10, max_episode_steps=25,
                                                     seed=3)),
}


# -- One side: run the cases with the scripts of one directory, hash what they leave -------------
def tensor_digests(prefix: str, value, out: dict) -> dict:
    """{name: digest} of every tensor in a nested checkpoint entry (dtype, shape and bytes)."""
    import torch

    if torch.is_tensor(value):
        tensor = value.detach().cpu().contiguous()
        out[prefix] = hashlib.sha256(f"{tensor.dtype} {tuple(tensor.shape)}".encode()
                                     + tensor.numpy().tobytes()).hexdigest()[:16]
    elif isinstance(value, dict):
        for key in value:
            tensor_digests(f"{prefix}/{key}", value[key], out)
    elif isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            tensor_digests(f"{prefix}/{i}", item, out)
    return out


def fingerprint(case: str, run_dir: str) -> dict:
    """Runs one case with the scripts first on sys.path and hashes its checkpoint and its logs."""
    import importlib

    import numpy as np
    import torch
    from conftest import read_scalars

    module_name, values = CASES[case]
    module = importlib.import_module(module_name)
    module.train(module.Args(**values), run_dir=run_dir)
    checkpoint = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=True)
    scalars = read_scalars(run_dir)
    return {"script": os.path.abspath(module.__file__),
            "agent": tensor_digests("agent", checkpoint["agent"], {}),
            "buffer": tensor_digests("buffer", checkpoint["buffer"], {}),
            "scalars": {tag: hashlib.sha256(np.asarray(scalars[tag], dtype=np.float64).tobytes()).hexdigest()[:16]
                        for tag in sorted(set(scalars) - TIMING_TAGS)},
            "counters": json.loads(json.dumps(checkpoint["run"], default=str))}


def run_side(scripts_dir: str, out_path: str, cases: list) -> None:
    """The subprocess's work: one torch thread, the given scripts ahead of this checkout's."""
    sys.path.insert(0, HERE)
    import conftest  # noqa: F401  (the tests' environment: rendering, one torch thread; puts ROOT on sys.path)

    sys.path.insert(0, os.path.abspath(scripts_dir))  # ahead of ROOT
    with tempfile.TemporaryDirectory() as work:
        os.chdir(work)
        results = {case: fingerprint(case, os.path.join(work, case)) for case in cases}
    with open(out_path, "w") as f:
        json.dump(results, f, indent=1)


# -- The test: both sides, side by side -------------------------------------------------------
def git(*argv: str) -> str:
    return subprocess.run(["git", "-C", ROOT, *argv], capture_output=True, text=True, check=True).stdout.strip()


def reference_commit() -> str:
    """The last commit that changed REFERENCE_FILE; pytest.fail (CI) or skip when it cannot be had."""
    try:
        shallow = git("rev-parse", "--is-shallow-repository") == "true"
        commit = None if shallow else git("log", "-1", "--format=%H", "--", REFERENCE_FILE)
        edited = bool(git("status", "--porcelain", "--", REFERENCE_FILE))
    except (OSError, subprocess.CalledProcessError) as error:
        shallow, commit, edited = False, None, False
        why = f"no git history here ({getattr(error, 'stderr', '') or error})".strip()
    else:
        why = "a shallow clone" if shallow else f"no commit has {REFERENCE_FILE}"
    if edited:  # this change moves the reference: it is compared with itself once committed
        pytest.skip(f"{REFERENCE_FILE} is edited and not committed: this change moves the behaviour reference")
    if not commit:
        message = (f"the behaviour guard needs its reference commit from the git history ({why}): "
                   "run `git fetch --unshallow` (or clone the repository in full)")
        if os.environ.get("SCALEAC_REQUIRE_FINGERPRINTS") == "1":
            pytest.fail(message)
        pytest.skip(message)
    return commit


def export_scripts(commit: str, into: str) -> str:
    """The three scripts as they are at `commit`, written into `into`."""
    archive = subprocess.run(["git", "-C", ROOT, "archive", "--format=tar", commit, "--", *SCRIPTS],
                             capture_output=True, check=True).stdout
    with tempfile.TemporaryFile() as f:
        f.write(archive)
        f.seek(0)
        with tarfile.open(fileobj=f) as tar:
            tar.extractall(into, filter="data")
    return into


def run_sides(sides: dict, cases: list, tmp_path) -> dict:
    """{side: {case: fingerprint}}, every side in its own subprocess, all at once (one core each)."""
    procs = {}
    for side, scripts_dir in sides.items():
        out = tmp_path / f"{side}.json"
        log = open(tmp_path / f"{side}.log", "w")
        procs[side] = (subprocess.Popen([sys.executable, os.path.abspath(__file__), scripts_dir, str(out), *cases],
                                        stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path), out, log)
    results = {}
    for side, (proc, out, log) in procs.items():
        try:
            proc.wait(timeout=CASE_TIMEOUT_S * len(cases))
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
        tail = "".join(open(log.name).readlines()[-30:])
        assert proc.returncode == 0, f"the {side} side failed (exit {proc.returncode}):\n{tail}"
        results[side] = json.loads(out.read_text())
        for case, found in results[side].items():  # the side ran the scripts it was given, not this checkout's
            assert os.path.dirname(found["script"]) == os.path.abspath(sides[side]), (side, case, found["script"])
    return results


def differences(reference: dict, current: dict) -> list:
    """What differs between two fingerprints of one case, by name. Tensors are compared as a multiset
    of digests, so a renamed checkpoint entry with the same values is no difference; counters on the
    keys both checkpoints have (a counter a checkpoint no longer stores is no behaviour)."""
    found = []
    for group in ("agent", "buffer"):
        ref, cur = reference[group], current[group]
        if sorted(ref.values()) != sorted(cur.values()):
            changed = sorted(name for name, digest in cur.items() if digest not in set(ref.values()))
            gone = sorted(name for name, digest in ref.items() if digest not in set(cur.values()))
            found.append(f"{group}: {', '.join(changed[:8]) or '-'} differ"
                         + (f" (reference's {', '.join(gone[:8])})" if gone and gone != changed else ""))
    ref, cur = reference["scalars"], current["scalars"]
    # every tag the reference logged, as it logged it; a tag only the checkout logs is a new measurement
    # (issue 46's plasticity/*), which changes nothing the reference computed
    tags = sorted(tag for tag in ref if ref.get(tag) != cur.get(tag))
    if tags:
        only = {tag: "reference" for tag in tags if tag not in cur}
        found.append("logged scalars: " + ", ".join(tag + (f" (only in the {only[tag]})" if tag in only else "")
                                                    for tag in tags))
    ref, cur = reference["counters"], current["counters"]
    keys = sorted(key for key in set(ref) & set(cur) if ref[key] != cur[key])
    if keys:
        found.append("counters: " + "; ".join(f"{k} {cur[k]!r} (reference: {ref[k]!r})" for k in keys))
    return found


def events(counters: dict) -> list:
    """Env steps of the run's resets (sac_rr) or S&P events (the ScaleAC scripts)."""
    return counters.get("reset_steps", []) + counters.get("shrink_perturb_steps", [])


@pytest.mark.slow
def test_behaviour_unchanged_from_the_reference_commit(tmp_path, rendering):
    commit = reference_commit()
    reference_dir = export_scripts(commit, str(tmp_path / "reference"))
    results = run_sides({"reference": reference_dir, "checkout": ROOT}, list(CASES), tmp_path)
    failures = []
    for case, (_, values) in CASES.items():
        current = results["checkout"][case]
        steps = events(current["counters"])
        assert steps and max(steps[-1], values["learning_starts"]) < values["total_timesteps"], \
            f"{case}: needs an S&P event or a reset, and learning steps after its last one ({steps})"
        found = differences(results["reference"][case], current)
        if found:
            failures.append(f"{case}: " + " | ".join(found))
    assert not failures, (f"behaviour differs from the reference commit {commit[:10]} ({REFERENCE_FILE}); if on "
                          "purpose, rewrite that file in this commit:\n" + "\n".join(failures))


@pytest.mark.slow
def test_the_guard_sees_a_small_change(tmp_path):
    """The comparison is not blind: S&P's alpha 0.8 -> 0.79 in a copy of scaleac_state.py changes
    the agent, the logs and the replay (the actor acts differently after S&P), and is reported by case."""
    planted = tmp_path / "planted"
    planted.mkdir()
    for name in SCRIPTS:
        shutil.copy(os.path.join(ROOT, name), planted / name)
    source = (planted / "scaleac_state.py").read_text()
    default = "shrink_perturb_alpha: float = 0.8\n"
    assert source.count(default) == 1
    (planted / "scaleac_state.py").write_text(source.replace(default, "shrink_perturb_alpha: float = 0.79\n"))
    case = "scaleac_state-Hopper"
    results = run_sides({"reference": ROOT, "checkout": str(planted)}, [case], tmp_path)
    found = differences(results["reference"][case], results["checkout"][case])
    assert found and found[0].startswith("agent: agent/") and any(f.startswith("logged scalars:") for f in found)


if __name__ == "__main__":
    run_side(sys.argv[1], sys.argv[2], sys.argv[3:] or list(CASES))
