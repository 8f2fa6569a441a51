"""Kernels per update: the aten ops one gradient update dispatches, counted with a dispatch mode on
CPU (on CUDA each is about one kernel launch, so at small batch sizes their count sets the speed).

    python benchmark/op_count.py            # the table docs/benchmarks.md quotes

Rows: sac_rr and scaleac_state (N = 10, M = 2) at Humanoid-v5 sizes (obs 348, act 17), one critic
update and one critic + actor update each, the non-finite check the loop makes once per env step,
and scaleac_pixel's update at DMC sizes (84x84, 3 frames, 6 actions). Run by hand, like the other benchmarks.
"""
import collections
import os
import sys
import types
from dataclasses import replace

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import sac_rr  # noqa: E402
import scaleac_pixel  # noqa: E402
import scaleac_state  # noqa: E402

HUMANOID = (348, 17)
CPU = torch.device("cpu")


# ops that only make a new view of existing memory: no kernel on CUDA
VIEW_OPS = {"detach", "t", "view", "_unsafe_view", "expand", "alias", "as_strided", "unsqueeze", "squeeze",
            "transpose", "permute", "select", "slice", "unbind", "split", "reshape", "_reshape_alias", "unfold",
            "lift_fresh"}


class CountOps(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.ops = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops[func.overloadpacket.__name__] += 1
        return func(*args, **(kwargs or {}))


def count(step) -> collections.Counter:
    step()  # Adam's state exists from the second update on: count a steady one
    with CountOps() as counter:
        step()
    return counter.ops


def state_steps(module, agent, obs_dim, act_dim, args):
    rb = module.ReplayBuffer(2_000, obs_dim, act_dim, CPU)
    rng = np.random.default_rng(0)
    for _ in range(1_000):
        rb.add(rng.standard_normal(obs_dim), rng.uniform(-1, 1, act_dim), rng.standard_normal(),
               rng.standard_normal(obs_dim), False)
    update = module.make_update_step(agent, rb, args)
    return [lambda with_actor=with_actor: update(with_actor) for with_actor in (False, True)]


def non_finite_check(module, agent, stats):
    """The check `Run.after_updates` makes once per env step, on a Run of nothing else (at a step that logs nothing)."""
    run = types.SimpleNamespace(progress=types.SimpleNamespace(global_step=1, critic_updates=1), sps_origin=(0.0, 0),
                                path=os.devnull, state={"agent": agent}, args=types.SimpleNamespace(log_interval=2))
    return lambda: module.Run.after_updates(run, stats)


def rows() -> dict:
    torch.manual_seed(0)
    obs_dim, act_dim = HUMANOID
    out = {}
    args = replace(sac_rr.resolve(sac_rr.Args(env_id="Humanoid-v5")), target_entropy=-float(act_dim))
    sac = sac_rr.SAC(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), args, CPU)
    critic, both = state_steps(sac_rr, sac, obs_dim, act_dim, args)
    out["sac_rr Humanoid, critic update"], out["sac_rr Humanoid, critic + actor update"] = count(critic), count(both)
    args = replace(scaleac_state.resolve(scaleac_state.Args(env_id="Humanoid-v5")),
                   target_entropy=-float(act_dim))
    agent = scaleac_state.ScaleAC(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), args, CPU)
    critic, both = state_steps(scaleac_state, agent, obs_dim, act_dim, args)
    out["scaleac_state Humanoid N=10, critic update"] = count(critic)
    out["scaleac_state Humanoid N=10, critic + actor update"] = count(both)
    stats = both()
    out["scaleac_state Humanoid N=10, non-finite check (per env step)"] = count(
        non_finite_check(scaleac_state, agent, stats))
    # the op count does not depend on the batch size
    args = scaleac_pixel.resolve(scaleac_pixel.Args(batch_size=32))
    agent = scaleac_pixel.VisualScaleAC((9, 84, 84), 6, args, CPU)
    rb = scaleac_pixel.FrameReplayBuffer(500, (3, 84, 84), 6, 3, 3, 0.99, CPU)
    rng = np.random.default_rng(0)
    rb.add_first(rng.integers(0, 256, (3, 84, 84), dtype=np.uint8))
    for _ in range(300):
        rb.add(rng.uniform(-1, 1, 6), rng.standard_normal(), False, False, rng.integers(0, 256, (3, 84, 84), np.uint8))
    update = scaleac_pixel.make_update_step(agent, rb, args)
    out["scaleac_pixel N=10, critic + actor update"] = count(lambda: update(True))
    return out


def main():
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}: aten ops per update (a dispatch mode on CPU); kernels = ops less views")
    print(f"{'':62s} {'ops':>5s} {'kernels':>8s}   most frequent kernels")
    for name, ops in rows().items():
        kernels = collections.Counter({k: v for k, v in ops.items() if k not in VIEW_OPS})
        top = ", ".join(f"{k} {v}" for k, v in kernels.most_common(5))
        print(f"{name:62s} {sum(ops.values()):5d} {sum(kernels.values()):8d}   ({top})")


if __name__ == "__main__":
    main()
