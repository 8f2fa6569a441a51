"""Returns of the untrained policy (its mean action), per seed and network style: what a run's
evaluations return before learning starts (docs/results.md, item 3).

    python benchmark/untrained_returns.py --env-id cheetah-run --seeds $(seq 1 20)

For seed s it builds the actor as `sac_rr.py --seed s` and `scaleac_state.py --seed s` do (both seed
everything, then build the actor before anything else draws from torch's generator) and evaluates it
as their evaluation at env step `--step` does (same eval env seed, same episode seeds). So for the
seeds of a committed run it reproduces the run's logged `eval/episodic_return` at every evaluation
before learning starts (tests/test_sweep_plot.py checks this against a real run). Prints a Markdown
table: a row per seed, a column per `--network-style`, then the mean, median, min and max.
"""

import argparse
import os
import statistics
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import sac_rr  # noqa: E402

EVAL_SEED_OFFSET = 10_000  # train(): eval env seeded seed + 10,000, episodes seed + 10,000 + step + k


def untrained_returns(env_id: str, seed: int, style: str, step: int, episodes: int,
                      max_episode_steps=None) -> float:
    """Mean return over `episodes` of seed `seed`'s untrained actor, as evaluated at env step `step`."""
    sac_rr.seed_everything(seed, torch_deterministic=True)
    eval_env = sac_rr.make_env(env_id, seed + EVAL_SEED_OFFSET, max_episode_steps=max_episode_steps)
    space = eval_env.action_space
    actor = sac_rr.Actor(eval_env.observation_space.shape[0], space.shape[0], sac_rr.Args.hidden_dim,
                         space.low, space.high, style)
    with torch.no_grad():
        returns = sac_rr.evaluate(actor, eval_env, episodes, seed + EVAL_SEED_OFFSET + step)
    eval_env.close()
    return statistics.fmean(returns)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env-id", default="cheetah-run")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(1, 21)))
    parser.add_argument("--network-style", nargs="+", default=["redq", "sr-sac"], choices=["redq", "sr-sac"])
    parser.add_argument("--step", type=int, default=5000, help="the env step of the evaluation to reproduce")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per evaluation (--eval-episodes)")
    parser.add_argument("--num-threads", type=int, default=1)
    args = parser.parse_args(argv)
    sac_rr.check_env_id(args.env_id)
    torch.set_num_threads(args.num_threads)
    table = {style: [untrained_returns(args.env_id, seed, style, args.step, args.episodes)
                     for seed in args.seeds] for style in args.network_style}
    print(f"untrained policy's mean-action return, {args.env_id}, evaluation at env step {args.step}, "
          f"{args.episodes} episodes\n")
    print("| seed | " + " | ".join(f"--network-style {style}" for style in table) + " |")
    print("|---|" + "---|" * len(table))
    for i, seed in enumerate(args.seeds):
        print(f"| {seed} | " + " | ".join(f"{values[i]:.4g}" for values in table.values()) + " |")
    for name, stat in (("mean", statistics.fmean), ("median", statistics.median), ("min", min), ("max", max)):
        print(f"| {name} | " + " | ".join(f"{stat(values):.4g}" for values in table.values()) + " |")


if __name__ == "__main__":
    main()
