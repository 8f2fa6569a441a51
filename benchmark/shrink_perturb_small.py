"""The mechanism of Shrink & Perturb, shown small: critics driven dormant by a high replay ratio on
a small task, then one S&P event at several alphas, and the critics' dormant ratio before, right
after, and while training goes on (docs/learn.md quotes the output).

    python benchmark/shrink_perturb_small.py --out docs/figures/shrink_perturb_small \\
        > benchmark/results/shrink_perturb_small.txt

1. `scaleac_state.train` without S&P (`--no-shrink-perturb`, RAS on) on InvertedPendulum-v5 at
   replay ratio 32 for --steps env steps: the critics' dormant ratio grows.
2. From that agent, for each alpha: a copy, one S&P event on its critics and targets
   (`ScaleAC.shrink_perturb()` with `--shrink-perturb-networks critic`, Eq. 7), then --after-updates
   further gradient updates (`ScaleAC.update`) on the same replay, no new env steps, with the same
   random numbers for every alpha; alpha = 1 is no event. The dormant ratio (Eq. 5, tau = 0.01) is
   measured on one fixed replay sample throughout.
"""
import argparse
import contextlib
import copy
import io
import json
import os
import sys
import tempfile
from dataclasses import replace

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import torch  # noqa: E402
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402

import scaleac_state as sa  # noqa: E402


def trained(args, run_dir: str) -> dict:
    """`sa.train(args, run_dir)`, then what its run holds at the end (train returns only the stop
    signal): the agent, the buffer and the measurements' generator, and the resolved Args."""
    runs = []

    class Recorded(sa.Run):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            runs.append(self)

    original, sa.Run = sa.Run, Recorded
    try:
        sa.train(args, run_dir=run_dir)
    finally:
        sa.Run = original
    return {**runs[-1].state, "args": runs[-1].args}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=4000, help="env steps of phase 1 (1000 of them random)")
    parser.add_argument("--replay-ratio", type=int, default=32)
    parser.add_argument("--alphas", type=float, nargs="+", default=[0.0, 0.5, 0.8, 1.0])
    parser.add_argument("--after-updates", type=int, default=9600, help="updates after the event (300 env steps' worth)")
    parser.add_argument("--every", type=int, default=800, help="updates between two measurements after the event")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", help="figure path without extension (.png)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    run = sa.Args(env_id="InvertedPendulum-v5", total_timesteps=args.steps, learning_starts=1000,
                  replay_ratio=args.replay_ratio, num_critics=2, shrink_perturb=False, eval_interval=0,
                  dormant_interval=500, progress_bar=False, checkpoint_interval=0, seed=args.seed)
    with tempfile.TemporaryDirectory() as work, contextlib.redirect_stdout(io.StringIO()):
        out = trained(run, os.path.join(work, "run"))
        logged = EventAccumulator(os.path.join(work, "run"), size_guidance={"scalars": 0})
        logged.Reload()
    tau, actor_interval = run.dormant_tau, out["args"].policy_update_interval  # 0.01; MuJoCo's 20
    sample = out["buffer"].sample(run.dormant_batch_size, torch.Generator().manual_seed(0))  # one for every reading
    print(json.dumps({"phase 1": f"{args.steps} env steps at replay ratio {args.replay_ratio}, no S&P",
                      "dormant/critic logged every 500 steps": {e.step: round(e.value, 4)
                                                                for e in logged.Scalars("dormant/critic")},
                      "dormant/critic on the fixed sample": round(out["agent"].dormant(sample, tau)["dormant/critic"],
                                                                  4)}))
    curves = {}
    for alpha in args.alphas:
        agent = copy.deepcopy(out["agent"])
        agent.args = replace(agent.args, shrink_perturb_alpha=alpha, shrink_perturb_networks="critic")
        before = agent.dormant(sample, tau)["dormant/critic"]
        if alpha < 1.0:
            agent.shrink_perturb()  # Line 19, Eq. (7)
        readings = [(0, agent.dormant(sample, tau)["dormant/critic"])]
        torch.manual_seed(args.seed)  # the same minibatches and noise after every event
        for n in range(1, args.after_updates + 1):
            agent.update(out["buffer"], with_actor=n % actor_interval == 0)
            if n % args.every == 0:
                readings.append((n, agent.dormant(sample, tau)["dormant/critic"]))
        curves[alpha] = readings
        print(json.dumps({"alpha": alpha, "dormant/critic before": round(before, 4),
                          "right after": round(readings[0][1], 4),
                          "after updates": {n: round(v, 4) for n, v in readings[1:]}}))
    if args.out:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.2), constrained_layout=True)
        for alpha, readings in curves.items():
            ax.plot([n for n, _ in readings], [v for _, v in readings], marker="o", ms=3,
                    label="no event" if alpha == 1.0 else f"alpha = {alpha:g}")
        ax.set_xlabel("gradient updates after the event (same replay, no new env steps)")
        ax.set_ylabel(f"dormant/critic (tau = {tau:g})")
        ax.set_title(f"one S&P event after {args.steps} env steps at replay ratio {args.replay_ratio}", fontsize=9)
        ax.legend(fontsize=8)
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        fig.savefig(f"{args.out}.png", dpi=110)
        print(f"wrote {args.out}.png")


if __name__ == "__main__":
    main()
