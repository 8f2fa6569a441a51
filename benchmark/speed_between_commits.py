"""Training speed of the three scripts at another commit and in this checkout, on one machine.

    python benchmark/speed_between_commits.py --base f164d92     # ~12 minutes on 2 cores
    python benchmark/speed_between_commits.py --base f164d92 --quick

A change to the scripts' structure (not their maths) should leave their speed as it was. For each
script this runs the same short training command (its CLI, which both commits share) with the
scripts exported from `--base` and with this checkout's, alternating base / checkout `--repeats`
times, one process at a time. The runs are dominated by gradient updates: a short warm-up of
random steps, then learning steps at the replay ratio given. It prints, per script, each side's
median wall time and the median of the per-pair ratios (checkout / base; above 1 is slower).
Wall times on a shared machine are noisy: compare ratios measured in one run, not times across runs.
"""
import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ("sac_rr.py", "scaleac_state.py", "scaleac_pixel.py")
# replay ratio 8 and 150 learning steps: 1,200 gradient updates of each state script (N = 10 for ScaleAC)
STATE = ["--env-id", "Hopper-v5", "--total-timesteps", "1150", "--learning-starts", "1000", "--replay-ratio", "8",
         "--eval-interval", "0", "--dormant-interval", "0", "--checkpoint-interval", "0", "--no-progress-bar"]
COMMANDS = {
    "sac_rr.py": STATE,
    "scaleac_state.py": STATE,
    # 120 learning steps of DrQ-v2's update at batch 64 and replay ratio 1 (the CPU's share of a pixel
    # update is the convolutions; at visual ScaleAC's default ratio 8 one run takes 5 minutes here)
    "scaleac_pixel.py": ["--env-id", "cartpole-swingup", "--total-timesteps", "200", "--learning-starts", "80",
                         "--batch-size", "64", "--replay-ratio", "1", "--eval-interval", "0", "--dormant-interval", "0",
                         "--checkpoint-interval", "0", "--no-progress-bar"],
}
QUICK_STEPS = {"sac_rr.py": "1030", "scaleac_state.py": "1030", "scaleac_pixel.py": "100"}


def export_scripts(commit: str, into: str) -> str:
    archive = subprocess.run(["git", "-C", ROOT, "archive", "--format=tar", commit, "--", *SCRIPTS],
                             capture_output=True, check=True).stdout
    with tempfile.TemporaryFile() as f:
        f.write(archive)
        f.seek(0)
        with tarfile.open(fileobj=f) as tar:
            tar.extractall(into, filter="data")
    return into


def timed_run(scripts_dir: str, script: str, argv: list, threads: int) -> float:
    """Seconds of one training run, started in a fresh directory."""
    with tempfile.TemporaryDirectory() as work:
        start = time.perf_counter()
        subprocess.run([sys.executable, os.path.join(scripts_dir, script), *argv, "--num-threads", str(threads)],
                       cwd=work, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                       env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
        return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", required=True, help="the commit to compare with (e.g. the one before a change)")
    parser.add_argument("--repeats", type=int, default=3, help="base / checkout pairs per script")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (2 = this machine's cores)")
    parser.add_argument("--quick", action="store_true", help="a few learning steps, 1 pair: to check it runs")
    parser.add_argument("--scripts", nargs="+", default=list(SCRIPTS), choices=SCRIPTS)
    args = parser.parse_args()
    base = subprocess.run(["git", "-C", ROOT, "rev-parse", args.base], capture_output=True, text=True,
                          check=True).stdout.strip()
    head = subprocess.run(["git", "-C", ROOT, "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "-C", ROOT, "status", "--porcelain", "--", *SCRIPTS], capture_output=True,
                                text=True).stdout.strip())
    repeats = 1 if args.quick else args.repeats
    rows = {}
    with tempfile.TemporaryDirectory() as exported:
        sides = {"base": export_scripts(base, exported), "checkout": ROOT}
        for script in args.scripts:
            argv = list(COMMANDS[script])
            if args.quick:
                argv[argv.index("--total-timesteps") + 1] = QUICK_STEPS[script]
            times = {"base": [], "checkout": []}
            for _ in range(repeats):
                for side, scripts_dir in sides.items():
                    times[side].append(timed_run(scripts_dir, script, argv, args.threads))
            ratios = [c / b for b, c in zip(times["base"], times["checkout"])]
            rows[script] = {"command": " ".join([script, *argv]),
                            "base_s": [round(t, 2) for t in times["base"]],
                            "checkout_s": [round(t, 2) for t in times["checkout"]],
                            "median_ratio_checkout_over_base": round(statistics.median(ratios), 3)}
            medians = {side: statistics.median(seconds) for side, seconds in times.items()}
            print(f"{script}: base median {medians['base']:.1f} s, checkout median {medians['checkout']:.1f} s, "
                  f"median ratio {statistics.median(ratios):.3f}", file=sys.stderr)
    import torch
    print(json.dumps({"base": base, "checkout": head + ("+uncommitted" if dirty else ""),
                      "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
                                 f"torch {torch.__version__} ({torch.backends.cpu.get_cpu_capability()})",
                      "threads": args.threads, "repeats": repeats, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
