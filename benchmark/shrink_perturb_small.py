"""The mechanism of Shrink & Perturb, shown small and over seeds: critics trained at a high replay
ratio on a small task until part of them is dormant, then one S&P event at several alphas, and three
measures before, right after, and while training goes on (docs/learn.md quotes the output). Its
low-ratio control (benchmark/critic_norm_small.py, docs/plasticity.md) finds these critics as
dormant at replay ratio 2: on this task the dormancy comes with the first updates, not the ratio.

    python benchmark/shrink_perturb_small.py --workers 2 --out docs/figures/shrink_perturb_small \\
        > benchmark/results/shrink_perturb_small.txt

For each seed:
1. `scaleac_state.train` without S&P (`--no-shrink-perturb`, RAS on) on InvertedPendulum-v5 at
   replay ratio 32 for --steps env steps, with 2 critics (ScaleAC's default is 10): the critics'
   dormant ratio grows.
2. From that agent, for each alpha: a copy, one S&P event on its critics and targets
   (`ScaleAC.shrink_perturb()` with `--shrink-perturb-networks critic`, Eq. 7), then --after-updates
   further gradient updates (`ScaleAC.update`) on the same replay, no new env steps, with the same
   random numbers for every alpha; alpha = 1 is no event. On one fixed replay sample throughout:
   - the critics' dormant ratio (Eq. 5, tau = 0.01, all hidden units of both critics pooled);
   - the critics' distance to phi_0, ||phi - phi_0|| over all their parameters: Eq. (7) makes it
     exactly alpha times what it was, which the output checks;
   - the effective rank of the penultimate features (each critic's second hidden layer, 256 units,
     on the 256-sample batch), srank_delta of Kumar et al. (2021) with delta = 0.01: the fewest
     singular values that hold 99% of their sum, the mean over the critics.

`--critic-norm layer` runs the same with RLPD's LayerNorm critics (docs/plasticity.md).

What it does not show: one small task, a frozen replay (no new data after the event, so no learning
curve), 2 critics of ScaleAC's 10, and nothing about returns.
"""
import argparse
import contextlib
import copy
import io
import json
import multiprocessing
import os
import statistics
import sys
import tempfile
from dataclasses import replace

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import torch  # noqa: E402
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402

import scaleac_state as sa  # noqa: E402

SRANK_DELTA = sa.SRANK_DELTA  # Kumar et al. (2021)'s 0.01: the rank keeps 1 - delta of the singular values' sum
NUM_CRITICS = 2  # the demo's; ScaleAC's default is 10
HELD_OUT_STEPS = 1000  # env steps of held-out transitions (all_measures): the critics never train on them
HELD_OUT_SEED_OFFSET = 50_000  # the held-out episodes' env seed, away from training's and evaluation's
TD_NOISE_SEED = 1  # the fixed noise of a~' in the TD error's target, the same at every reading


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


def srank(features: torch.Tensor) -> float:
    """srank_delta of features [..., B, H] (Kumar et al. 2021; the script's `feature_ranks`, the tag
    plasticity/critic_srank): per leading index (one per critic), averaged."""
    return sa.feature_ranks(features)[0].mean().item()


def distance_to_initial(agent: "sa.ScaleAC") -> float:
    """||phi - phi_0||: the critics' parameters against those they were built with, all tensors together."""
    return torch.sqrt(sum(((p - p0).double() ** 2).sum() for p, p0 in
                          zip(agent.qf.parameters(), agent.initial_params["qf"]))).item()


@torch.no_grad()
def td_error(agent: "sa.ScaleAC", data: dict) -> float:
    """The critics' mean squared TD error on `data`: (Q_i(s, a) - y)^2 averaged over the critics and the
    transitions, y Eq. (9)'s target with every target critic in the min (all N = M = 2 here, so this is the
    target training regresses on) and a~' drawn with one fixed noise, so two readings differ only by the agent."""
    noise = torch.randn(data["actions"].shape, generator=torch.Generator().manual_seed(TD_NOISE_SEED))
    target = agent.critic_target(data, torch.arange(agent.args.num_critics), noise)
    return (agent.qf(data["obs"], data["actions"]) - target).pow(2).mean().item()


