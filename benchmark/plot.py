"""The paper's kinds of figures from many runs, and the plotted numbers as a Markdown table.

    # return and critic dormant ratio against env steps, one line per method (Figures 1-4, 6)
    python benchmark/plot.py benchmark/results/fig1_cpu --kind curves --metric eval/episodic_return dormant/critic \\
        --label replay_ratio --out docs/figures/fig1_cpu --table-steps 10000 20000
    # final return against replay ratio (Figure 5), ablation bars (Figure 6), sensitivity (Appendix F)
    python benchmark/plot.py DIR --kind final-vs-rr --metric eval/episodic_return --out docs/figures/fig5
    python benchmark/plot.py DIR --kind ablation --metric eval/episodic_return --out docs/figures/fig6
    python benchmark/plot.py DIR --kind sensitivity --metric eval/episodic_return --out docs/figures/alpha
    # our runs over a peer's published per-seed curves (dashed), up to the steps our runs reach
    python benchmark/plot.py DIR --reference benchmark/reference/sr_sac_authors_cheetah-run.csv --max-step 40000 --out F
    # a paper figure from its grid's output: only that grid's runs, the figure's panels, a 95% CI band
    python benchmark/plot.py /scratch/me/paper_fig2 --grid benchmark/sweeps/paper_fig2.json --out figures/paper_fig2

Each run is a directory with `run.json` (written by benchmark/sweep.py: method, env, replay ratio,
seed, variant, commit, machine), `config.json` (written by the script: every flag and the suite
defaults it resolved; `--label actor_q` tells curves apart by one of them) and either `scalars.csv`
or TensorBoard event files (read with tbparse). A run started by hand has no `run.json`: its
`config.json` says what it is, else its CleanRL run name `{env_id}__{exp_name}__{seed}__{time}`
(a run of another codebase that logs `charts/episodic_return`), else `--method` / `--env-id`. Runs are grouped by env id and a label (method, and
replay ratio or variant where these vary). A curve is the mean over seeds. Its band is, by default,
the seeds' range with each seed drawn as a thin line (with 2-5 seeds a bootstrap "95% interval" of
the mean is about that range and would promise a coverage it does not have); `--band ci95`, the
default with `--grid` (6 seeds, the paper's shaded 95% intervals), is the percentile bootstrap
interval of the mean over seeds. With `--aggregate iqm` several tasks are pooled into the
interquartile mean with rliable's stratified bootstrap intervals (scores normalised per task by the
best group mean at that step).
Figures are written as PNG and PDF, with the runs' commits, machines and seeds in the PNG's
metadata and in `{out}.json`.
"""
import argparse
import glob
import json
import os
import sys
from collections import defaultdict
from typing import Optional

import numpy as np

BOOTSTRAP_SAMPLES = 2000
CONFIDENCE = 0.95


# ---------------------------------------------------------------------------------------------
# Reading runs
# ---------------------------------------------------------------------------------------------
UNKNOWN_RATIO = float("nan")  # one object, so that a set of unknown ratios has one member
RUN_MARKERS = ("run.json", "config.json", "events.out.tfevents.*")  # a sweep's run, a script's, any TensorBoard run


def find_runs(paths: list) -> list:
    """Every run directory under the given paths: one holding run.json (benchmark/sweep.py's), config.json
    (a script's, started by hand) or TensorBoard event files (any codebase that logs CleanRL's tags). W&B's
    own copies of the event files (a wandb/ folder) are not runs of their own."""
    found = set()
    for path in paths:
        for marker in RUN_MARKERS:
            for hit in glob.glob(os.path.join(path, "**", marker), recursive=True):
                run_dir = os.path.dirname(os.path.abspath(hit))
                if "wandb" not in run_dir.split(os.sep):
                    found.add(run_dir)
    return sorted(found)


