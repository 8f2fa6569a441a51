"""How much slower a run goes beside others on one device: the s of `sweep.py --runs-per-gpu K`.

    python benchmark/runs_per_gpu.py --device cuda --ks 1 2 4          # Hopper REDQ runs on one GPU
    python benchmark/runs_per_gpu.py --device cpu --ks 1 2 --steps 1100 # a check that it runs (2 cores)

For each K it starts K copies of one short run of a script at once (same flags, seeds 1..K, each in
its own run directory, `--num-threads --threads`), waits for all, and reads each run's last
`charts/SPS` from its event file: env steps per second since its first learning step, so start-up
(imports, CUDA's context, the random warm-up) is left out. s = the mean SPS at K=1 over the mean SPS
at K, and K / s is what K runs sharing the device give over one alone (the throughput gain). With
--mps the runs share the GPU through a CUDA MPS daemon started here (sweep.py's `mps_daemon`).
The K runs start together but their learning steps overlap only in part (start-ups differ by a few
seconds): over a short run s is an underestimate, so give the runs more learning steps than the
start-ups' spread takes.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmark"))

import sweep  # noqa: E402


def last_sps(run_dir: str) -> float:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    logged = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    logged.Reload()
    return logged.Scalars("charts/SPS")[-1].value


def runs_at_once(k: int, args, env: dict) -> list:
    """K runs started together; the SPS of each."""
    with tempfile.TemporaryDirectory() as work:
        processes = []
        for seed in range(1, k + 1):
            cmd = [sys.executable, os.path.join(ROOT, args.script), "--env-id", args.env_id, "--seed", str(seed),
                   "--replay-ratio", str(args.replay_ratio), "--total-timesteps", str(args.steps),
                   "--learning-starts", str(args.learning_starts), "--log-interval", str(args.log_interval),
                   "--eval-interval", "0", "--checkpoint-interval", "0", "--no-progress-bar",
                   "--num-threads", str(args.threads), "--cuda" if args.device == "cuda" else "--no-cuda",
                   "--run-name", f"k{k}_s{seed}",
                   *args.flags.split()]
            processes.append(subprocess.Popen(cmd, cwd=work, env={**os.environ, **env}, stdout=subprocess.DEVNULL,
                                              stderr=subprocess.PIPE, text=True))
        for process in processes:
            _, err = process.communicate()
            if process.returncode != 0:
                sys.exit(f"a run at K={k} exited with {process.returncode}:\n{err[-2000:]}")
        return [float(f"{last_sps(os.path.join(work, 'runs', f'k{k}_s{seed}')):.3g}") for seed in range(1, k + 1)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ks", type=int, nargs="+", default=[1, 2, 4], help="runs at once (1 first: the baseline)")
    parser.add_argument("--script", default="scaleac_state.py")
    parser.add_argument("--env-id", default="Hopper-v5")
    parser.add_argument("--replay-ratio", type=int, default=20)
    parser.add_argument("--steps", type=int, default=1600, help="--total-timesteps of each run")
    parser.add_argument("--learning-starts", type=int, default=1000)
    parser.add_argument("--log-interval", type=int, default=100)
    parser.add_argument("--threads", type=int, default=1, help="--num-threads of each run")
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--mps", action="store_true", help="share the GPU through a CUDA MPS daemon")
    parser.add_argument("--flags", default="--method redq", help="more flags for every run, one string, e.g. "
                                                                "--flags='--method redq --cudagraphs'")
    args = parser.parse_args()
    if args.ks[0] != 1:
        parser.error("--ks must start with 1 (the run alone is the baseline)")
    if args.steps - args.learning_starts < args.log_interval:
        parser.error("--steps - --learning-starts must be at least --log-interval (charts/SPS is logged then)")
    with sweep.mps_daemon(args.mps) as env:
        if args.mps and not env:
            print("no CUDA MPS daemon here: the runs share the device by time slices", flush=True)
        alone = None
        for k in args.ks:
            sps = runs_at_once(k, args, env)
            alone = alone or statistics.mean(sps)
            slowdown = alone / statistics.mean(sps)
            print(json.dumps({"K": k, "SPS of each run": sps, "s (times slower than alone)": round(slowdown, 3),
                              "throughput over one run alone (K / s)": round(k / slowdown, 3),
                              "device": args.device, "mps": bool(env), "script": args.script, "env_id": args.env_id,
                              "replay_ratio": args.replay_ratio, "flags": args.flags}), flush=True)


if __name__ == "__main__":
    main()
