"""Grids of runs of the three scripts, on Slurm (submitit job arrays) or on this machine (submitit's
local executor, a bounded number of runs at a time).

    # every command of a grid, nothing run
    python benchmark/sweep.py --methods scaleac redq --env-ids Hopper-v5 --replay-ratios 8 32 --seeds 1 2 3 --dry-run
    # on this machine, two runs at a time, one torch thread each
    python benchmark/sweep.py --grid benchmark/sweeps/fig1_cpu.json --out benchmark/results/fig1_cpu --parallel 2
    # on Slurm, one job array
    python benchmark/sweep.py --grid my_grid.json --out /scratch/me/sweep --executor slurm --partition gpu --gpus 1

    # what a grid costs: its critic updates and hours at measured update rates, nothing run
    python benchmark/sweep.py --grid benchmark/sweeps/paper_fig2.json --cost
    # afterwards, the figure from the runs
    python benchmark/plot.py /scratch/me/sweep --grid my_grid.json --out figures/my_grid

What `--out` holds: `runs/<run name>/` for each run (the script's event file, config.json and
checkpoint.pt; scalars.csv and run.json from the sweep) and `submitit/<job id>/` for each job's
logs (stdout, stderr). Slurm's own options beyond the flags below: submitit writes the sbatch
script, and sbatch also reads its input environment variables (SBATCH_ACCOUNT, SBATCH_QOS, ...).

A grid file names methods, env_ids, replay_ratios, seeds, flags (every run's), env_flags (a task's
own, e.g. its length) and variants (an extra axis of labelled flags), or `parts`: sub-grids that
take what they do not give from the file, so that each method runs at its own ratios and tasks
(benchmark/sweeps/paper_*.json, one per figure of the paper). A grid point is (method, env id,
replay ratio, seed, variant). Its run directory is
`{out}/runs/{method}__{env}__rr{ratio}__s{seed}[__{variant}]` (the scripts' `--run-name`), so a
sweep started again skips the points that finished and resumes the others from their checkpoints.
A variant whose flags are the script's defaults (Appendix F's alpha0.8) is the run without it,
shared with the grids that have that run. A run directory whose config.json records other flags
than its point asks (a shrunk trial under the same `--out`) is refused, naming the flags.
A finished run gets two small files beside its event file and the script's own `config.json`
(every flag, the suite defaults it resolved, torch, the commit, what each resume changed):
`scalars.csv` (every logged scalar: tag, step, value) and `run.json` (the command, the commit, the
machine, the wall time of all its processes, added each minute while one runs, so a sweep that is
killed keeps what its runs took). The three are all `benchmark/plot.py` needs and all a results
folder keeps (.gitignore leaves out checkpoints and event files).

On Slurm, pre-emption and time limits are handled by submitit's checkpointing: Slurm's warning
signal (SIGUSR2, 300 s before the limit, sent to every process of the job step) reaches the script
itself as well as the job, which sends it SIGTERM; on either the script writes a checkpoint at the
end of its current env step and exits with 128 + the signal. The job is requeued, and the requeued
job resumes the run from that step.
"""
import argparse
import contextlib
import glob
import json
import os
import platform
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Optional

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# method name -> (script, flags): each method is its script's --method preset (the scripts' METHODS tables,
# the README's table; tests/test_sweep_plot.py checks these names are the scripts' own)
METHODS = {name: (script, ["--method", name]) for script, names in [
    ("sac_rr.py", ["sac", "sac-critic-rr", "sr-sac"]),
    ("scaleac_state.py", ["redq", "scaleac", "scaleac-no-sp", "scaleac-no-ras"]),
    ("scaleac_pixel.py", ["visual-scaleac", "drqv2", "adaptive-rr"])] for name in names}
CHECKPOINT_NAME = "checkpoint.pt"
SCALARS_NAME, RUN_INFO_NAME = "scalars.csv", "run.json"
RUN_INFO_INTERVAL_S = 60.0  # how often a running job adds its wall time to run.json
# the exits of a script stopped by pre-emption, Slurm's time-limit warning or Ctrl-C: it checkpointed
STOPPED_EXITS = {128 + signal.SIGTERM, 128 + signal.SIGUSR2, 128 + signal.SIGINT}
CHECKPOINT_WAIT_S = 300  # from SIGTERM to SIGKILL: a pixel checkpoint (replay included) is tens of GB
MAX_REQUEUES = 1000
GPU_PEAK_TAG = "charts/gpu_peak_memory_gib"  # the scripts log it on CUDA
FAILED_LOG_LINES = 15  # of a failed local run's log, printed with its name
MPS_CONTROL = "nvidia-cuda-mps-control"  # CUDA MPS's daemon control, where a node has it (--runs-per-gpu)
MPS_CONTROL_WAIT_S = 30  # for its start and its quit