def run_info(run_dir: str, config: dict, given: dict) -> dict:
    """What a sweep's run.json says of a run (method, env id, replay ratio, seed), for one started by hand:
    from its config.json (its exp_name, one per algorithm), else from CleanRL's run directory name
    {env_id}__{exp_name}__{seed}__{unix time}, else from plot.py's --method / --env-id (`given`)."""
    settings = {**config.get("flags", {}), **config.get("resolved", {})}
    parts = os.path.basename(run_dir).split("__")
    named = dict(zip(("env_id", "method", "seed"), parts)) if len(parts) >= 3 else {}
    method = settings.get("exp_name") or settings.get("method") or named.get("method") or given.get("method")
    env_id = settings.get("env_id") or named.get("env_id") or given.get("env_id")
    if not (method and env_id):
        missing = " and ".join(flag for flag, value in (("--method", method), ("--env-id", env_id)) if not value)
        raise ValueError(f"{run_dir}: no run.json, config.json or CleanRL run name says its "
                         f"{missing.replace('--', '').replace('-', ' ')}: give {missing}")
    seed = str(settings.get("seed", named.get("seed", "0")))
    ratio = settings.get("replay_ratio", given.get("replay_ratio"))
    return {"method": method, "env_id": env_id, "seed": int(seed) if seed.isdigit() else 0, "variant": "",
            "replay_ratio": float(ratio) if ratio is not None else UNKNOWN_RATIO,
            "commit": config.get("commit") or "unknown", "machine": config.get("device") or "unknown",
            "command": "started by hand (no run.json)"}


def read_scalars(run_dir: str) -> dict:
    """{tag: (steps, values)}, from scalars.csv when there is one, else the event files (tbparse)."""
    csv = os.path.join(run_dir, "scalars.csv")
    if os.path.exists(csv):
        import pandas as pd

        frame = pd.read_csv(csv)
    else:
        from tbparse import SummaryReader

        frame = SummaryReader(run_dir, pivot=False).scalars
    out = {}
    for tag, rows in frame.groupby("tag", sort=False):
        rows = rows.drop_duplicates("step", keep="last").sort_values("step")
        out[tag] = (rows["step"].to_numpy(np.int64), rows["value"].to_numpy(np.float64))
    return out


def load_runs(paths: list, given: Optional[dict] = None) -> list:
    """The runs under `paths`: a sweep's finished runs, and runs started by hand (run_info says what they are).
    A run without run.json beside a sibling that has one is a sweep's run in its first minute: not yet a run."""
    runs, found = [], find_runs(paths)
    in_a_sweep = {os.path.dirname(d) for d in found if os.path.exists(os.path.join(d, "run.json"))}
    for run_dir in found:
        if os.path.dirname(run_dir) in in_a_sweep and not os.path.exists(os.path.join(run_dir, "run.json")):
            continue
        config_path = os.path.join(run_dir, "config.json")  # written by the scripts: every flag, resolved
        config = json.load(open(config_path)) if os.path.exists(config_path) else {}
        if os.path.exists(os.path.join(run_dir, "run.json")):
            with open(os.path.join(run_dir, "run.json")) as f:
                info = json.load(f)
            if not info.get("finished", True):
                continue
        else:
            info = run_info(run_dir, config, given or {})
        runs.append({**info, "dir": run_dir, "config": config, "scalars": read_scalars(run_dir)})
    # curves and table columns in a stable order: by task, method, replay ratio, variant, seed
    return sorted(runs, key=lambda r: (r["env_id"], r["method"], r["replay_ratio"], r.get("variant", ""), r["seed"]))


def load_reference(path: str) -> list:
    """Published per-seed curves as runs: a CSV with columns method, env_id, replay_ratio (may be
    empty), seed, step and one column per metric tag (e.g. eval/episodic_return)."""
    import pandas as pd

    frame = pd.read_csv(path)
    tags = [c for c in frame.columns if c not in ("method", "env_id", "replay_ratio", "seed", "step")]
    runs = []
    for (method, env_id, seed), rows in frame.groupby(["method", "env_id", "seed"], sort=False):
        rows = rows.sort_values("step")
        ratio = rows["replay_ratio"].iloc[0]
        runs.append({"method": method, "env_id": env_id, "seed": int(seed), "variant": "", "reference": path,
                     "replay_ratio": float(ratio) if pd.notna(ratio) else float("nan"),
                     "scalars": {tag: (rows["step"].to_numpy(np.int64), rows[tag].to_numpy(np.float64))
                                 for tag in tags}})
    return runs


