"""When ScaleAC's Shrink & Perturb events and SR-SAC's resets happen at the paper's settings, from
the scripts' own schedules (no training): docs/learn.md's timeline figure.

    python benchmark/timeline.py --out docs/figures/timeline

MuJoCo (Humanoid-v5, the README's main command) and DMC (humanoid-run), each over the run length
`--total-timesteps` resolves to for it (`suite_defaults`: 300k and 1M): S&P as `scaleac_state.train` fires
it (every `--shrink-perturb-interval` env steps, t mod T_R = 0), SR-SAC's resets as `sac_rr.train`
decides them (`sac_rr.reset_is_due` at replay ratio 128 with `--reset-interval 2560000`, the
suite's learning starts from `sac_rr.suite_defaults`), the random warm-up shaded.
"""
import argparse
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import sac_rr  # noqa: E402
import scaleac_state  # noqa: E402

SUITES = {"MuJoCo (Humanoid-v5)": "Humanoid-v5", "DMC (humanoid-run)": "humanoid-run"}
SR_SAC = dict(replay_ratio=128, reset_interval=2_560_000)  # the paper's SR-SAC (README's presets)


def run_length(env_id: str) -> int:  # the task's --total-timesteps when the flag is not given
    return scaleac_state.resolve(scaleac_state.Args(env_id=env_id)).total_timesteps


def shrink_perturb_steps(env_id: str, total: int) -> list:
    args = scaleac_state.Args(env_id=env_id, total_timesteps=total)
    return [t for t in range(1, total + 1) if t % args.shrink_perturb_interval == 0]


def sr_sac_reset_steps(env_id: str, total: int) -> list:
    return reset_steps(sac_rr.Args(env_id=env_id, total_timesteps=total, **SR_SAC), total)


def reset_steps(args, last_step: int) -> list:
    """sac_rr.train's bookkeeping: replay_ratio updates at each step after learning_starts, then reset_is_due
    (on the Args with the suite defaults resolved, as train's)."""
    args = sac_rr.resolve(args)
    since, resets = 0, []
    for step in range(1, last_step + 1):
        if step > args.learning_starts:
            since += args.replay_ratio
        if sac_rr.reset_is_due(args, since, step, first=not resets):
            resets.append(step)
            since = 0
    return resets


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="docs/figures/timeline", help="output path without extension (.png)")
    args = parser.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(SUITES), 1, figsize=(10, 3.2), constrained_layout=True)
    for ax, (title, env_id) in zip(axes, SUITES.items()):
        total = run_length(env_id)
        learning_starts = scaleac_state.resolve(scaleac_state.Args(env_id=env_id)).learning_starts
        events = shrink_perturb_steps(env_id, total)
        resets = sr_sac_reset_steps(env_id, total)
        trained = [t for t in events if t > learning_starts]
        print(f"{title}: {len(events)} S&P events in {total} env steps ({len(trained)} after the "
              f"{learning_starts} random steps; first {events[:3]}); SR-SAC resets at {resets}")
        ax.axvspan(0, learning_starts, color="0.85", label="random warm-up")
        ax.eventplot([events, resets], lineoffsets=[1, 0], linelengths=0.6, linewidths=[0.5, 2.0],
                     colors=["tab:blue", "tab:red"])
        interval = scaleac_state.Args(env_id=env_id).shrink_perturb_interval
        ax.set_yticks([1, 0], [f"ScaleAC S&P\n(every {interval:,})", f"SR-SAC reset\n(RR {SR_SAC['replay_ratio']})"])
        ax.set_xlim(0, total)
        ax.set_title(title, fontsize=9, loc="left")
    axes[-1].set_xlabel("env steps")
    axes[0].legend(loc="upper right", fontsize=8)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    fig.savefig(f"{args.out}.png", dpi=110)
    print(f"wrote {args.out}.png")


if __name__ == "__main__":
    main()