@dataclass
class Point:
    """One run of the grid."""
    method: str
    env_id: str
    replay_ratio: float
    seed: int
    variant: str = ""
    variant_flags: list = field(default_factory=list)
    flags: list = field(default_factory=list)  # the grid's, the task's and the part's flags
    # the label of a variant whose flags are the script's defaults (Appendix F's alpha0.8): the point
    # is the run without the variant, shared with every grid that has it, and labelled so in plots
    default_variant: str = ""

    @property
    def name(self) -> str:
        name = f"{self.method}__{self.env_id}__rr{self.replay_ratio:g}__s{self.seed}"
        return f"{name}__{self.variant}" if self.variant else name

    @property
    def label(self) -> str:
        """The variant this point stands for in its grid (its plots' legend)."""
        return self.variant or self.default_variant

    @property
    def script(self) -> str:
        return METHODS[self.method][0]

    @property
    def wandb_tags(self) -> list:
        """A variant's W&B tags: its label (alpha0.5), or for the run without one every paper grid's default
        variant it stands for (alpha0.8, T_R2000, z0.8-1.2), so that each sweep's tag filter finds it."""
        if self.variant:
            return [self.variant]
        return sorted(set(default_variant_labels(self)) | {self.default_variant} - {""})

    def argv(self, threads: int, tags: bool = True) -> list:
        """The script's flags: the method's name as --exp-name (what openrlbenchmark and W&B group runs
        by), the method's flags, the grid point's, the grid's, then the variant's, and its W&B tags."""
        ratio = f"{self.replay_ratio:g}"
        if self.script != "scaleac_pixel.py":
            ratio = str(int(self.replay_ratio))
        argv = ["--exp-name", self.method, *METHODS[self.method][1], "--env-id", self.env_id, "--replay-ratio", ratio,
                "--seed", str(self.seed), *self.flags, *self.variant_flags, "--run-name", self.name,
                "--no-progress-bar"]
        if tags and self.wandb_tags:  # tags name a run, they change nothing it computes
            argv += ["--wandb-tags", ",".join(self.wandb_tags)]
        if threads:
            argv += ["--num-threads", str(threads)]
        return argv


GRID_KEYS = ("methods", "env_ids", "replay_ratios", "seeds", "flags", "env_flags", "variants", "extra_flags")
FILE_KEYS = ("about", "plot", "parts", "select")  # a grid file's other entries (select: the command line's)


def expand_grid(grid: dict) -> list:
    """Every point of a grid {methods, env_ids, replay_ratios, seeds, flags, env_flags, variants}, or of
    its `parts`: sub-grids that take every key they do not give from the grid (flags are added to the
    grid's), so that each method can run at its own replay ratios and tasks. `select` keeps the
    points whose method, env id and replay ratio are among the given ones."""
    unknown = [k for k in grid if k not in GRID_KEYS + FILE_KEYS]
    if unknown:
        raise ValueError(f"unknown grid entries {', '.join(unknown)}; known: {', '.join(GRID_KEYS + FILE_KEYS)}")
    if grid.get("parts"):
        top = {k: v for k, v in grid.items() if k in GRID_KEYS}
        points = []
        for i, part in enumerate(grid["parts"]):
            unknown = sorted(set(part) - (set(GRID_KEYS) - {"extra_flags"}))  # extra_flags: the command line's
            if unknown:
                raise ValueError(f"part {i + 1}: unknown entries {', '.join(unknown)}")
            try:
                points += expand_grid({**top, **part, "flags": split(top.get("flags")) + split(part.get("flags")),
                                       "env_flags": {**top.get("env_flags", {}), **part.get("env_flags", {})}})
            except ValueError as error:
                raise ValueError(f"part {i + 1}: {error}") from None
        select = grid.get("select") or {}
        return [p for p in points if all(getattr(p, key[:-1]) in values for key, values in select.items())]
    unknown = [m for m in grid.get("methods") or [] if m not in METHODS]
    if unknown:
        raise ValueError(f"--methods: unknown {', '.join(unknown)}; known: {', '.join(METHODS)}")
    for key in ("methods", "env_ids", "replay_ratios", "seeds"):
        if not grid.get(key):
            raise ValueError(f"--{key.replace('_', '-')}: give at least one value")
    fractional = [r for r in grid["replay_ratios"] if float(r) != int(float(r))]
    if fractional and any(METHODS[m][0] != "scaleac_pixel.py" for m in grid["methods"]):
        raise ValueError(f"--replay-ratios: {fractional} is not a whole number, which only scaleac_pixel.py takes")
    variants = grid.get("variants") or {"": []}
    env_flags = {dmc_spelling(env): flags for env, flags in (grid.get("env_flags") or {}).items()}  # per task,
    # e.g. its length: {"Hopper-v5": "--total-timesteps 125000"}
    points = [Point(method, env_id, float(ratio), int(seed), label, split(v),
                    split(grid.get("flags")) + split(env_flags.get(env_id)) + split(grid.get("extra_flags")))
              for method in grid["methods"] for env_id in map(dmc_spelling, grid["env_ids"])
              for ratio in grid["replay_ratios"]
              for label, v in variants.items() for seed in grid["seeds"]]
    return [without_default_variant(point) for point in points]


PAPER_GRIDS = os.path.join(ROOT, "benchmark", "sweeps", "paper_*.json")
DEFAULT_VARIANTS = {}  # a paper grid with variants -> {run name: its default variant's label} (filled once each)


def default_variant_labels(point: "Point") -> list:
    """The labels of every paper grid's variant that changes nothing for the run of this point's name
    (Appendix F's alpha0.8, T_R2000 and z0.8-1.2 are one run, shared by the three sweeps and Figure 2)."""
    grids = []
    for path in sorted(glob.glob(PAPER_GRIDS)):
        with open(path) as f:
            grid = json.load(f)
        def given(key: str) -> list:  # a grid's values of a key, its parts' included
            return [value for part in [grid, *grid.get("parts", [])] for value in part.get(key, [])]

        if grid.get("variants") and point.method in given("methods") and point.env_id in given("env_ids") and \
                point.replay_ratio in map(float, given("replay_ratios")):  # only these grids can hold it
            grids.append(path)
    for path in grids:
        if path not in DEFAULT_VARIANTS:
            with open(path) as f:
                DEFAULT_VARIANTS[path] = {}
                for other in expand_grid(json.load(f)):
                    if other.default_variant:
                        DEFAULT_VARIANTS[path][other.name] = other.default_variant
    return sorted({DEFAULT_VARIANTS[path][point.name] for path in grids if point.name in DEFAULT_VARIANTS[path]})