def held_out_transitions(agent: "sa.ScaleAC", seed: int) -> dict:
    """HELD_OUT_STEPS transitions of the trained policy (sampled actions, as in training) on episodes of
    their own, kept out of the replay: the TD error there is the critics' error on data they never fit."""
    env = sa.make_env("InvertedPendulum-v5", seed + HELD_OUT_SEED_OFFSET)
    buffer = sa.ReplayBuffer(HELD_OUT_STEPS, env.observation_space.shape[0], env.action_space.shape[0], "cpu")
    scale, bias = agent.actor.action_scale.numpy(), agent.actor.action_bias.numpy()
    obs, _ = env.reset(seed=seed + HELD_OUT_SEED_OFFSET)
    for _ in range(HELD_OUT_STEPS):
        action = agent.actor.act(obs)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buffer.add(obs, (action - bias) / scale, reward, next_obs, terminated)
        obs = env.reset()[0] if terminated or truncated else next_obs
    env.close()
    return buffer.gather(torch.arange(HELD_OUT_STEPS))


@torch.no_grad()
def measures(agent: "sa.ScaleAC", sample: dict, tau: float, held_out: dict = None) -> dict:
    """The three readings; with `held_out` also every plasticity/* measure the scripts log (the critics'
    and the actor's, on the same sample) and the TD error on the sample and on the held-out transitions."""
    penultimate = agent.qf.hidden_activations(sample["obs"], sample["actions"])[-1]  # [N, B, H]
    out = {"dormant": agent.dormant(sample, tau)["dormant/critic"], "distance": distance_to_initial(agent),
           "srank": srank(penultimate)}
    if held_out is not None:
        out.update({key.split("/", 1)[1]: float(value) for key, value in agent.plasticity(sample).items()})
        out.update(train_td_error=td_error(agent, sample), held_out_td_error=td_error(agent, held_out))
    return out


def copy_agent(agent: "sa.ScaleAC") -> "sa.ScaleAC":
    """A deep copy with the last update's gradients (deepcopy leaves a Parameter's .grad behind), so the
    gradient norms read before the event are phase 1's last; every update sets them anew."""
    copied = copy.deepcopy(agent)
    for network in ("qf", "actor"):
        for mine, theirs in zip(getattr(copied, network).parameters(), getattr(agent, network).parameters()):
            mine.grad = None if theirs.grad is None else theirs.grad.clone()
    return copied


def one_seed(job: dict) -> dict:
    """Phase 1 and every alpha's event and updates for one seed; all readings, no printing."""
    torch.set_num_threads(1)
    seed, opts = job["seed"], job["opts"]
    run = sa.Args(env_id="InvertedPendulum-v5", total_timesteps=opts["steps"], learning_starts=1000,
                  replay_ratio=opts["replay_ratio"], num_critics=NUM_CRITICS, shrink_perturb=False,
                  critic_norm=opts["critic_norm"],
                  eval_interval=0, dormant_interval=500, progress_bar=False, checkpoint_interval=0, seed=seed)
    with tempfile.TemporaryDirectory() as work, contextlib.redirect_stdout(io.StringIO()):
        out = trained(run, os.path.join(work, "run"))
        logged = EventAccumulator(os.path.join(work, "run"), size_guidance={"scalars": 0})
        logged.Reload()
    tau, actor_interval = run.dormant_tau, out["args"].policy_update_interval  # 0.01; MuJoCo's 20
    sample = out["buffer"].sample(run.dormant_batch_size, torch.Generator().manual_seed(0))  # one for every reading
    result = {"seed": seed, "alphas": {},
              "dormant/critic logged": {e.step: round(e.value, 4) for e in logged.Scalars("dormant/critic")}}
    held_out = None
    if opts.get("all_measures"):
        held_out = held_out_transitions(out["agent"], seed)
        result["plasticity/critic_srank logged"] = {e.step: e.value for e in logged.Scalars("plasticity/critic_srank")}
    for alpha in opts["alphas"]:
        agent = copy_agent(out["agent"])
        agent.args = replace(agent.args, shrink_perturb_alpha=alpha, shrink_perturb_networks="critic")
        readings = {"before": measures(agent, sample, tau, held_out)}
        if alpha < 1.0:
            agent.shrink_perturb()  # Line 19, Eq. (7)
        readings["right after"] = measures(agent, sample, tau, held_out)
        torch.manual_seed(seed)  # the same minibatches and noise after every event
        for n in range(1, opts["after_updates"] + 1):
            agent.update(out["buffer"], with_actor=n % actor_interval == 0)
            if n % opts["every"] == 0:
                readings[n] = measures(agent, sample, tau, held_out)
        result["alphas"][alpha] = readings
    return result


def label(alpha: float) -> str:
    return "no event" if alpha == 1.0 else f"alpha {alpha:g}"


