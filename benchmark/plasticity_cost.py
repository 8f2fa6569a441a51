"""What the plasticity measures (issue 46) cost a run: one measurement (`agent.dormant` + `agent.plasticity`
on a --dormant-batch-size sample) against the updates made between two measurements at the default
--dormant-interval, at the paper's sizes (ScaleAC: N = 10 critics of 2 x 256, batch 256; SAC: 2 critics).
Medians of repeated timings, in one process on one machine; the fraction is the measurement's share of
the update time alone (the env steps and evaluations would make it smaller still).

    python benchmark/plasticity_cost.py [--repeats 15] [--num-threads 1]
"""
import argparse
import os
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import sac_rr  # noqa: E402
import scaleac_state  # noqa: E402

OBS_DIM, ACT_DIM = 67, 21  # DMC humanoid (Table 2): a hard task's sizes


def median_seconds(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def measure(module, make, extra: dict, repeats: int) -> dict:
    args = module.resolve(module.Args(env_id="humanoid-run", **extra), ACT_DIM)
    torch.manual_seed(0)
    agent = make(OBS_DIM, ACT_DIM, -np.ones(ACT_DIM), np.ones(ACT_DIM), args, torch.device("cpu"))
    rb = module.ReplayBuffer(20_000, OBS_DIM, ACT_DIM, torch.device("cpu"))
    rng = np.random.default_rng(0)
    for _ in range(20_000):
        rb.add(rng.standard_normal(OBS_DIM), rng.uniform(-1, 1, ACT_DIM), rng.standard_normal(),
               rng.standard_normal(OBS_DIM), False)
    update = median_seconds(lambda: agent.update(rb, with_actor=True), repeats)
    generator = torch.Generator().manual_seed(0)
    data = rb.sample(args.dormant_batch_size, generator)
    dormant = median_seconds(lambda: agent.dormant(data, args.dormant_tau), repeats)
    both = median_seconds(lambda: (agent.dormant(data, args.dormant_tau), agent.plasticity(data)), repeats)
    between = args.dormant_interval * args.replay_ratio  # updates between two measurements
    return {"update_s": update, "dormant_s": dormant, "measurement_s": both, "updates_between": between,
            "share": both / (between * update), "plasticity_share": (both - dormant) / (between * update)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--num-threads", type=int, default=1)
    opts = parser.parse_args()
    torch.set_num_threads(opts.num_threads)
    for name, module, make, extra in [("scaleac_state (N=10, RR 256)", scaleac_state, scaleac_state.ScaleAC, {}),
                                      ("sac_rr (N=2, RR 1)", sac_rr, sac_rr.SAC, {})]:
        out = measure(module, make, extra, opts.repeats)
        print(f"{name}: one update {out['update_s'] * 1e3:.2f} ms, one measurement {out['measurement_s'] * 1e3:.1f} ms "
              f"(the dormant ratio alone {out['dormant_s'] * 1e3:.1f} ms), {out['updates_between']:,} updates between "
              f"two at the default --dormant-interval: the measurement is {out['share']:.2e} of the update time, "
              f"the plasticity measures {out['plasticity_share']:.2e} (medians of {opts.repeats})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