def dmc_spelling(env_id: str) -> str:
    """Shimmy's and CleanRL's name of a DMC task, dm_control/cheetah-run-v0, as the scripts name it: cheetah-run."""
    if env_id.startswith("dm_control/") and env_id.endswith("-v0"):
        return env_id.removeprefix("dm_control/").removesuffix("-v0")
    return env_id


def without_default_variant(point: Point) -> Point:
    """A variant whose flags change nothing the script reads is the run without it: one run directory
    (and one run of the cost) for every grid that has that configuration."""
    if not point.variant:
        return point
    plain = replace(point, variant="", variant_flags=[])
    if not point.variant_flags:  # a variant of no flags is the run without one
        return replace(plain, default_variant=point.variant)
    if {**configuration(point), "run_name": None} != {**configuration(plain), "run_name": None}:
        return point
    return replace(plain, default_variant=point.variant)


CONFIGURATIONS = {}  # configuration()'s answers by script and flags: every seed of a point parses the same
# how a run is run or named, not what it computes (a run made before --exp-name named the method is the same run)
RUN_ONLY_FLAGS = ("num_threads", "progress_bar", "resume", "exp_name", "method", "wandb_tags")  # method: its
# flags are compared; wandb_tags: a run's W&B labels, which a later grid may add to


def configuration(point: Point) -> dict:
    """Every flag of the point as its script parses them (its Args, less how the run is run), as JSON
    values: what config.json's `flags` record."""
    key = (point.script, tuple(replace(point, seed=0, default_variant="").argv(0, tags=False)))
    if key not in CONFIGURATIONS:
        module = load_script(point.script)
        try:
            args = module.parse_args(list(key[1]))
        except SystemExit:  # tyro printed its message about the flag above
            raise ValueError(f"{point.name}: {point.script} refused these flags (its message is above)") from None
        CONFIGURATIONS[key] = {k: v for k, v in json.loads(json.dumps(vars(args))).items() if k not in RUN_ONLY_FLAGS}
    return {**CONFIGURATIONS[key], "seed": point.seed, "run_name": point.name}


def recorded_mismatch(run_dir: str, point: Point) -> Optional[str]:
    """What differs between the configuration a run directory's config.json records and the point's
    (None when they agree, or when it holds no config.json yet)."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        recorded = json.load(f)["flags"]
    wanted = configuration(point)
    changed = [f"--{k.replace('_', '-')} {recorded.get(k)!r} (the grid: {v!r})" for k, v in wanted.items()
               if k in recorded and recorded[k] != v]  # a flag added to the scripts later is no mismatch
    if not changed:
        return None
    return (f"{run_dir} was made with other flags than its grid point asks: {'; '.join(changed)}; "
            "give the grid another --out, or remove that run directory")


def split(flags) -> list:
    """Flags given as one string or as a list."""
    return shlex.split(flags) if isinstance(flags, str) else list(flags or [])


def run_dir_of(out: str, point: Point) -> str:
    return os.path.join(out, "runs", point.name)


def is_finished(run_dir: str) -> bool:
    info = os.path.join(run_dir, RUN_INFO_NAME)
    if not (os.path.exists(info) and os.path.exists(os.path.join(run_dir, SCALARS_NAME))):
        return False
    with open(info) as f:
        return bool(json.load(f).get("finished"))


def command(point: Point, out: str, threads: int) -> list:
    """The command that runs (or, when its checkpoint exists, resumes) a point, from `out`."""
    script = os.path.join(ROOT, point.script)
    run_dir = run_dir_of(out, point)
    if os.path.exists(os.path.join(run_dir, CHECKPOINT_NAME)):
        resume = ["--resume", os.path.abspath(run_dir)]
        threads_flag = ["--num-threads", str(threads)] if threads else []
        return [sys.executable, script, *resume, "--no-progress-bar", *threads_flag]
    return [sys.executable, script, *point.argv(threads)]


# ---------------------------------------------------------------------------------------------
# What a grid costs: its critic updates, and hours at measured update rates
# ---------------------------------------------------------------------------------------------
RATES = os.path.join(ROOT, "benchmark", "sweeps", "rates_cpu_3d1b7c4.json")
MEASURED_BATCH_SIZE = 256  # a rates row without its batch size was measured at 256 (update_speed.py)
OBS_DIM = {"Hopper-v5": 11, "Walker2d-v5": 17, "Ant-v5": 105, "Humanoid-v5": 348, "dog": 223, "humanoid": 67,
           "walker": 24}  # the paper's Tables 1-2 (a DMC task by its domain): the rate between measured sizes


def load_script(script: str):
    """One of the three scripts as a module (the sweep asks it what its flags resolve to)."""
    import importlib.util

    name = script.removesuffix(".py")
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, script))
        sys.modules[name] = module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    return sys.modules[name]


RESOLVED = {}  # resolved_run's answers by script and flags: every seed of a point resolves the same


def resolved_run(point: Point) -> dict:
    """What a point's flags mean, as its script resolves them: env steps that update, the replay
    ratio (Adaptive RR: its higher one, an upper bound), the actor's update interval."""
    key = (point.script, tuple(replace(point, seed=0).argv(0, tags=False)))
    if key not in RESOLVED:
        RESOLVED[key] = resolve(point)
    return RESOLVED[key]