def summary_table(results: list, measure: str, digits: int) -> str:
    """One row per alpha: the mean over seeds and [min, max] at every reading."""
    points = list(results[0]["alphas"][next(iter(results[0]["alphas"]))])
    head = "| alpha | " + " | ".join(str(p) for p in points) + " |"
    rows = [head, "|" + "---|" * (len(points) + 1)]
    for alpha in results[0]["alphas"]:
        cells = []
        for p in points:
            values = [r["alphas"][alpha][p][measure] for r in results]
            cells.append(f"{statistics.mean(values):.{digits}f} [{min(values):.{digits}f}, {max(values):.{digits}f}]")
        rows.append(f"| {label(alpha)} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=4000, help="env steps of phase 1 (1000 of them random)")
    parser.add_argument("--replay-ratio", type=int, default=32)
    parser.add_argument("--critic-norm", choices=["none", "layer"], default="none",
                        help="the critics' hidden layers (scaleac_state.py --critic-norm; layer: RLPD's LayerNorm)")
    parser.add_argument("--alphas", type=float, nargs="+", default=[0.8, 0.5, 0.0, 1.0], help="1 is no event")
    parser.add_argument("--after-updates", type=int, default=1600, help="updates after the event")
    parser.add_argument("--every", type=int, default=800, help="updates between two measurements after the event")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    parser.add_argument("--workers", type=int, default=1, help="seeds run at once, one torch thread each")
    parser.add_argument("--out", help="figure path without extension (.png)")
    args = parser.parse_args()
    opts = {"steps": args.steps, "replay_ratio": args.replay_ratio, "critic_norm": args.critic_norm,
            "alphas": args.alphas, "after_updates": args.after_updates, "every": args.every}
    jobs = [{"seed": seed, "opts": opts} for seed in args.seeds]
    if args.workers > 1:
        with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
            results = pool.map(one_seed, jobs)
    else:
        results = [one_seed(job) for job in jobs]
    norm = "" if args.critic_norm == "none" else f", --critic-norm {args.critic_norm}"
    print(json.dumps({"phase 1": f"{args.steps} env steps at replay ratio {args.replay_ratio}, no S&P, "
                                 f"{NUM_CRITICS} critics{norm}", "seeds": args.seeds}))
    for r in results:
        print(json.dumps({"seed": r["seed"], "dormant/critic logged every 500 steps": r["dormant/critic logged"]}))
        for alpha, readings in r["alphas"].items():
            print(json.dumps({"seed": r["seed"], "alpha": alpha,
                              **{str(p): {k: round(v, 6 if k == "distance" else 4) for k, v in m.items()}
                                 for p, m in readings.items()}}))
    # Eq. (7) scales phi - phi_0 by alpha: the distance right after over the distance before is alpha
    worst = max(abs(r["alphas"][a]["right after"]["distance"] / r["alphas"][a]["before"]["distance"] - a)
                for r in results for a in r["alphas"])
    print(f"\ndistance to phi_0 right after / before, largest |ratio - alpha| over seeds and alphas: {worst:.2e}")
    for measure, name, digits in [("dormant", "critics' dormant ratio (tau 0.01)", 4),
                                  ("srank", f"srank of the penultimate features (delta {SRANK_DELTA:g}), "
                                            "mean over critics", 1),
                                  ("distance", "||phi - phi_0||", 3)]:
        print(f"\n{name}: mean over seeds {args.seeds} [min, max]; columns: before, right after, updates after")
        print(summary_table(results, measure, digits))
    if args.out:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 3, figsize=(12, 3.4), constrained_layout=True)
        points = [p for p in results[0]["alphas"][args.alphas[0]] if p != "before"]
        x = [0 if p == "right after" else p for p in points]
        for ax, (measure, ylabel) in zip(axes, [("dormant", "dormant/critic (tau = 0.01)"),
                                                ("srank", f"srank (delta = {SRANK_DELTA:g})"),
                                                ("distance", "||phi - phi_0||")]):
            for alpha in args.alphas:
                per_seed = [[r["alphas"][alpha][p][measure] for p in points] for r in results]
                mean = [statistics.mean(col) for col in zip(*per_seed)]
                line, = ax.plot(x, mean, marker="o", ms=3, label=label(alpha))
                ax.fill_between(x, [min(c) for c in zip(*per_seed)], [max(c) for c in zip(*per_seed)],
                                color=line.get_color(), alpha=0.15)
            ax.set_xlabel("updates after the event (0: right after)")
            ax.set_ylabel(ylabel)
        axes[0].legend(fontsize=8)
        fig.suptitle(f"one S&P event after {args.steps} env steps at replay ratio {args.replay_ratio}, "
                     f"{NUM_CRITICS} critics, seeds {args.seeds}: mean and min-max", fontsize=9)
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        fig.savefig(f"{args.out}.png", dpi=110)
        print(f"wrote {args.out}.png")


if __name__ == "__main__":
    main()
