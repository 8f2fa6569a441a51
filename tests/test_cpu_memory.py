"""The CPU allocator settings the scripts make (keep_freed_cpu_memory, updates_on_the_heap):
updates stop page-faulting their activations in afresh, and large blocks freed outside the
updates still go back to the OS. Each probe runs in a fresh interpreter, since the settings are
process-wide and the pytest process has made them already."""

import ctypes
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

try:
    ctypes.CDLL("libc.so.6").mallopt
    GLIBC = True
except (OSError, AttributeError):
    GLIBC = False
pytestmark = pytest.mark.skipif(not GLIBC, reason="the settings are glibc's (Linux); elsewhere they do nothing")

COMMON = r"""
import dataclasses, resource, sys
import numpy as np, torch
sys.path.insert(0, sys.argv[1])
torch.set_num_threads(1)
tuned = sys.argv[2] == "tuned"
rng = np.random.default_rng(0)

def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt

def resident_bytes():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize()
"""

STATE_PROBE = COMMON + r"""
import scaleac_state as S
if tuned:
    S.keep_freed_cpu_memory()
args = S.resolve(S.Args(replay_ratio=5, policy_update_interval=5))  # the default sizes: N = 10, 2x256, batch 256
args = dataclasses.replace(args, target_entropy=-3.0)
agent = S.ScaleAC(11, 3, -np.ones(3), np.ones(3), args, torch.device("cpu"))
rb = S.ReplayBuffer(2000, 11, 3, "cpu")
for _ in range(1000):
    rb.add(rng.standard_normal(11), rng.uniform(-1, 1, 3), 0.0, rng.standard_normal(11), False)
update = S.make_update_step(agent, rb, args)


def env_step_updates():  # the training loop's Lines 5 and 14: 5 critic updates, the actor with the 5th
    for n in range(1, 6):
        update(n == 5)


for _ in range(3):  # warm-up: Adam state, first allocations, the heap grown to an update's peak
    env_step_updates()
start = faults()
for _ in range(2):
    env_step_updates()
per_update = (faults() - start) / 10
before = resident_bytes()
block = torch.ones(64 * 2**20 // 4)  # 64 MB, above every threshold: mapped, and unmapped when freed
del block
print(per_update, resident_bytes() - before)
"""

PIXEL_PROBE = COMMON + r"""
import scaleac_pixel as P
if tuned:
    P.keep_freed_cpu_memory()
device = torch.device("cpu")
args = P.resolve(P.Args(batch_size=256))  # the encoder's activations at batch 256: above glibc's mmap thresholds
agent = P.VisualScaleAC((9, 84, 84), 1, args, device)
rb = P.FrameReplayBuffer(600, (3, 84, 84), 1, 3, 3, 0.99, device)
rb.add_first(rng.integers(0, 256, (3, 84, 84), dtype=np.uint8))
for _ in range(500):
    rb.add(rng.uniform(-1, 1, 1), 0.0, False, False, rng.integers(0, 256, (3, 84, 84), dtype=np.uint8))
update = P.make_update_step(agent, rb, args)  # each call on the heap (updates_on_the_heap), as train() runs it
step = (lambda: update(True)) if tuned else (lambda: agent.update(rb, True))  # default: the bare update
step()  # warm-up
start = faults()
step()
per_update = faults() - start
before = resident_bytes()
block = torch.ones(64 * 2**20 // 4)  # allocated outside the updates: mapped, and unmapped when freed
del block
print(per_update, resident_bytes() - before)
"""


def probe(code: str, mode: str):
    out = subprocess.run([sys.executable, "-c", code, ROOT, mode], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
    assert out.returncode == 0, out.stderr[-3000:]
    faults_per_update, retained = out.stdout.split()
    return float(faults_per_update), int(retained)


@pytest.mark.parametrize("code", [STATE_PROBE, PIXEL_PROBE], ids=["scaleac_state", "scaleac_pixel"])
def test_updates_reuse_freed_memory(code):
    default_faults, _ = probe(code, "default")
    tuned_faults, tuned_retained = probe(code, "tuned")
    if default_faults < 100:
        pytest.skip(f"this libc does not hand an update's memory back ({default_faults:.0f} faults per update)")
    assert tuned_faults < default_faults / 4, (tuned_faults, default_faults)
    # a large block freed outside the updates goes back to the OS (replay storage, checkpoint copies)
    assert tuned_retained < 16 * 2**20, tuned_retained
