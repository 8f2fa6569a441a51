"""Is Shrink & Perturb still needed with a normalized critic? The small study of docs/plasticity.md: the
frozen-buffer demo (benchmark/shrink_perturb_small.py) on the 2 x 2 grid {plain, LayerNorm} critics x
{one S&P event at alpha 0.8, no event}, at a high and a low replay ratio, over seeds.

    python benchmark/critic_norm_small.py --workers 2 --results benchmark/results/critic_norm_small.jsonl \\
        --out docs/figures/critic_norm_small > benchmark/results/critic_norm_small.txt

Each (replay ratio, critic norm, seed) is one job of the demo's `one_seed`: --steps env steps of
InvertedPendulum-v5 at that replay ratio without S&P (2 critics, RAS on), then from that agent a copy
with one S&P event on its critics (Eq. (7), alpha 0.8, ScaleAC's) and a copy without, each followed by
--after-updates gradient updates on the frozen replay with the same random numbers. At every reading:
the dormant ratio, every plasticity/* measure the scripts log, and the critics' TD error on the
measurement sample (from the replay) and on HELD_OUT_STEPS transitions of the trained policy that
never enter the replay.

Finished jobs are appended to --results as they end (one JSON line each) and skipped when the command
runs again, so a killed study goes on where it stopped; --report-only prints the tables and the figure
from what --results holds.

What it does not show: one small task, a frozen replay (no learning curve, no return), 2 critics of
ScaleAC's 10, one S&P event rather than one every T_R steps.
"""
import argparse
import json
import multiprocessing
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import shrink_perturb_small as demo  # noqa: E402

SHRINK_PERTURB_ALPHA = 0.8  # ScaleAC's alpha (Appendix C); 1.0 is the demo's "no event"
CELLS = [("none", "no event"), ("none", "S&P"), ("layer", "no event"), ("layer", "S&P")]
LABELS = {"none": "plain", "layer": "LayerNorm"}
# the measures the tables report, in order: (key in a reading, name, digits)
REPORTED = [("dormant", "critics' dormant ratio (tau 0.01)", 4),
            ("critic_srank", "critics' srank (delta 0.01), mean over critics", 1),
            ("critic_effective_rank", "critics' effective rank, mean over critics", 1),
            ("critic_feature_norm", "critics' penultimate feature norm, batch mean", 2),
            ("critic_weight_norm", "critics' weight norm, mean over critics", 2),
            ("critic_grad_to_weight_norm", "critics' last gradient norm / weight norm", 6),
            ("critic_relative_distance_to_init", "critics' ||phi - phi_0|| / ||phi_0||", 4),
            ("train_td_error", "critics' TD error (MSE) on the measurement sample, from the replay", 4),
            ("held_out_td_error", "critics' TD error (MSE) on held-out transitions", 4),
            # the actor: not touched by the event (S&P on the critics only), trained on against the critics after it
            ("actor_srank", "actor's srank (delta 0.01)", 1),
            ("actor_grad_to_weight_norm", "actor's last gradient norm / weight norm", 6),
            ("actor_relative_distance_to_init", "actor's ||theta - theta_0|| / ||theta_0||", 4)]
SUMMARY = [("dormant", 4), ("critic_srank", 1), ("critic_relative_distance_to_init", 2), ("train_td_error", 2),
           ("held_out_td_error", 2)]  # the last reading, S&P against no event
FIGURE = ["dormant", "critic_srank", "critic_feature_norm", "held_out_td_error"]


def job_key(steps: int, replay_ratio: int, norm: str, seed: int) -> str:
    return f"steps{steps}-rr{replay_ratio}-{norm}-seed{seed}"


def run_job(job: dict) -> dict:
    result = demo.one_seed(job)
    return {"key": job["key"], "replay_ratio": job["opts"]["replay_ratio"], "critic_norm": job["opts"]["critic_norm"],
            "steps": job["opts"]["steps"], **result}


def load(path: str) -> list:
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def event(alpha) -> str:
    return "no event" if float(alpha) == 1.0 else "S&P"


def readings(results: list, replay_ratio: int, norm: str, cell_event: str) -> list:
    """Each seed's readings of one cell: {point: {measure: value}}, points "before", "right after", n."""
    return [by_point for r in results if r["replay_ratio"] == replay_ratio and r["critic_norm"] == norm
            for alpha, by_point in r["alphas"].items() if event(alpha) == cell_event]


def cell_text(values: list, digits: int) -> str:
    return f"{statistics.mean(values):.{digits}f} [{min(values):.{digits}f}, {max(values):.{digits}f}]"


