"""Host reads on the training path, counted on CPU: a read of a tensor's value by Python (`.item()`,
`bool(t)`, `int(t)`, `float(t)`: aten's `_local_scalar_dense`) is a device synchronisation on CUDA.
None may happen inside an update, and at most one per env step outside them (the non-finite look
at the last update's losses) on a step that logs, measures, evaluates and checkpoints nothing."""
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from conftest import trained

import sac_rr
import scaleac_pixel as px
import scaleac_state as sa
from test_scaleac_pixel import tiny_args as pixel_args

HOST_READS = {torch.ops.aten._local_scalar_dense.default}
MAX_READS_PER_ENV_STEP = 1


class CountHostReads(TorchDispatchMode):
    """Counts host reads, those inside an update (while `in_update`) apart."""

    def __init__(self):
        super().__init__()
        self.outside, self.inside, self.in_update = 0, 0, False

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func in HOST_READS:
            if self.in_update:
                self.inside += 1
            else:
                self.outside += 1
        return func(*args, **(kwargs or {}))


def count_reads(module, args, monkeypatch) -> tuple:
    """(reads inside updates, [reads outside updates in each learning env step], updates made)."""
    counter, per_step, updates = CountHostReads(), [], []
    make_update_step = module.make_update_step

    def counted_make_update_step(*a, **k):
        step = make_update_step(*a, **k)

        def counted(with_actor):
            counter.in_update = True
            try:
                return step(with_actor)
            finally:
                counter.in_update = False
                updates.append(1)
        return counted

    original_make_env = module.make_env

    def make_env(*a, **k):  # the training env's step marks an env step's start
        env = original_make_env(*a, **k)
        step = env.step

        def counted_step(action):
            per_step.append(counter.outside)
            return step(action)
        env.step = counted_step
        return env

    monkeypatch.setattr(module, "make_update_step", counted_make_update_step)
    monkeypatch.setattr(module, "make_env", make_env)
    with counter:
        trained(module, args)
    learning = [b - a for a, b in zip(per_step, per_step[1:])][args.learning_starts:]
    return counter.inside, learning, len(updates)


QUIET = dict(eval_interval=0, dormant_interval=0, checkpoint_interval=0, progress_bar=False)


@pytest.mark.parametrize("module, args", [
    (sac_rr, lambda: sac_rr.Args(env_id="Hopper-v5", total_timesteps=60, learning_starts=30, batch_size=16,
                                 hidden_dim=16, replay_ratio=3, log_interval=1000, **QUIET)),
    (sa, lambda: sa.Args(env_id="Hopper-v5", total_timesteps=60, learning_starts=30, batch_size=16, hidden_dim=16,
                         replay_ratio=3, num_critics=4, shrink_perturb_interval=1000, log_interval=1000, **QUIET)),
    (px, lambda: pixel_args(total_timesteps=50, learning_starts=30, replay_ratio=2.0, log_interval=1000,
                            shrink_perturb_interval=1000, **QUIET)),
], ids=["sac_rr", "scaleac_state", "scaleac_pixel"])
def test_no_host_read_inside_an_update_and_at_most_one_per_env_step(module, args, monkeypatch):
    inside, per_step, updates = count_reads(module, args(), monkeypatch)
    assert updates > 0 and per_step
    assert inside == 0, f"{inside} host reads inside {updates} updates"
    assert max(per_step) <= MAX_READS_PER_ENV_STEP, per_step