def up_to(runs: list, max_step: int) -> list:
    """The runs with every curve cut at max_step."""
    return [{**r, "scalars": {tag: (s[s <= max_step], v[s <= max_step]) for tag, (s, v) in r["scalars"].items()}}
            for r in runs]


FIXED_LABELS = ("method", "replay_ratio", "variant", "all")


def setting(run: dict, name: str):
    """A run's value of a flag from its config.json, resolved (after the suite defaults) where the
    script resolved it: `actor_q` is `mean`, not `auto`. None for a run without config.json."""
    config = run.get("config") or {}
    return config.get("resolved", {}).get(name, config.get("flags", {}).get(name))


def label_of(run: dict, by: str) -> str:
    if run.get("reference"):  # a published curve: its method, and its replay ratio where the source gives one
        ratio = run["replay_ratio"]
        return run["method"] + (f" RR {ratio:g}" if ratio == ratio else "")
    if by == "method":
        return run["method"]
    if by == "replay_ratio":
        ratio = run["replay_ratio"]
        return f"{run['method']} RR {ratio:g}" if ratio == ratio else run["method"]  # NaN: a run that does not say
    if by == "variant":
        return f"{run['method']} {run.get('variant') or 'default'}"
    if by not in FIXED_LABELS:  # a flag of the runs' config.json
        return f"{run['method']} {by}={setting(run, by)}"
    return f"{run['method']} RR {run['replay_ratio']:g}" + (f" {run['variant']}" if run.get("variant") else "")


def default_label(runs: list) -> str:
    ratios = {r["replay_ratio"] for r in runs}
    variants = {r.get("variant", "") for r in runs}
    if len(ratios) > 1 and len(variants) > 1:
        return "all"
    return "replay_ratio" if len(ratios) > 1 else ("variant" if len(variants) > 1 else "method")


def group(runs: list, by: str) -> dict:
    """{(env_id, label): [run, ...]} in first-seen order."""
    groups = defaultdict(list)
    for run in runs:
        groups[(run["env_id"], label_of(run, by))].append(run)
    return dict(groups)


def aligned(runs: list, metric: str):
    """(steps, values [seeds, steps]) on the steps every run of the group logged."""
    series = [r["scalars"][metric] for r in runs if metric in r["scalars"]]
    if not series:
        return np.zeros(0, np.int64), np.zeros((0, 0))
    steps = series[0][0]
    for s, _ in series[1:]:
        steps = np.intersect1d(steps, s)
    values = np.stack([v[np.searchsorted(s, steps)] for s, v in series])
    return steps, values


# ---------------------------------------------------------------------------------------------
# Statistics
# ---------------------------------------------------------------------------------------------
def mean_and_range(values: np.ndarray):
    """Mean over seeds (axis 0) and the seeds' minimum and maximum, per column."""
    values = np.atleast_2d(values)
    return values.mean(axis=0), values.min(axis=0), values.max(axis=0)


def mean_and_ci(values: np.ndarray, seed: int = 0):
    """Mean over seeds (axis 0) and its 95% percentile-bootstrap interval (the seeds resampled with
    replacement BOOTSTRAP_SAMPLES times, a fixed generator), per column: the paper's shaded 95% CI."""
    values = np.atleast_2d(values)
    picks = np.random.default_rng(seed).integers(0, values.shape[0], (BOOTSTRAP_SAMPLES, values.shape[0]))
    means = values[picks].mean(axis=1)  # [samples, columns]
    tail = (1 - CONFIDENCE) / 2 * 100
    return values.mean(axis=0), np.percentile(means, tail, axis=0), np.percentile(means, 100 - tail, axis=0)


BANDS = {"range": mean_and_range, "ci95": mean_and_ci}
BAND_NAMES = {"range": "seeds' min, max", "ci95": "95% bootstrap CI of the mean over seeds"}