def report(results: list, ratios: list, out: str = None) -> None:
    seeds = sorted({r["seed"] for r in results})
    points = list(results[0]["alphas"][next(iter(results[0]["alphas"]))])
    print(json.dumps({"jobs": len(results), "seeds": seeds, "replay ratios": ratios,
                      "phase 1": f"{results[0]['steps']} env steps, no S&P, {demo.NUM_CRITICS} critics"}))
    for logged, name, digits in [("dormant/critic logged", "the critics' dormant ratio", 4),
                                 ("plasticity/critic_srank logged", "the critics' srank", 1)]:
        print(f"\nphase 1, {name} logged by the run every 500 env steps: mean over seeds [min, max]")
        steps = list(results[0][logged])
        print("| replay ratio | critics | " + " | ".join(steps) + " |\n|" + "---|" * (len(steps) + 2))
        for ratio in ratios:
            for norm in ("none", "layer"):
                runs = [r for r in results if r["replay_ratio"] == ratio and r["critic_norm"] == norm]
                if runs:
                    cells = [cell_text([r[logged][step] for r in runs], digits) for step in steps]
                    print(f"| {ratio} | {LABELS[norm]} | " + " | ".join(cells) + " |")
    last = points[-1]
    print(f"\n{last} updates after the event: S&P / no event, means over seeds (seeds where S&P is lower)")
    print("| replay ratio | critics | " + " | ".join(key for key, _ in SUMMARY) + " |\n|" + "---|" * (len(SUMMARY) + 2))
    for ratio in ratios:
        for norm in ("none", "layer"):
            sp, none = (readings(results, ratio, norm, cell_event) for cell_event in ("S&P", "no event"))
            if sp and none:
                cells = [f"{statistics.mean(a[last][key] for a in sp):.{digits}f} / "
                         f"{statistics.mean(b[last][key] for b in none):.{digits}f} "
                         f"({sum(a[last][key] < b[last][key] for a, b in zip(sp, none))} of {len(sp)})"
                         for key, digits in SUMMARY]
                print(f"| {ratio} | {LABELS[norm]} | " + " | ".join(cells) + " |")
    for key, name, digits in REPORTED:
        print(f"\n{name}: mean over seeds [min, max]; columns: before the event, right after, updates after")
        print("| replay ratio | critics | event | " + " | ".join(str(p) for p in points) + " |")
        print("|" + "---|" * (len(points) + 3))
        for ratio in ratios:
            for norm, cell_event in CELLS:
                runs = readings(results, ratio, norm, cell_event)
                if runs:
                    cells = [cell_text([run[p][key] for run in runs], digits) for p in points]
                    print(f"| {ratio} | {LABELS[norm]} | {cell_event} | " + " | ".join(cells) + " |")
    if out:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        after = [p for p in points if p != "before"]
        x = [0 if p == "right after" else int(p) for p in after]
        fig, axes = plt.subplots(len(ratios), len(FIGURE), figsize=(15, 3.3 * len(ratios)), constrained_layout=True,
                                 squeeze=False)
        for row, ratio in zip(axes, ratios):
            for ax, key in zip(row, FIGURE):
                for (norm, cell_event), style in zip(CELLS, ["C0--", "C0-", "C1--", "C1-"]):
                    runs = readings(results, ratio, norm, cell_event)
                    if not runs:
                        continue
                    per_seed = [[run[p][key] for p in after] for run in runs]
                    ax.plot(x, [statistics.mean(c) for c in zip(*per_seed)], style, marker="o", ms=3,
                            label=f"{LABELS[norm]}, {cell_event}")
                    ax.fill_between(x, [min(c) for c in zip(*per_seed)], [max(c) for c in zip(*per_seed)],
                                    color=style[:2], alpha=0.12)
                ax.set_title(f"replay ratio {ratio}: {key}", fontsize=9)
                ax.set_xlabel("updates after the event (0: right after)")
            row[0].legend(fontsize=7)
        fig.suptitle(f"one S&P event (alpha {SHRINK_PERTURB_ALPHA:g}) or none after {results[0]['steps']} env steps, "
                     f"{demo.NUM_CRITICS} critics, seeds {seeds}: mean and min-max", fontsize=9)
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        fig.savefig(f"{out}.png", dpi=100)
        print(f"\nwrote {out}.png")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=2000, help="env steps of phase 1 (1000 of them random)")
    parser.add_argument("--replay-ratios", type=int, nargs="+", default=[32, 2], help="a high and a low one")
    parser.add_argument("--after-updates", type=int, default=1600, help="updates after the event")
    parser.add_argument("--every", type=int, default=400, help="updates between two measurements after the event")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    parser.add_argument("--workers", type=int, default=1, help="jobs run at once, one torch thread each")
    parser.add_argument("--results", required=True, help="JSON lines: finished jobs are appended, and skipped on a rerun (a job is its --steps, ratio, "
                             "critic norm and seed: other --after-updates or --every need a file of their own)")
    parser.add_argument("--report-only", action="store_true", help="tables and figure from --results, no runs")
    parser.add_argument("--out", help="figure path without extension (.png)")
    args = parser.parse_args()
    done = {r["key"] for r in load(args.results)}
    jobs = [{"key": job_key(args.steps, ratio, norm, seed), "seed": seed,
             "opts": {"steps": args.steps, "replay_ratio": ratio, "critic_norm": norm, "all_measures": True,
                      "alphas": [SHRINK_PERTURB_ALPHA, 1.0], "after_updates": args.after_updates, "every": args.every}}
            for ratio in sorted(args.replay_ratios, reverse=True) for seed in args.seeds for norm in ("none", "layer")]
    todo = [] if args.report_only else [job for job in jobs if job["key"] not in done]
    if todo:
        with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
            for result in pool.imap_unordered(run_job, todo):
                with open(args.results, "a") as f:
                    f.write(json.dumps(result) + "\n")
                print(f"done {result['key']}", file=sys.stderr, flush=True)
    keys = {job["key"] for job in jobs}
    results = [r for r in load(args.results) if r["key"] in keys]
    report(results, sorted(args.replay_ratios, reverse=True), args.out)


if __name__ == "__main__":
    main()