def resolve(point: Point) -> dict:
    os.environ.setdefault("MUJOCO_GL", "disable")  # dm_control names its tasks without a GL context
    module = load_script(point.script)
    try:
        args = module.parse_args(point.argv(0, tags=False))
    except SystemExit:  # tyro printed its message about the flag above
        raise ValueError(f"{point.name}: {point.script} refused these flags (its message is above)") from None
    try:  # the script's own checks (env id, ranges, flags together), less those of the machine it runs on
        resolved = module.validate_args(replace(args, cudagraphs=False, track=False))
    except module.FlagError as error:
        raise ValueError(f"{point.name}: {error}") from None
    if point.script == "scaleac_pixel.py":
        ratio = resolved.adaptive_rr_high if resolved.adaptive_rr else resolved.replay_ratio
        return {"learning_steps": resolved.total_timesteps - resolved.learning_starts, "replay_ratio": ratio,
                "policy_update_interval": 1, "batch_size": resolved.batch_size}
    return {"learning_steps": resolved.total_timesteps - resolved.learning_starts,
            "replay_ratio": resolved.replay_ratio,
            "policy_update_interval": resolved.policy_update_interval, "batch_size": resolved.batch_size}


def update_rate(rates: dict, point: Point, run: dict) -> tuple:
    """(critic updates per second, the rows it comes from) for this point: the measured rows of the same
    script and actor interval (any interval where that one is not measured), the time per update
    interpolated linearly in the observation size between the two nearest (the nearest outside them)."""
    rows = [r for r in rates["rows"] if r["script"] == point.script]
    if not rows:
        raise ValueError(f"{rates['path']}: no measured update rate for {point.script}")
    rows = [r for r in rows if r.get("policy_update_interval") == run["policy_update_interval"]] or rows
    if point.script == "scaleac_pixel.py" or len(rows) == 1:  # pixels: one size
        return rows[0]["updates_per_s"], rows[0]["row"]
    obs_dim = OBS_DIM.get(point.env_id, OBS_DIM.get(point.env_id.split("-")[0]))
    if obs_dim is None:
        raise ValueError(f"{point.name}: no observation size for {point.env_id} in sweep.py's OBS_DIM")
    below = [r for r in rows if r["obs_dim"] <= obs_dim] or [min(rows, key=lambda r: r["obs_dim"])]
    above = [r for r in rows if r["obs_dim"] >= obs_dim] or [max(rows, key=lambda r: r["obs_dim"])]
    low, high = max(below, key=lambda r: r["obs_dim"]), min(above, key=lambda r: r["obs_dim"])
    span = high["obs_dim"] - low["obs_dim"]
    share = (obs_dim - low["obs_dim"]) / span if span else 0.0
    seconds = (1 - share) / low["updates_per_s"] + share / high["updates_per_s"]
    return 1 / seconds, low["row"] if low is high else f"{low['row']} .. {high['row']}"


def grid_cost(points: list, rates_path: str = RATES) -> dict:
    """Runs, critic updates and hours of updates (at the rates file's measured rates) of a grid."""
    with open(rates_path) as f:
        rates = {**json.load(f), "path": os.path.relpath(rates_path, ROOT)}
    updates, hours, used, approximations = [], [], set(), set()
    for point in points:
        run = resolved_run(point)
        rate, rows = update_rate(rates, point, run)
        updates.append(max(run["learning_steps"], 0) * run["replay_ratio"])
        hours.append(updates[-1] / rate / 3600)
        used.add(rows)
        approximations |= approximated(rates, point, run)
    return {"runs": len(points), "updates": sum(updates), "hours": sum(hours), "longest_hours": max(hours),
            "device": rates["device"], "rates": rates["path"], "rows": sorted(used),
            "approximations": sorted(approximations)}


def approximated(rates: dict, point: Point, run: dict) -> set:
    """Where a point's rate comes from rows measured at another setting than the point's own."""
    rows = [r for r in rates["rows"] if r["script"] == point.script]
    notes = set()
    intervals = sorted({r.get("policy_update_interval") for r in rows}, key=str)
    if run["policy_update_interval"] not in intervals:
        notes.add(f"{point.method}: the actor every {run['policy_update_interval']} updates, priced at the rate of "
                  f"the actor every {' or '.join(map(str, intervals))} (no row at its interval)")
    obs_dim = OBS_DIM.get(point.env_id, OBS_DIM.get(point.env_id.split("-")[0]))
    rows = [r for r in rows if r.get("policy_update_interval") == run["policy_update_interval"]] or rows  # as priced
    sizes = sorted({r["obs_dim"] for r in rows if "obs_dim" in r})
    if point.script != "scaleac_pixel.py" and len(sizes) > 1 and obs_dim not in sizes:
        below, above = [s for s in sizes if s < obs_dim], [s for s in sizes if s > obs_dim]
        between = " and ".join(next(r["row"] for r in rows if r["obs_dim"] == size) for size in
                               ([below[-1]] if below else []) + ([above[0]] if above else []))
        how = "interpolated" if below and above else "extrapolated"
        notes.add(f"{point.env_id} (observation size {obs_dim}): no row measured on it; its rate {how} by observation "
                  f"size from the {between} rows")
    batches = {r.get("batch_size", MEASURED_BATCH_SIZE) for r in rows}
    if run["batch_size"] not in batches:
        notes.add(f"{point.method} on {point.env_id}: batch {run['batch_size']}, priced at the rate of batch "
                  f"{' or '.join(map(str, sorted(batches)))} (no row at its batch size)")
    return notes


def cost_cells(cost: dict) -> tuple:
    """(runs, critic updates, hours, the longest run's hours) as the grids' `about` and the README write them."""
    def hours(h):
        return f"{h:.1f}" if h < 10 else f"{float(f'{h:.2g}'):,.0f}"  # two significant digits

    return str(cost["runs"]), f"{cost['updates']:.3g}", hours(cost["hours"]), hours(cost["longest_hours"])