def iqm_and_ci(score_matrix: np.ndarray, seed: int = 0):
    """IQM over runs x tasks with rliable's stratified bootstrap interval."""
    from rliable import library as rly
    from rliable import metrics

    np.random.seed(seed)  # rliable draws from NumPy's global generator
    point, interval = rly.get_interval_estimates({"g": score_matrix}, lambda x: np.array([metrics.aggregate_iqm(x)]),
                                                 reps=BOOTSTRAP_SAMPLES, confidence_interval_size=CONFIDENCE)
    return float(point["g"][0]), float(interval["g"][0, 0]), float(interval["g"][1, 0])


# ---------------------------------------------------------------------------------------------
# Figures
# ---------------------------------------------------------------------------------------------
def grid_runs(path: str, runs: list):
    """The runs of a sweep grid (by run name), its tasks in the grid's order; its `plot` entry."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import sweep

    with open(path) as f:
        grid = json.load(f)
    points = sweep.expand_grid(grid)
    labels = {p.name: p.label for p in points}  # a run shared with another grid is labelled as this grid's variant
    tasks, methods = list(dict.fromkeys(p.env_id for p in points)), list(dict.fromkeys(p.method for p in points))
    mine = sorted(({**r, "variant": labels[os.path.basename(r["dir"])]} for r in runs
                   if os.path.basename(r["dir"]) in labels),
                  key=lambda r: (tasks.index(r["env_id"]), methods.index(r["method"])))  # panels, legends as the grid
    seen = [os.path.basename(r["dir"]) for r in mine]
    twice = sorted({name for name in seen if seen.count(name) > 1})
    if twice:  # two sweep folders under the paths: their seeds would count twice
        raise ValueError(f"--grid: {len(twice)} runs found twice under the paths (e.g. {twice[0]}): "
                         "give one sweep folder")
    return mine, grid.get("plot", {}), {"path": path, "points": len(points), "found": len(mine)}


def provenance(runs: list) -> dict:
    return {"runs": len(runs),
            "commits": sorted({r.get("commit", "unknown") for r in runs}),
            "machines": sorted({r.get("machine", "unknown") for r in runs}),
            "seeds": sorted({int(r["seed"]) for r in runs}),
            "commands": sorted({r.get('first_command', r.get('command', '')) for r in runs}),
            # what the suite defaults resolved to (config.json; runs from before it have none)
            "resolved": {name: sorted({str(setting(r, name)) for r in runs if r.get("config")})
                         for name in sorted({k for r in runs for k in (r.get("config") or {}).get("resolved", {})})},
            "runs_without_config": sum(not r.get("config") for r in runs)}


def save(fig, out: str, meta: dict, command: str) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    text = json.dumps({**meta, "plot_command": command})
    fig.savefig(f"{out}.png", dpi=120, bbox_inches="tight", metadata={"Description": text})
    fig.savefig(f"{out}.pdf", bbox_inches="tight", metadata={"Subject": text[:2000]})
    with open(f"{out}.json", "w") as f:
        json.dump({**meta, "plot_command": command}, f, indent=1)
    print(f"wrote {out}.png, {out}.pdf, {out}.json")


def plot_curves(runs: list, metrics_: list, by: str, aggregate: str, band: str = "range", columns=None,
                x_label: str = "env steps", names=None):
    """One panel per (metric, task): each metric's tasks `columns` to a row (default: all in one);
    `names` renames curves (a grid's legend); a curve has one colour in every panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = {(env, (names or {}).get(label, label)): members for (env, label), members in group(runs, by).items()}
    reference_labels = {label for (_, label), members in groups.items() if members[0].get("reference")}
    colours = {label: f"C{i % 10}" for i, label in enumerate(dict.fromkeys(label for _, label in groups))}
    envs = ["all tasks (IQM)"] if aggregate == "iqm" else list(dict.fromkeys(env for env, _ in groups))
    columns = min(columns or len(envs), len(envs))
    rows_per_metric = -(-len(envs) // columns)
    rows = rows_per_metric * len(metrics_)
    fig, axes = plt.subplots(rows, columns, figsize=(4.5 * columns, 3.2 * rows), squeeze=False)
    panels = {(metric, env): axes[m * rows_per_metric + e // columns][e % columns]
              for m, metric in enumerate(metrics_) for e, env in enumerate(envs)}
    plotted = {}
    for metric in metrics_:
        if aggregate == "iqm":
            for label in dict.fromkeys(lbl for _, lbl in groups):
                steps, mean, low, high = aggregate_curve(groups, label, metric)
                plotted[(metric, envs[0], label)] = (steps, mean, low, high, None, None)
        else:
            for (env, label), members in groups.items():
                steps, values = aligned(members, metric)
                if steps.size:
                    plotted[(metric, env, label)] = (steps, *BANDS[band](values), values.shape[0], values)
    for ax in axes.flat:
        ax.set_visible(any(ax is used for used in panels.values()))
    for (metric, env), ax in panels.items():
        for (m, e, label), (steps, mean, low, high, n, seeds) in plotted.items():
            if m == metric and e == env:
                style = "--" if label in reference_labels else "-"
                line, = ax.plot(steps, mean, label=label if n is None else f"{label} (n={n})", linestyle=style,
                                color=colours[label])
                ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.15, linewidth=0)
                for seed_values in seeds if seeds is not None and band == "range" else []:
                    ax.plot(steps, seed_values, color=line.get_color(), linestyle=style, linewidth=0.6, alpha=0.5)
        ax.set_title(env)
        ax.set_xlabel(x_label)
        ax.xaxis.set_major_formatter(plt.FuncFormatter(lambda x, _: f"{x / 1000:g}k"))
        ax.set_ylabel(metric)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig, plotted


def aggregate_curve(groups: dict, label: str, metric: str):
    """IQM over (seeds x tasks) at each step the group's tasks share, scores normalised per task by
    the best group mean there."""
    per_env = {env: aligned(members, metric) for (env, lbl), members in groups.items() if lbl == label}
    steps = None
    for s, _ in per_env.values():
        steps = s if steps is None else np.intersect1d(steps, s)
    best = {}
    for (env, lbl), members in groups.items():
        s, v = aligned(members, metric)
        if s.size:
            best[env] = np.maximum(best.get(env, -np.inf), np.abs(v.mean(axis=0)[np.searchsorted(s, steps)]).max())
    seeds = min(v.shape[0] for _, v in per_env.values())
    mean, low, high = [], [], []
    for step in steps:
        matrix = np.stack([v[:seeds, np.searchsorted(s, step)] / max(best[env], 1e-12)
                           for env, (s, v) in per_env.items()], axis=1)  # [runs, tasks]
        point, lo, hi = iqm_and_ci(matrix)
        mean.append(point), low.append(lo), high.append(hi)
    return steps, np.array(mean), np.array(low), np.array(high)


def final_values(members: list, metric: str, last: int):
    """Per seed: the mean of the metric's last `last` logged points (on the common steps)."""
    steps, values = aligned(members, metric)
    return values[:, -last:].mean(axis=1), (int(steps[-1]) if steps.size else 0)


def plot_final(runs: list, metric: str, kind: str, last: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = list(dict.fromkeys(r["env_id"] for r in runs))
    fig, axes = plt.subplots(1, len(envs), figsize=(4.5 * len(envs), 3.2), squeeze=False)
    table = {}
    for col, env in enumerate(envs):
        ax = axes[0][col]
        env_runs = [r for r in runs if r["env_id"] == env]
        if kind == "final-vs-rr":
            for method in dict.fromkeys(r["method"] for r in env_runs):
                ratios = sorted({r["replay_ratio"] for r in env_runs if r["method"] == method})
                stats = []
                for ratio in ratios:
                    members = [r for r in env_runs if r["method"] == method and r["replay_ratio"] == ratio]
                    finals, step = final_values(members, metric, last)
                    mean, low, high = (float(x[0]) for x in mean_and_range(finals[:, None]))
                    stats.append((mean, low, high))
                    table[(env, f"{method} RR {ratio:g}")] = (mean, low, high, len(finals), step)
                mean, low, high = (np.array(x) for x in zip(*stats))
                ax.errorbar(ratios, mean, yerr=[mean - low, high - mean], marker="o", capsize=3, label=method)
            ax.set_xscale("log", base=2)
            ax.set_xlabel("replay ratio")
        else:
            by = "method" if kind == "ablation" else "variant"
            labels, stats = [], []
            for (e, label), members in group(env_runs, by).items():
                finals, step = final_values(members, metric, last)
                mean, low, high = (float(x[0]) for x in mean_and_range(finals[:, None]))
                labels.append(label), stats.append((mean, low, high))
                table[(env, label)] = (mean, low, high, len(finals), step)
            mean, low, high = (np.array(x) for x in zip(*stats))
            ax.bar(range(len(labels)), mean, yerr=[mean - low, high - mean], capsize=3)
            ax.set_xticks(range(len(labels)), labels, rotation=30, ha="right", fontsize=8)
        ax.set_title(env)
        ax.set_ylabel(f"{metric} (last {last} points)")
        ax.grid(alpha=0.3)
        if kind == "final-vs-rr":
            ax.legend(fontsize=7)
    fig.tight_layout()
    return fig, table


# ---------------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------------
def fmt(mean, low, high, n) -> str:
    return f"{mean:.4g} [{low:.4g}, {high:.4g}] (n={n})" if n else f"{mean:.4g} [{low:.4g}, {high:.4g}]"


def curves_table(plotted: dict, metric: str, table_steps: list, band: str = "range", x_label: str = "env steps") -> str:
    envs = list(dict.fromkeys(e for m, e, _ in plotted if m == metric))
    labels = list(dict.fromkeys(lbl for m, _, lbl in plotted if m == metric))
    iqm = any(e[4] is None for e in plotted.values())  # --aggregate iqm: rliable's interval, not seeds
    band = "95% stratified bootstrap CI of the IQM" if iqm else BAND_NAMES[band]
    column = "step" if x_label == "env steps" else x_label  # Figure 7's x axis is frames
    lines = [f"**{metric}**: mean over seeds [{band}] at each {column}", "",
             f"| task | {column} | " + " | ".join(labels) + " |", "|---|---|" + "---|" * len(labels)]
    for env in envs:
        for step in table_steps:
            cells = []
            for label in labels:
                entry = plotted.get((metric, env, label))
                hit = None if entry is None else np.nonzero(entry[0] == step)[0]
                if entry is None or not hit.size:
                    cells.append("-")
                else:
                    i = hit[0]
                    cells.append(fmt(entry[1][i], entry[2][i], entry[3][i], entry[4]))
            lines.append(f"| {env} | {step} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def final_table(table: dict, metric: str, last: int) -> str:
    labels = list(dict.fromkeys(lbl for _, lbl in table))
    envs = list(dict.fromkeys(e for e, _ in table))
    lines = [f"**{metric}**, mean of the last {last} logged points per seed: mean over seeds [seeds' min, max]", "",
             "| task | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
    for env in envs:
        cells = [fmt(*table[(env, lbl)][:4]) + f" @ {table[(env, lbl)][4]}" if (env, lbl) in table else "-"
                 for lbl in labels]
        lines.append(f"| {env} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("paths", nargs="+", help="run directories, or folders holding them (searched recursively)")
    parser.add_argument("--kind", choices=["curves", "final-vs-rr", "ablation", "sensitivity"], default="curves")
    parser.add_argument("--grid", help="a benchmark/sweeps/paper_*.json grid: only its runs, in its figure's layout "
                                       "(its `plot` entry: metrics, label, columns (panels per row), x, names "
                                       "(legend names); a 95%% CI band)")
    parser.add_argument("--metric", nargs="+", help="TensorBoard tags (default: eval/episodic_return)")
    parser.add_argument("--band", choices=list(BANDS), help="range: the seeds' min to max (the default); ci95: a 95%% "
                                                             "bootstrap CI of the mean (the default with --grid)")
    parser.add_argument("--label", help="what tells the curves apart: method, replay_ratio, variant, all, or a flag "
                                        "of the runs' config.json, e.g. actor_q (default: whatever varies)")
    parser.add_argument("--methods", nargs="+", help="only these methods")
    parser.add_argument("--method", help="the method of runs that do not say (no run.json, config.json or CleanRL "
                                         "run name {env_id}__{exp_name}__{seed}__{time})")
    parser.add_argument("--env-id", help="the env id of runs that do not say (as --method)")
    parser.add_argument("--aggregate", choices=["none", "iqm"], default="none",
                        help="iqm: pool the tasks (rliable's stratified bootstrap)")
    parser.add_argument("--last", type=int, default=1, help="final value: mean of each run's last K logged points")
    parser.add_argument("--table-steps", nargs="+", type=int, default=[], help="steps of the Markdown table (curves)")
    parser.add_argument("--reference", nargs="+", default=[],
                        help="CSV files of published per-seed curves to draw beside the runs (dashed), e.g. "
                             "benchmark/reference/sr_sac_authors_cheetah-run.csv")
    parser.add_argument("--max-step", type=int, help="draw and tabulate env steps up to this one only")
    parser.add_argument("--out", required=True, help="output path without extension (.png, .pdf, .json are written)")
    args = parser.parse_args(argv)
    try:
        runs = load_runs(args.paths, {"method": args.method, "env_id": args.env_id})
    except ValueError as error:
        sys.exit(f"error: {error}")
    spec, grid_meta = {}, None
    if args.grid:
        try:
            runs, spec, grid_meta = grid_runs(args.grid, runs)
        except ValueError as error:
            sys.exit(f"error: {error}")
        print(f"grid {args.grid}: {grid_meta['found']} of its {grid_meta['points']} runs found finished")
    args.metric = args.metric or spec.get("metrics") or ["eval/episodic_return"]
    args.label = args.label or spec.get("label")
    args.band = args.band or ("ci95" if args.grid else "range")
    if args.methods:
        runs = [r for r in runs if r["method"] in args.methods]
    if not runs:
        sys.exit(f"error: no finished runs (a sweep's run.json, a script's config.json or TensorBoard event files) "
                 f"under {', '.join(args.paths)}")
    if args.label and args.label not in FIXED_LABELS and all(setting(r, args.label) is None for r in runs):
        sys.exit(f"error: --label must be one of {', '.join(FIXED_LABELS)} or a flag in the runs' config.json "
                 f"(got {args.label!r}, which no run's config.json has)")
    command = "python benchmark/plot.py " + " ".join(argv if argv is not None else sys.argv[1:])
    meta = provenance(runs)
    if grid_meta:
        meta["grid"] = grid_meta
    if args.reference:
        meta["references"] = args.reference
        runs = runs + [r for path in args.reference for r in load_reference(path)
                       if r["env_id"] in {run["env_id"] for run in runs}]
    if args.max_step is not None:
        runs = up_to(runs, args.max_step)
    if args.kind == "curves":
        fig, plotted = plot_curves(runs, args.metric, args.label or default_label(runs), args.aggregate, args.band,
                                   spec.get("columns"), spec.get("x", "env steps"), spec.get("names"))
        save(fig, args.out, meta, command)
        for metric in args.metric:
            steps = args.table_steps or sorted({int(s[-1]) for (m, _, _), (s, *_) in plotted.items() if m == metric})
            print(curves_table(plotted, metric, steps, args.band, spec.get("x", "env steps")))
            print()
    else:
        fig, table = plot_final(runs, args.metric[0], args.kind, args.last)
        save(fig, args.out, meta, command)
        print(final_table(table, args.metric[0], args.last))
    print(f"\nruns: {meta['runs']}; seeds: {meta['seeds']}; commits: {', '.join(meta['commits'])}; "
          f"machines: {'; '.join(meta['machines'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
