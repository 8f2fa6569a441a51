"""The margin of the learning tests: their settings over several seeds and torch thread counts,
evaluated every 1,000 env steps, so that a test's one seed is known to pass with room on any CPU
(tests/test_sac_rr.py::test_sac_learns_inverted_pendulum and
tests/test_scaleac_state.py::test_scaleac_learns_inverted_pendulum quote what this printed).

    python benchmark/learning_margin.py sac_rr --seeds 1 2 3 4 5 --threads 1
    python benchmark/learning_margin.py scaleac_state --seeds 1 2 3 4 5 --threads 2 --total-timesteps 5000

One JSON line per run: the script, the CPU's vector instructions as torch dispatches them, the
thread count, the seed and the evaluation returns at every 1,000 steps.
"""
import argparse
import contextlib
import io
import json
import os
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests")]

# the tests' settings (only the length and the evaluation interval differ here)
SETTINGS = {
    "sac_rr": dict(env_id="InvertedPendulum-v5", total_timesteps=6000, learning_starts=1000, replay_ratio=4,
                   hidden_dim=128, eval_episodes=5, dormant_interval=0, progress_bar=False),
    "scaleac_state": dict(env_id="InvertedPendulum-v5", total_timesteps=5000, learning_starts=1000, replay_ratio=8,
                          num_critics=5, hidden_dim=64, policy_update_interval=1, eval_episodes=5, dormant_interval=0,
                          progress_bar=False),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("script", choices=sorted(SETTINGS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--total-timesteps", type=int, help="run longer or shorter than the test")
    args = parser.parse_args()
    import importlib

    import torch
    from conftest import read_scalars

    torch.set_num_threads(args.threads)
    module = importlib.import_module(args.script)
    for seed in args.seeds:
        values = dict(SETTINGS[args.script], seed=seed, eval_interval=1000)
        if args.total_timesteps:
            values["total_timesteps"] = args.total_timesteps
        with tempfile.TemporaryDirectory() as work, contextlib.redirect_stdout(io.StringIO()):
            module.train(module.Args(**values), run_dir=os.path.join(work, "run"))
            returns = read_scalars(os.path.join(work, "run"))["eval/episodic_return"]
        print(json.dumps({"script": args.script, "cpu": torch.backends.cpu.get_cpu_capability(),
                          "threads": args.threads, "seed": seed,
                          "eval_every_1000": [round(value, 1) for _, value in returns]}), flush=True)


if __name__ == "__main__":
    main()