def shared_cost_sentence(runs: int, jobs: int, k: int) -> str:
    """What --runs-per-gpu K changes in the cost, and what it leaves to be measured."""
    return (f"with --runs-per-gpu {k}: {jobs} jobs of up to {k} runs instead of {runs}; the jobs' hours = the hours "
            f"above x s / {k}, where s is how many times slower a run goes beside {k - 1} others on one GPU "
            f"(benchmark/runs_per_gpu.py measures s; no GPU measurement is in this project yet). It pays where "
            f"s < {k}, for runs that leave most of a GPU idle (small networks, replay ratios where the env step "
            f"matters); each job needs {k} times a run's host and GPU memory")


def cost_sentence(cost: dict) -> str:
    """The sentence each paper grid's `about` carries (tests/test_sweep_plot.py checks it is current)."""
    runs, updates, hours, longest = cost_cells(cost)
    return (f"{runs} runs, {updates} critic updates, about {hours} hours of updates (the longest run {longest}) on "
            f"{cost['device']} (an estimate from {cost['rates']})")


# ---------------------------------------------------------------------------------------------
# What a finished run leaves behind
# ---------------------------------------------------------------------------------------------
def export_scalars(run_dir: str) -> dict:
    """Every scalar of the run's event files as `scalars.csv` (tag, step, value), via tbparse. Returns
    what run.json takes from them: the GPU's peak memory (on CUDA), what a job of this run needs."""
    from tbparse import SummaryReader

    frame = SummaryReader(run_dir, pivot=False).scalars
    frame = frame[["tag", "step", "value"]].sort_values(["tag", "step"], kind="stable")
    frame.to_csv(os.path.join(run_dir, SCALARS_NAME), index=False, float_format="%.6g")
    peak = frame[frame["tag"] == GPU_PEAK_TAG]["value"]
    return {"gpu_peak_memory_gib": round(float(peak.max()), 3)} if len(peak) else {}


def git_commit() -> str:
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                                check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True).stdout.strip()
        return commit + ("+uncommitted-changes" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return f"{cpu}, {os.cpu_count()} cores, {gpu}, torch {torch.__version__}, Python {platform.python_version()}"


def write_run_info(run_dir: str, point: Point, cmd: list, wall_s: float, finished: bool, commit: str,
                   **measured) -> None:
    path = os.path.join(run_dir, RUN_INFO_NAME)
    info = {}
    if os.path.exists(path):
        with open(path) as f:
            info = json.load(f)
    info.update({**asdict(point), "name": point.name, "script": point.script,
                 "command": " ".join(shlex.quote(os.path.relpath(c, ROOT) if os.path.isabs(c) and c.startswith(ROOT)
                                                 else c) for c in cmd[1:]),
                 "commit": info.get("commit", commit), "machine": machine(),
                 "wall_s": round(info.get("wall_s", 0.0) + wall_s, 3), "finished": finished,
                 "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()) if finished else None, **measured})
    if "first_command" not in info:
        info["first_command"] = info["command"]
    os.makedirs(run_dir, exist_ok=True)
    with open(f"{path}.tmp", "w") as f:  # rewritten every minute: a kill mid-write must not lose it
        json.dump(info, f, indent=1)
    os.replace(f"{path}.tmp", path)


# ---------------------------------------------------------------------------------------------
# One job: run or resume a point; on pre-emption, let the run checkpoint and requeue
# ---------------------------------------------------------------------------------------------
try:
    from submitit.helpers import Checkpointable, DelayedSubmission
except ImportError:  # --dry-run needs no submitit
    Checkpointable, DelayedSubmission = object, None


class RunJob(Checkpointable):
    def __init__(self, point: Point, out: str, threads: int, env: Optional[dict] = None):
        self.point, self.out, self.threads, self.env = point, os.path.abspath(out), threads, env
        self.process: Optional[subprocess.Popen] = None
        self.stopped = False  # stop() came before the process started: it does not start

    @property
    def name(self) -> str:
        return self.point.name

    def failure_lines(self) -> tuple:  # how the job's log marks the end of a failed run's output (log_tail)
        return (failure_line(self.point, self.point.script),)

    def __call__(self) -> str:
        run_dir = run_dir_of(self.out, self.point)
        if is_finished(run_dir):
            return f"{self.point.name}: finished before, skipped"
        os.makedirs(self.out, exist_ok=True)
        cmd = command(self.point, self.out, self.threads)
        commit = git_commit()  # the code the run starts with (a resumed run keeps its first commit)
        if self.stopped:
            return f"{self.point.name}: stopped before it started; a requeue or the next sweep runs it"
        self.process = subprocess.Popen(cmd, cwd=self.out, env={**os.environ, **self.env} if self.env else None)
        returncode, last = None, time.time()
        while returncode is None:  # wall_s grows while the run goes: a sweep killed with it keeps the time
            try:
                returncode = self.process.wait(timeout=RUN_INFO_INTERVAL_S)
            except subprocess.TimeoutExpired:
                pass
            now = time.time()
            write_run_info(run_dir, self.point, cmd, now - last, returncode == 0, commit)
            last = now
        if returncode in STOPPED_EXITS:  # pre-empted, timed out or cancelled: it checkpointed its step
            return f"{self.point.name}: stopped by signal {returncode - 128}; a requeue or the next sweep resumes it"
        if returncode != 0:
            failure = failure_line(self.point, cmd[1], returncode)
            print(failure, file=sys.stderr, flush=True)  # ends the script's part of the job's log (log_tail)
            raise RuntimeError(failure)
        measured = export_scalars(run_dir)
        write_run_info(run_dir, self.point, cmd, 0.0, True, commit, **measured)  # scalars.csv now exists
        return f"{self.point.name}: done"

    def stop(self) -> None:
        """SIGTERM: the script checkpoints at the end of its current step and exits."""
        self.stopped = True
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)

    def wait_stopped(self, deadline: float) -> None:
        if self.process is not None:
            try:
                self.process.wait(timeout=max(0.0, deadline - time.time()))
            except subprocess.TimeoutExpired:
                self.process.kill()

    def checkpoint(self, *args, **kwargs):
        """submitit calls this before a pre-emption or time limit: the script checkpoints on
        SIGTERM at the end of its current step; the requeued job resumes it."""
        self.stop()
        self.wait_stopped(time.time() + CHECKPOINT_WAIT_S)
        return DelayedSubmission(RunJob(self.point, self.out, self.threads))

    def __getstate__(self):  # a running process does not travel with a requeued job
        return {"point": self.point, "out": self.out, "threads": self.threads, "env": self.env, "process": None,
                "stopped": False}


class SharedJob(Checkpointable):
    """--runs-per-gpu k: k runs at once in one job, sharing its GPU (through a CUDA MPS daemon of the
    job's own where the node has one) and its CPUs (each run gets `threads` torch threads)."""

    def __init__(self, points: list, out: str, threads: int, mps: bool = True):
        self.points, self.out, self.threads, self.mps = points, os.path.abspath(out), threads, mps
        self.jobs: list = []

    @property
    def name(self) -> str:
        return " + ".join(point.name for point in self.points)

    def failure_lines(self) -> tuple:
        return tuple(failure_line(point, point.script) for point in self.points)

    def __call__(self) -> str:
        outcomes = [None] * len(self.points)

        def run(i: int) -> None:
            try:
                outcomes[i] = self.jobs[i]()
            except Exception as error:  # noqa: BLE001 - raised below, after the other runs ended
                outcomes[i] = error

        self.jobs = [RunJob(point, self.out, self.threads) for point in self.points]  # a checkpoint() reaches all
        with mps_daemon(self.mps) as env:
            for job in self.jobs:
                job.env = env
            threads = [threading.Thread(target=run, args=(i,)) for i in range(len(self.jobs))]
            for thread in threads:
                thread.start()
            for thread in threads:
                while thread.is_alive():  # a timed join: submitit's signal handler runs in this thread meanwhile
                    thread.join(timeout=1.0)
        errors = [outcome for outcome in outcomes if isinstance(outcome, Exception)]
        if errors:
            raise RuntimeError("; ".join(map(str, errors))) from errors[0]
        return "\n".join(outcomes)

    def checkpoint(self, *args, **kwargs):
        """All runs SIGTERMed at once (each checkpoints its step), then waited for; the requeue resumes them."""
        for job in self.jobs:
            job.stop()
        deadline = time.time() + CHECKPOINT_WAIT_S
        for job in self.jobs:
            job.wait_stopped(deadline)
        return DelayedSubmission(SharedJob(self.points, self.out, self.threads, self.mps))

    def __getstate__(self):
        return {"points": self.points, "out": self.out, "threads": self.threads, "mps": self.mps, "jobs": []}


@contextlib.contextmanager
def mps_daemon(wanted: bool):
    """The environment a shared job's runs get: a CUDA MPS control daemon of the job's own (its pipe and
    log folders private, so two jobs on one node never meet) where the node has one, stopped after.
    Without it (none installed, or it fails to start) the runs share the GPU by time slices."""
    control = shutil.which(MPS_CONTROL) if wanted else None
    if control is None or "CUDA_MPS_PIPE_DIRECTORY" in os.environ:  # none here, or the cluster runs its own
        yield {}
        return
    folder = tempfile.mkdtemp(prefix="scaleac-mps-")
    env = {"CUDA_MPS_PIPE_DIRECTORY": os.path.join(folder, "pipe"),
           "CUDA_MPS_LOG_DIRECTORY": os.path.join(folder, "log")}
    for path in env.values():
        os.makedirs(path)
    started = subprocess.run([control, "-d"], env={**os.environ, **env}, capture_output=True, text=True,
                             timeout=MPS_CONTROL_WAIT_S)
    if started.returncode != 0:
        print(f"CUDA MPS not started ({MPS_CONTROL} -d exited with {started.returncode}: {started.stderr.strip()}); "
              "the runs share the GPU by time slices", flush=True)
        shutil.rmtree(folder, ignore_errors=True)
        yield {}
        return
    print(f"CUDA MPS started for this job's runs (CUDA_MPS_PIPE_DIRECTORY={env['CUDA_MPS_PIPE_DIRECTORY']})",
          flush=True)
    try:
        yield env
    finally:
        with contextlib.suppress(subprocess.TimeoutExpired):  # a hung daemon must not hold the job's end
            subprocess.run([control], input="quit\n", env={**os.environ, **env}, capture_output=True, text=True,
                           timeout=MPS_CONTROL_WAIT_S)
        shutil.rmtree(folder, ignore_errors=True)


def make_executor(args):
    import submitit

    folder = os.path.join(args.out, "submitit", "%j")
    if args.executor == "local":
        executor = submitit.LocalExecutor(folder=folder)
        executor.update_parameters(timeout_min=args.time_min, gpus_per_node=args.gpus)
        return executor
    # a run longer than --time-min is requeued as often as it needs (submitit's default: 3 times)
    executor = submitit.AutoExecutor(folder=folder, cluster="slurm", slurm_max_num_timeout=MAX_REQUEUES)
    params = dict(timeout_min=args.time_min, cpus_per_task=args.cpus, gpus_per_node=args.gpus, mem_gb=args.mem_gb,
                  slurm_signal_delay_s=CHECKPOINT_WAIT_S, name="scaleac-sweep")
    if args.parallel:
        params["slurm_array_parallelism"] = args.parallel
    for flag in ("partition", "account", "qos", "constraint"):  # sbatch's own options, when given
        if getattr(args, flag):
            params[f"slurm_{flag}"] = getattr(args, flag)
    executor.update_parameters(**params)
    return executor


def make_jobs(points: list, args) -> list:
    """One job per run, or with --runs-per-gpu K one job per up to K runs of one configuration (its seeds, which
    take about as long and as much memory as each other; a configuration's last job may hold fewer)."""
    if args.runs_per_gpu == 1:
        return [RunJob(point, args.out, args.threads) for point in points]
    k, configurations = args.runs_per_gpu, {}
    for point in points:
        configurations.setdefault(replace(point, seed=0).name, []).append(point)
    return [SharedJob(runs[i:i + k], args.out, args.threads, mps=not args.no_mps)
            for runs in configurations.values() for i in range(0, len(runs), k)]


def run_local(jobs: list, executor, parallel: int, poll_s: float = 2.0) -> list:
    """submitit's local executor starts every submitted job at once: submit at most `parallel`."""
    pending, running, failed = list(jobs), [], []
    while pending or running:
        while pending and len(running) < parallel:
            job = pending.pop(0)
            running.append((job, executor.submit(job)))
            print(f"started {job.name}", flush=True)
        time.sleep(poll_s)
        for job, handle in list(running):
            if handle.done():
                running.remove((job, handle))
                try:
                    print(handle.result(), flush=True)
                except Exception:  # the job's error: the end of the script's output, and where the log is
                    failed.append(job.name)
                    print(f"FAILED {job.name} (log: {handle.paths.stderr}); the end of its output:", flush=True)
                    print(log_tail(handle.paths.stderr, until=job.failure_lines()), flush=True)
    return failed


def failure_line(point: Point, script: str, returncode: Optional[int] = None) -> str:
    """What a failed run's job prints and raises: the run's name, its script and its exit status."""
    return f"{point.name}: {os.path.basename(script)} exited with " + ("" if returncode is None else str(returncode))


def log_tail(path, until: tuple, lines: int = FAILED_LOG_LINES) -> str:
    """The last lines of a job's log up to the last line starting with one of `until` (the script's
    traceback or error message, without the executor's own traceback after it), indented."""
    try:
        with open(path, errors="replace") as f:
            log = f.read().splitlines()
    except OSError as error:
        return f"    (no log: {error})"
    ends = [i for i, line in enumerate(log) if line.startswith(until)]
    return "\n".join("    " + line for line in log[:ends[-1] + 1 if ends else len(log)][-lines:])


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0], epilog=__doc__.split("\n\n", 1)[1],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grid", help="a JSON file {methods, env_ids, replay_ratios, seeds, flags, env_flags, "
                                       "variants} or with parts; the flags below override its entries (with parts, "
                                       "--methods, --env-ids and --replay-ratios select among its points; --flags "
                                       "adds)")
    parser.add_argument("--methods", nargs="+", help=f"any of: {', '.join(METHODS)}")
    parser.add_argument("--env-ids", nargs="+")
    parser.add_argument("--replay-ratios", nargs="+", type=float)
    parser.add_argument("--seeds", nargs="+", type=int)
    parser.add_argument("--flags", help="flags every run gets, as one string after '=', e.g. --flags='--cudagraphs'; "
                                        "with --grid, added after the grid's own and before a variant's (of a flag "
                                        "given twice, the later wins). Not part of the run names, and a resumed run "
                                        "keeps its checkpoint's flags")
    parser.add_argument("--variant", action="append", default=[], metavar="LABEL=FLAGS",
                        help="an extra axis: runs with these flags, named by LABEL (repeatable)")
    parser.add_argument("--out", default="sweep", help="the folder that holds runs/ and submitit/ logs")
    parser.add_argument("--executor", choices=["local", "slurm"], default="local")
    parser.add_argument("--parallel", type=int, help="jobs at once (local; default: this machine's cores / "
                                                     "--runs-per-gpu) / the job array's parallelism (Slurm; default: "
                                                     "no limit); a job is one run, or K with --runs-per-gpu K")
    parser.add_argument("--threads", type=int, default=None,
                        help="--num-threads of each run (default: 1 locally, on Slurm --cpus / --runs-per-gpu; "
                             "0 = torch's default)")
    parser.add_argument("--runs-per-gpu", type=int, default=1, metavar="K",
                        help="K runs at once in each job, sharing its GPU and its CPUs (consecutive grid points: "
                             "the seeds of one configuration); --mem-gb is the job's, for all K")
    parser.add_argument("--no-mps", action="store_true", help="with --runs-per-gpu: no CUDA MPS daemon (by default "
                                                               "each job starts its own where the node has "
                                                               f"{MPS_CONTROL})")
    parser.add_argument("--partition", help="Slurm partition")
    parser.add_argument("--account", help="Slurm account (sbatch --account)")
    parser.add_argument("--qos", help="Slurm quality of service (sbatch --qos)")
    parser.add_argument("--constraint", help="Slurm node features (sbatch --constraint), e.g. a GPU model")
    parser.add_argument("--time-min", type=int, default=24 * 60, help="time limit of one job, minutes")
    parser.add_argument("--cpus", type=int, default=1, help="CPUs per job (Slurm)")
    parser.add_argument("--gpus", type=int, default=0, help="GPUs per job")
    parser.add_argument("--mem-gb", type=int, default=16, help="memory per job, GB (Slurm)")
    parser.add_argument("--dry-run", action="store_true", help="print every command, run nothing (each point "
                                                               "checked by its script first)")
    parser.add_argument("--cost", action="store_true", help="print the grid's critic updates and hours, run nothing")
    parser.add_argument("--rates", default=RATES, help="measured update rates for --cost (a JSON file like the "
                                                       "default)")
    args = parser.parse_args(argv)
    grid = {}
    if args.grid:
        with open(args.grid) as f:
            grid = json.load(f)
    for key in ("methods", "env_ids", "replay_ratios", "seeds"):
        if getattr(args, key) is None:
            continue
        values = [dmc_spelling(v) for v in getattr(args, key)] if key == "env_ids" else getattr(args, key)
        if grid.get("parts") and key != "seeds":  # the parts give their own: the command line selects among them
            grid.setdefault("select", {})[key] = [float(v) for v in values] if key == "replay_ratios" else values
        else:
            grid[key] = values
            for part in grid.get("parts") or []:
                part.pop(key, None)
    if args.flags is not None:
        grid["extra_flags" if args.grid else "flags"] = args.flags
    if args.variant:
        grid["variants"] = dict(v.split("=", 1) for v in args.variant)
    if not grid.get("methods") and not grid.get("parts"):
        parser.error(f"--methods (or a --grid file): give at least one of {', '.join(METHODS)}")
    if args.runs_per_gpu < 1:
        parser.error(f"--runs-per-gpu must be an integer >= 1 (got {args.runs_per_gpu})")
    if args.executor == "slurm" and args.cpus < args.runs_per_gpu:
        parser.error(f"--cpus {args.cpus} is fewer than --runs-per-gpu {args.runs_per_gpu}: each run needs a CPU")
    if args.parallel is None and args.executor == "local":  # jobs at once: one core per run
        args.parallel = max(1, (os.cpu_count() or 1) // args.runs_per_gpu)
    if args.parallel is not None and args.parallel < 1:
        parser.error("--parallel must be an integer >= 1")
    if args.threads is None:
        args.threads = 1 if args.executor == "local" else args.cpus // args.runs_per_gpu
    return args, grid


def main(argv=None) -> int:
    args, grid = parse_args(argv)
    try:
        points = expand_grid(grid)
    except ValueError as error:
        sys.exit(f"error: {error}")
    names = [p.name for p in points]
    if len(set(names)) != len(names):
        twice = sorted({p.label for p in points if names.count(p.name) > 1})
        sys.exit(f"error: two grid points share a run name (variants {', '.join(twice)}): give the variants "
                 "distinct labels and flags")
    try:  # a run directory made with other flags is not this grid's run (e.g. a shrunk trial under one --out)
        mismatches = [m for m in (recorded_mismatch(run_dir_of(args.out, p), p) for p in points) if m]
    except ValueError as error:
        sys.exit(f"error: {error}")
    if mismatches:
        more = f" (and {len(mismatches) - 1} more)" if len(mismatches) > 1 else ""
        sys.exit(f"error: {mismatches[0]}{more}")
    if args.cost:
        try:
            parts = {}
            for point in points:  # one line per method and replay ratio
                parts.setdefault(f"{point.method} RR {point.replay_ratio:g}", []).append(point)
            for label, members in parts.items():
                cost = grid_cost(members, args.rates)
                print(f"{label}: {cost_sentence(cost)}; rates of: {'; '.join(cost['rows'])}")
            total = grid_cost(points, args.rates)
            print(f"the grid: {cost_sentence(total)}")
            for note in total["approximations"]:
                print(f"an approximation: {note}")
            if args.runs_per_gpu > 1:
                print(shared_cost_sentence(len(points), len(make_jobs(points, args)), args.runs_per_gpu))
        except ValueError as error:
            sys.exit(f"error: {error}")
        return 0
    if args.dry_run:
        try:  # each point's flags as its script reads them (once for all seeds): a typo fails here, not on a cluster
            for point in points:
                resolved_run(point)
        except ValueError as error:
            sys.exit(f"error: {error}")
        todo = [p for p in points if not is_finished(run_dir_of(args.out, p))]  # the jobs a submission would make
        jobs = {id(point): i for i, job in enumerate(make_jobs(todo, args)) for point in getattr(job, "points", [])}
        to_run = {id(point) for point in todo}
        for point in points:
            state = "to run" if id(point) in to_run else "finished, skipped"
            job = f", job {jobs[id(point)] + 1} of {max(jobs.values()) + 1}" if id(point) in jobs else ""
            print(f"# {point.name} ({state}{job})")
            print(f"(cd {shlex.quote(args.out)} && {shlex.join(command(point, args.out, args.threads))})")
        return 0
    os.makedirs(args.out, exist_ok=True)
    todo = [p for p in points if not is_finished(run_dir_of(args.out, p))]
    print(f"{len(points)} runs in the grid, {len(points) - len(todo)} finished before, {len(todo)} to run", flush=True)
    jobs = make_jobs(todo, args)
    if not jobs:
        return 0
    try:
        executor = make_executor(args)
    except RuntimeError as error:  # submitit finds no srun
        sys.exit(f"error: --executor {args.executor}: no Slurm here (submitit: {error})")
    if args.executor == "local":
        failed = run_local(jobs, executor, args.parallel)
        if failed:
            print(f"{len(failed)} runs failed: {', '.join(failed)}; run the same command again to retry them")
        return 1 if failed else 0
    handles = executor.submit_array(jobs)
    shared = f", {args.runs_per_gpu} runs in each" if args.runs_per_gpu > 1 else ""
    print(f"submitted a job array of {len(handles)}{shared}: {handles[0].job_id.split('_')[0]} "
          f"(logs: {args.out}/submitit)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
