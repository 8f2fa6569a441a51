"""benchmark/sweep.py (grids on submitit) and benchmark/plot.py (the paper's figures from the logs)."""
import json
import os
import pickle
import re
import shlex
import signal
import shutil
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch

from conftest import ROOT, trained

sys.path.insert(0, os.path.join(ROOT, "benchmark"))
import plot  # noqa: E402
import sweep  # noqa: E402

TINY = ("--total-timesteps 60 --learning-starts 50 --hidden-dim 16 --batch-size 16 --eval-interval 30 "
        "--eval-episodes 1 --dormant-interval 30 --max-episode-steps 20 --log-interval 10")


def run_sweep(*argv):
    return subprocess.run([sys.executable, os.path.join(ROOT, "benchmark", "sweep.py"), *argv], capture_output=True,
                          text=True, timeout=600)


# ------------------------------------------------------------------------------------------
# sweep.py
# ------------------------------------------------------------------------------------------
def test_dry_run_prints_every_command_of_the_grid(tmp_path):
    result = run_sweep("--methods", "scaleac", "redq", "scaleac-no-ras", "--env-ids", "Hopper-v5", "dog-run",
                       "--replay-ratios", "8", "32", "--seeds", "1", "2", "--variant", "a=--shrink-perturb-alpha 0.6",
                       "--variant", "b=--shrink-perturb-alpha 0.7", "--flags", "--total-timesteps 12000",
                       "--out", str(tmp_path), "--dry-run")
    assert result.returncode == 0, result.stderr
    commands = [line for line in result.stdout.splitlines() if not line.startswith("#")]
    assert len(commands) == 3 * 2 * 2 * 2 * 2
    names = set()
    for line in commands:
        argv = shlex.split(line.split("&& ", 1)[1].rstrip(")"))
        name = argv[argv.index("--run-name") + 1]
        names.add(name)
        method, env_id, ratio, seed, variant = name.split("__")
        assert argv[argv.index("--env-id") + 1] == env_id and f"rr{argv[argv.index('--replay-ratio') + 1]}" == ratio
        assert argv[argv.index("--num-threads") + 1] == "1"  # one torch thread per run on this machine
        assert argv[argv.index("--total-timesteps") + 1] == "12000"
        assert argv[argv.index("--shrink-perturb-alpha") + 1] == {"a": "0.6", "b": "0.7"}[variant]
        script = os.path.basename(argv[1])
        assert script == sweep.METHODS[method][0]
        for flag in sweep.METHODS[method][1]:
            assert flag in argv  # each baseline exactly as the presets give it
    assert len(names) == len(commands)


def test_a_variant_with_the_default_flags_is_the_run_without_it():
    """Appendix F's alpha0.8, T_R2000 and z0.8-1.2 are ScaleAC's defaults: each such point is the plain
    scaleac run of Figures 2 / 4 (one run directory, one command), labelled as its variant in its grid."""
    grid = {"methods": ["scaleac"], "env_ids": ["Hopper-v5"], "replay_ratios": [64], "seeds": [1],
            "variants": {"alpha0.5": "--shrink-perturb-alpha 0.5", "alpha0.8": "--shrink-perturb-alpha 0.8"}}
    changed, default = sweep.expand_grid(grid)
    plain, = sweep.expand_grid({k: v for k, v in grid.items() if k != "variants"})
    assert changed.name == "scaleac__Hopper-v5__rr64__s1__alpha0.5" and changed.label == "alpha0.5"
    assert default.name == plain.name == "scaleac__Hopper-v5__rr64__s1" and default.label == "alpha0.8"
    assert default.argv(1) == plain.argv(1)
    shared = {}
    for name in ("paper_fig2.json", "paper_fig4.json", "paper_appF_alpha.json", "paper_appF_reset_interval.json",
                 "paper_appF_amplitude.json"):
        for point in sweep.expand_grid(json.load(open(os.path.join(ROOT, "benchmark", "sweeps", name)))):
            shared.setdefault(point.name, []).append((name, point.label))
    for variant, grid_name in [("alpha0.8", "paper_appF_alpha.json"), ("T_R2000", "paper_appF_reset_interval.json"),
                               ("z0.8-1.2", "paper_appF_amplitude.json")]:
        runs = [name for name, grids in shared.items() if (grid_name, variant) in grids]
        assert len(runs) == 18  # 3 tasks x 6 seeds, each also a run of Figure 2 (Hopper) or 4 (dog-*)
        assert all(grids[0][0] in ("paper_fig2.json", "paper_fig4.json") for name in runs for grids in [shared[name]])


def test_a_run_directory_made_with_other_flags_is_refused_not_skipped(tmp_path):
    """A shrunk trial under the same --out leaves a run of the same name: the grid's dry run (and its
    run) names the flags that differ instead of taking it as finished."""
    point, = sweep.expand_grid({"methods": ["sac"], "env_ids": ["Hopper-v5"], "replay_ratios": [1], "seeds": [1],
                                "flags": "--total-timesteps 12000"})
    run_dir = tmp_path / "runs" / point.name
    run_dir.mkdir(parents=True)
    recorded = {**sweep.configuration(point), "num_threads": 1, "progress_bar": False, "resume": None}
    (run_dir / "config.json").write_text(json.dumps({"flags": recorded}))
    argv = ["--methods", "sac", "--env-ids", "Hopper-v5", "--replay-ratios", "1", "--seeds", "1", "--out",
            str(tmp_path), "--dry-run"]
    assert sweep.main([*argv, "--flags=--total-timesteps 12000"]) == 0  # the same flags: its run
    with pytest.raises(SystemExit, match=r"--total-timesteps 12000 \(the grid: 300000\)"):
        sweep.main([*argv, "--flags=--total-timesteps 300000"])


def test_each_run_is_named_by_its_method_and_an_earlier_run_of_it_still_counts(tmp_path):
    """openrlbenchmark and W&B group runs by exp_name: a sweep run's is its method (REDQ and ScaleAC are
    both scaleac_state.py). A run made before this, under the script's default exp_name, is the same
    run: exp_name names a run, it computes nothing."""
    points = sweep.expand_grid({"methods": ["redq", "scaleac"], "env_ids": ["Hopper-v5"], "replay_ratios": [20],
                                "seeds": [1]})
    for point in points:
        argv = point.argv(1)
        assert argv[argv.index("--exp-name") + 1] == point.method
        assert sweep.load_script(point.script).parse_args(argv).exp_name == point.method
    # runs made before: without --exp-name, and with the method's flags typed instead of its --method preset
    old_flags = {"scaleac": [], "redq": ["--policy-update-interval", "20", "--no-shrink-perturb",
                                         "--no-amplitude-scaling"]}
    module = sweep.load_script(points[0].script)
    for point in points:
        run_dir = tmp_path / "runs" / point.name
        run_dir.mkdir(parents=True)
        argv = point.argv(1)
        argv[argv.index("--exp-name"):argv.index("--method") + 2] = old_flags[point.method]
        plain = vars(module.parse_args(argv))  # today a plain run is its method's, under the method's name
        assert plain["exp_name"] == plain["method"] == "scaleac"
        before = {**plain, "exp_name": "scaleac_state", "method": None}  # what config.json recorded before 2026-12-25
        (run_dir / "config.json").write_text(json.dumps({"flags": json.loads(json.dumps(before))}))
        assert sweep.recorded_mismatch(str(run_dir), point) is None


def test_bad_grid_is_refused_in_one_line(tmp_path):
    result = run_sweep("--methods", "scaleac", "nope", "--env-ids", "Hopper-v5", "--replay-ratios", "8",
                       "--seeds", "1", "--dry-run", "--out", str(tmp_path))
    assert result.returncode != 0
    assert result.stderr.strip().splitlines()[-1].startswith("error: --methods: unknown nope")
    grid = tmp_path / "grid.json"
    grid.write_text(json.dumps({"methods": ["sac"], "env_ids": ["Hopper-v5"], "replay_ratios": [1, 2],
                                "seeds": [1]}))
    result = run_sweep("--grid", str(grid), "--dry-run", "--out", str(tmp_path))
    assert result.returncode == 0 and result.stdout.count("--run-name") == 2


@pytest.mark.slow
@pytest.mark.parametrize("runs_per_gpu", [1, 2])
def test_local_sweep_runs_exports_and_skips_what_finished(tmp_path, runs_per_gpu):
    """Each run its own job, or (--runs-per-gpu 2) both in one job through submitit's local executor."""
    argv = ["--methods", "sac", "scaleac-no-sp", "--env-ids", "Hopper-v5", "--replay-ratios", "2", "--seeds", "3",
            "--flags", TINY, "--out", str(tmp_path), "--parallel", str(2 // runs_per_gpu),
            "--runs-per-gpu", str(runs_per_gpu)]
    result = run_sweep(*argv)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "2 to run" in result.stdout
    for name in ["sac__Hopper-v5__rr2__s3", "scaleac-no-sp__Hopper-v5__rr2__s3"]:
        run_dir = tmp_path / "runs" / name
        info = json.loads((run_dir / "run.json").read_text())
        assert info["finished"] and info["seed"] == 3 and info["replay_ratio"] == 2.0
        assert len(info["commit"]) >= 40 and "cores" in info["machine"]
        config = json.loads((run_dir / "config.json").read_text())  # the script's: what ran, resolved
        assert config["flags"]["seed"] == 3 and config["resolved"]["suite"] == "mujoco"
        rows = (run_dir / "scalars.csv").read_text().splitlines()
        assert rows[0] == "tag,step,value"
        tags = {row.split(",")[0] for row in rows[1:]}
        assert {"eval/episodic_return", "dormant/critic", "charts/gradient_updates"} <= tags
        updates = [row for row in rows if row.startswith("charts/gradient_updates,60,")]
        assert updates == ["charts/gradient_updates,60,20"]  # 10 learning steps at replay ratio 2
    again = run_sweep(*argv)
    assert again.returncode == 0 and "2 finished before, 0 to run" in again.stdout


@pytest.mark.slow
def test_a_preempted_job_checkpoints_and_its_requeue_resumes(tmp_path):
    point = sweep.Point("sac", "Hopper-v5", 1, 5, flags=shlex.split(
        "--total-timesteps 3000 --learning-starts 400 --hidden-dim 16 --batch-size 16 --eval-interval 0 "
        "--dormant-interval 0 --max-episode-steps 50 --checkpoint-interval 500"))
    job = sweep.RunJob(point, str(tmp_path), threads=1)
    errors = []
    thread = threading.Thread(target=lambda: errors.append(_capture(job)))
    thread.start()
    run_dir = tmp_path / "runs" / point.name
    deadline = time.time() + 120
    while time.time() < deadline and not (run_dir / "checkpoint.pt").exists():  # the first, past learning_starts
        time.sleep(0.01)
    requeued = job.checkpoint()  # what submitit calls on SIGUSR2 (pre-emption, time limit)
    thread.join(timeout=120)
    assert errors and "stopped by signal 15" in str(errors[0])  # the script stopped on SIGTERM (not a failure) ...
    step = torch.load(run_dir / "checkpoint.pt", weights_only=True)["run"]["global_step"]
    assert 500 <= step < 3000  # ... and checkpointed mid-run
    assert not json.loads((run_dir / "run.json").read_text())["finished"]
    assert "--resume" in sweep.command(point, str(tmp_path), 1)
    print(requeued.function())  # the requeued job resumes the run to its end
    info = json.loads((run_dir / "run.json").read_text())
    assert info["finished"] and "--resume" in info["command"] and "--resume" not in info["first_command"]
    final = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert final["run"]["global_step"] == 3000
    assert sweep.RunJob(point, str(tmp_path), 1)().endswith("skipped")
    # the same point never stopped: the same end (steps, updates, what was logged when). The
    # parameters differ: a SIGTERM lands mid-episode, and the resumed run starts a new episode there
    # (docs/checkpoints.md); only a resume from a periodic checkpoint is bit-identical.
    sweep.RunJob(point, str(tmp_path / "unstopped"), 1)()
    other_dir = tmp_path / "unstopped" / "runs" / point.name
    unstopped = torch.load(other_dir / "checkpoint.pt", weights_only=True)
    assert final["run"]["critic_updates"] == unstopped["run"]["critic_updates"] == 2600
    mine, theirs = plot.read_scalars(str(run_dir)), plot.read_scalars(str(other_dir))
    assert mine.keys() == theirs.keys()
    for tag in ["losses/qf_loss", "charts/gradient_updates"]:
        np.testing.assert_array_equal(mine[tag][0], theirs[tag][0])
    np.testing.assert_array_equal(mine["charts/gradient_updates"][1], theirs["charts/gradient_updates"][1])


def test_run_info_counts_the_wall_time_while_the_run_goes(tmp_path, monkeypatch):
    """A sweep killed mid-run (a session's end) must keep what its runs took so far: run.json's
    wall_s grows while the process runs, and adds each stretch once."""
    monkeypatch.setattr(sweep, "RUN_INFO_INTERVAL_S", 0.05)
    monkeypatch.setattr(sweep, "command", lambda point, out, threads: [
        sys.executable, "-c", "import sys, time; time.sleep(1.5); sys.exit(3)"])
    point = sweep.Point("sac", "Hopper-v5", 1, 7)
    job = sweep.RunJob(point, str(tmp_path), threads=1)
    outcome = []
    started = time.time()
    thread = threading.Thread(target=lambda: outcome.append(_capture(job)))
    thread.start()
    info_path = tmp_path / "runs" / point.name / "run.json"
    seen = []
    while thread.is_alive():
        if info_path.exists():  # replaced whole, never seen half-written
            seen.append(json.loads(info_path.read_text())["wall_s"])
        time.sleep(0.02)
    elapsed = time.time() - started
    assert "exited with 3" in str(outcome[0])
    assert any(0 < wall < 1.4 for wall in seen)  # written before the process ended
    info = json.loads(info_path.read_text())
    assert not info["finished"] and 1.4 <= info["wall_s"] <= elapsed + 0.1  # each stretch counted once


def _capture(job):  # the thread's outcome: its return value or its exception
    try:
        return job()
    except Exception as error:  # noqa: BLE001 - the test inspects it
        return error


def _fake_slurm(tmp_path, monkeypatch) -> None:
    """Stand-ins for srun (submitit looks for it before it builds a Slurm executor) and sbatch, which keeps the
    submission file submitit writes as tmp_path/submitted.sh."""
    fake_bin = tmp_path / "bin"
    fake_bin.mkdir()
    (fake_bin / "srun").write_text("#!/bin/sh\nexit 0\n")
    (fake_bin / "sbatch").write_text(f'#!/bin/sh\ncp "$1" {tmp_path}/submitted.sh\necho "Submitted batch job 4242"\n')
    for tool in ("srun", "sbatch"):
        (fake_bin / tool).chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake_bin}{os.pathsep}{os.environ['PATH']}")


def test_slurm_submission_is_one_job_array_with_the_resources(tmp_path, monkeypatch):
    """Without a cluster: a stand-in sbatch keeps the submission file submitit writes."""
    _fake_slurm(tmp_path, monkeypatch)
    argv = ["--methods", "scaleac", "redq", "--env-ids", "Hopper-v5", "--replay-ratios", "64", "--seeds", "1", "2",
            "--executor", "slurm", "--partition", "gpu", "--gpus", "1", "--cpus", "4", "--mem-gb", "32",
            "--time-min", "600", "--parallel", "3", "--account", "rl-lab", "--qos", "high", "--constraint", "h100",
            "--out", str(tmp_path / "out")]
    args, _ = sweep.parse_args(argv)
    assert args.threads == 4  # one torch thread per allotted CPU
    assert sweep.main(argv) == 0
    text = (tmp_path / "submitted.sh").read_text()
    for line in ["#SBATCH --array=0-3%3", "#SBATCH --cpus-per-task=4", "#SBATCH --gpus-per-node=1",
                 "#SBATCH --mem=32GB", "#SBATCH --time=600", "#SBATCH --partition=gpu", "#SBATCH --account=rl-lab",
                 "#SBATCH --qos=high", "#SBATCH --constraint=h100",
                 f"#SBATCH --signal=USR2@{sweep.CHECKPOINT_WAIT_S}"]:  # time for a pixel run's big checkpoint
        assert line in text, line
    assert "submitit.core._submit" in text  # each array task unpickles and runs one RunJob
    pickles = list((tmp_path / "out" / "submitit").rglob("*submitted.pkl"))
    assert len(pickles) == 4  # methods x seeds
    jobs = [pickle.load(open(p, "rb")) for p in pickles]
    names = sorted(job.function.point.name for job in jobs)
    assert names == sorted(f"{m}__Hopper-v5__rr64__s{s}" for m in ("redq", "scaleac") for s in (1, 2))
    assert all("--num-threads" in sweep.command(job.function.point, args.out, 4) for job in jobs)


def test_slurm_without_slurm_is_one_line(tmp_path):
    result = run_sweep("--methods", "sac", "--env-ids", "Hopper-v5", "--replay-ratios", "1", "--seeds", "1",
                       "--executor", "slurm", "--out", str(tmp_path))
    if result.returncode == 0:
        pytest.skip("this machine has Slurm")
    assert result.stderr.strip().splitlines() == [
        "error: --executor slurm: no Slurm here (submitit: Could not detect \"srun\", are you indeed on a slurm cluster?)"]


# ------------------------------------------------------------------------------------------
# plot.py
# ------------------------------------------------------------------------------------------
def fake_run(root, method, env_id, seed, values, ratio=8, variant="", tag="eval/episodic_return", config=None):
    name = f"{method}__{env_id}__rr{ratio}__s{seed}" + (f"__{variant}" if variant else "")
    run_dir = root / "runs" / name
    run_dir.mkdir(parents=True)
    rows = ["tag,step,value"] + [f"{tag},{5000 * (i + 1)},{v}" for i, v in enumerate(values)]
    (run_dir / "scalars.csv").write_text("\n".join(rows) + "\n")
    (run_dir / "run.json").write_text(json.dumps({"method": method, "env_id": env_id, "replay_ratio": float(ratio),
                                                  "seed": seed, "variant": variant, "script": "scaleac_state.py",
                                                  "command": "--x", "commit": "abc", "machine": "test", "finished": True}))
    if config is not None:
        (run_dir / "config.json").write_text(json.dumps(config))


def test_curves_mean_range_table_and_files(tmp_path, capsys):
    finals = {"scaleac": [100.0, 200.0, 300.0], "redq": [50.0, 60.0, 70.0]}
    for method, last in finals.items():
        for seed, value in enumerate(last, start=1):
            fake_run(tmp_path, method, "Hopper-v5", seed, [value / 2, value])
    out = tmp_path / "fig" / "curves"
    assert plot.main([str(tmp_path), "--kind", "curves", "--out", str(out), "--table-steps", "10000"]) == 0
    for ext in ("png", "pdf", "json"):
        assert (tmp_path / "fig" / f"curves.{ext}").stat().st_size > 0
    text = capsys.readouterr().out.splitlines()
    header = next(line for line in text if line.startswith("| task | step |")).split("|")
    row = next(line for line in text if line.startswith("| Hopper-v5 | 10000 |")).split("|")
    cells = {header[i].strip(): row[i].strip() for i in range(3, len(header) - 1)}
    scaleac_cell, redq_cell = cells["scaleac"], cells["redq"]
    assert scaleac_cell.startswith("200 [") and scaleac_cell.endswith("(n=3)")
    low, high = (float(x) for x in scaleac_cell.split("[")[1].split("]")[0].split(","))
    assert (low, high) == (100, 300)  # the seeds' range, as the header says
    assert "[seeds' min, max]" in next(line for line in text if line.startswith("**"))
    assert redq_cell.startswith("60 [")
    meta = json.loads((tmp_path / "fig" / "curves.json").read_text())
    assert meta["seeds"] == [1, 2, 3] and meta["commits"] == ["abc"] and "plot_command" in meta


def test_curves_are_told_apart_by_a_resolved_flag_of_config_json(tmp_path, capsys):
    """A results folder says what its runs were (config.json): --label groups by a flag as the
    script resolved it, and the figure's JSON lists every resolved setting and the runs without one."""
    for seed in (1, 2):
        for actor_q, value in (("mean", 100.0), ("min", 40.0)):
            fake_run(tmp_path / actor_q, "sac", "Hopper-v5", seed, [value, value + seed],
                     config={"flags": {"actor_q": "auto" if actor_q == "mean" else "min"},
                             "resolved": {"actor_q": actor_q, "network_style": "redq"}})
    fake_run(tmp_path / "old", "redq", "Hopper-v5", 1, [1.0, 2.0])  # from before config.json
    out = tmp_path / "fig"
    assert plot.main([str(tmp_path / "mean"), str(tmp_path / "min"), "--label", "actor_q", "--out", str(out),
                      "--table-steps", "10000"]) == 0
    header = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| task | step |"))
    assert "sac actor_q=mean" in header and "sac actor_q=min" in header
    assert plot.main([str(tmp_path), "--out", str(out)]) == 0
    meta = json.loads((tmp_path / "fig.json").read_text())
    assert meta["resolved"] == {"actor_q": ["mean", "min"], "network_style": ["redq"]}
    assert meta["runs_without_config"] == 1
    with pytest.raises(SystemExit, match="--label must be one of .* 'actor-q'"):
        plot.main([str(tmp_path), "--label", "actor-q", "--out", str(out)])


@pytest.mark.slow
def test_runs_started_by_hand_plot_without_run_json(tmp_path, monkeypatch, capsys):
    """Two runs of a script started by hand (config.json and event files, no sweep's run.json) make a figure,
    the method and env from config.json; so does a run whose only log is a TensorBoard file with CleanRL's
    charts/episodic_return (another codebase's), the method and env from CleanRL's run name or the flags."""
    import scaleac_state as sa
    from torch.utils.tensorboard import SummaryWriter

    monkeypatch.chdir(tmp_path)
    for seed in (1, 2):
        sa.train(sa.Args(env_id="InvertedPendulum-v5", total_timesteps=120, learning_starts=100, batch_size=16,
                         hidden_dim=16, num_critics=2, replay_ratio=2, eval_interval=60, eval_episodes=1,
                         dormant_interval=0, progress_bar=False, seed=seed))
    assert not list((tmp_path / "runs").glob("*/run.json"))
    out = tmp_path / "by_hand"
    assert plot.main([str(tmp_path / "runs"), "--out", str(out), "--table-steps", "120"]) == 0
    assert (tmp_path / "by_hand.png").stat().st_size > 0
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| InvertedPendulum-v5 | 120"))
    assert "(n=2)" in row
    assert json.loads((tmp_path / "by_hand.json").read_text())["seeds"] == [1, 2]

    other = tmp_path / "other" / "HalfCheetah-v4__sac_continuous_action__3__1700000000"
    with SummaryWriter(str(other)) as writer:
        for step, value in [(1000, -1.0), (2000, 5.0), (3000, 9.0)]:
            writer.add_scalar("charts/episodic_return", value, step)
    assert plot.main([str(tmp_path / "other"), "--metric", "charts/episodic_return", "--out",
                      str(tmp_path / "other_fig"), "--table-steps", "3000"]) == 0
    text = capsys.readouterr().out
    assert "sac_continuous_action" in text and "| HalfCheetah-v4 | 3000 | 9" in text
    unnamed = tmp_path / "unnamed" / "my_run"
    with SummaryWriter(str(unnamed)) as writer:
        writer.add_scalar("charts/episodic_return", 1.0, 1000)
    with pytest.raises(SystemExit, match="give --method and --env-id"):
        plot.main([str(tmp_path / "unnamed"), "--metric", "charts/episodic_return", "--out", str(tmp_path / "u")])
    assert plot.main([str(tmp_path / "unnamed"), "--metric", "charts/episodic_return", "--method", "mine",
                      "--env-id", "Hopper-v5", "--out", str(tmp_path / "u")]) == 0


def test_published_reference_curves_are_drawn_beside_the_runs(tmp_path, capsys):
    """A peer's per-seed curves (benchmark/reference/*.csv) join the figure and the table as their own
    group, only for the tasks our runs cover, and --max-step cuts every curve at the same step."""
    for seed, value in [(1, 100.0), (2, 300.0)]:
        fake_run(tmp_path, "sr-sac", "cheetah-run", seed, [value / 2, value, 2 * value])
    reference = tmp_path / "theirs.csv"
    reference.write_text("method,env_id,replay_ratio,seed,step,eval/episodic_return\n"
                         + "".join(f"sr-sac-authors,cheetah-run,8,{seed},{step},{value}\n"
                                   for seed, base in [(0, 10.0), (1, 30.0)]
                                   for step, value in [(5000, base), (10000, 2 * base), (15000, 3 * base)])
                         + "redq-authors,walker-run,,0,5000,1.0\n")
    out = tmp_path / "fig"
    assert plot.main([str(tmp_path / "runs"), "--reference", str(reference), "--max-step", "10000",
                      "--out", str(out)]) == 0
    text = capsys.readouterr().out
    header = next(line for line in text.splitlines() if line.startswith("| task | step |"))
    assert "sr-sac-authors RR 8" in header and "walker-run" not in text and "redq-authors" not in header
    row = next(line for line in text.splitlines() if line.startswith("| cheetah-run | 10000 |")).split("|")
    assert row[3].strip().startswith("200 [") and row[4].strip().startswith("40 [")  # ours 100/300, theirs 20/60
    assert "| cheetah-run | 15000 |" not in text  # cut at --max-step
    meta = json.loads((tmp_path / "fig.json").read_text())
    assert meta["references"] == [str(reference)] and meta["seeds"] == [1, 2]  # the provenance is ours


def test_mean_and_range_over_seeds():
    values = np.array([[1.0, 10.0], [2.0, 10.0], [4.0, 10.0], [3.0, 10.0]])
    mean, low, high = plot.mean_and_range(values)
    np.testing.assert_allclose(mean, [2.5, 10.0])
    np.testing.assert_allclose(low, [1.0, 10.0])
    np.testing.assert_allclose(high, [4.0, 10.0])
    single = plot.mean_and_range(values[:1])
    assert single[1][0] == single[2][0] == 1.0  # one seed: no band to draw


def test_final_vs_rr_ablation_sensitivity_and_iqm(tmp_path, capsys):
    for ratio, base in [(8, 100.0), (32, 300.0)]:
        for seed in (1, 2):
            fake_run(tmp_path, "scaleac", "Hopper-v5", seed, [base + seed], ratio=ratio)
    assert plot.main([str(tmp_path), "--kind", "final-vs-rr", "--out", str(tmp_path / "f5")]) == 0
    text = capsys.readouterr().out
    assert "scaleac RR 8" in text and "101.5" in text and "301.5" in text
    assert plot.main([str(tmp_path), "--kind", "ablation", "--out", str(tmp_path / "f6")]) == 0
    assert (tmp_path / "f6.png").exists()
    other = tmp_path / "sens"
    for variant, value in [("alpha0.6", 5.0), ("alpha0.8", 9.0)]:
        for seed in (1, 2, 3):
            fake_run(other, "scaleac", "dog-run", seed, [value], variant=variant)
            fake_run(other, "scaleac", "dog-stand", seed, [2 * value], variant=variant)
    assert plot.main([str(other), "--kind", "sensitivity", "--out", str(tmp_path / "sens_fig")]) == 0
    assert "scaleac alpha0.8" in capsys.readouterr().out
    assert plot.main([str(other), "--kind", "curves", "--aggregate", "iqm", "--out", str(tmp_path / "iqm")]) == 0
    point, low, high = plot.iqm_and_ci(np.array([[0.5, 0.5], [0.5, 0.5], [1.0, 1.0]]))
    assert low <= point <= high and 0.5 <= point <= 1.0


@pytest.mark.slow
def test_event_files_and_exported_scalars_agree(tmp_path, capsys):
    """plot.py reads a run from its event files (tbparse) when it has no scalars.csv."""
    result = run_sweep("--methods", "sac", "--env-ids", "Hopper-v5", "--replay-ratios", "1", "--seeds", "1",
                       "--flags", TINY, "--out", str(tmp_path), "--parallel", "1")
    assert result.returncode == 0, result.stdout + result.stderr
    run_dir = tmp_path / "runs" / "sac__Hopper-v5__rr1__s1"
    from_csv = plot.read_scalars(str(run_dir))
    (run_dir / "scalars.csv").rename(tmp_path / "moved.csv")
    from_events = plot.read_scalars(str(run_dir))
    assert from_csv.keys() == from_events.keys()
    for tag in from_csv:
        np.testing.assert_array_equal(from_csv[tag][0], from_events[tag][0])
        np.testing.assert_allclose(from_csv[tag][1], from_events[tag][1], rtol=1e-5)
    # the table prints what was logged (one seed: the mean is the value, the interval collapses)
    capsys.readouterr()
    assert plot.main([str(tmp_path), "--metric", "eval/episodic_return", "dormant/critic", "--out",
                      str(tmp_path / "fig"), "--table-steps", "30", "60"]) == 0
    text = capsys.readouterr().out
    for tag in ["eval/episodic_return", "dormant/critic"]:
        steps, values = from_events[tag]
        for step in (30, 60):
            value = values[list(steps).index(step)]
            cell = f"{value:.4g} [{value:.4g}, {value:.4g}] (n=1)"
            section = text.split(f"**{tag}**")[1].split("**")[0]
            assert f"| Hopper-v5 | {step} | {cell} |" in section, (tag, step, section)


# ------------------------------------------------------------------------------------------
# untrained_returns.py
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("script, style", [("sac_rr", "sr-sac"), ("scaleac_state", "redq")])
def test_untrained_returns_reproduce_a_runs_evaluations_before_learning(tmp_path, monkeypatch, script, style):
    """untrained_returns.py rebuilds seed s's untrained actor: its numbers are the ones a real run
    logged at each evaluation before learning started (fails if the seeding, the build order or the
    evaluation seeds of the scripts drift from what it assumes)."""
    import importlib

    import untrained_returns
    module = importlib.import_module(script)
    monkeypatch.chdir(tmp_path)
    seed, episode_steps = 3, 25
    args = module.Args(env_id="cheetah-run", seed=seed, network_style=style, total_timesteps=90, learning_starts=70,
                       batch_size=16, eval_interval=30, eval_episodes=2, dormant_interval=0,
                       max_episode_steps=episode_steps, progress_bar=False, log_interval=10)
    logged = plot.read_scalars(trained(module, args)["run_dir"])["eval/episodic_return"]
    assert list(logged[0]) == [30, 60, 90]
    for step, value in zip(logged[0][:2], logged[1][:2]):  # 30 and 60: before learning starts at 70
        rebuilt = untrained_returns.untrained_returns("cheetah-run", seed, style, int(step), 2, episode_steps)
        assert rebuilt == pytest.approx(value, rel=1e-6), (step, rebuilt, value)
    # after learning the actor has moved: the untrained one no longer gives the logged value
    assert untrained_returns.untrained_returns("cheetah-run", seed, style, 90, 2, episode_steps) != pytest.approx(
        logged[1][2], rel=1e-6)


# ------------------------------------------------------------------------------------------
# The paper's figures as grids (benchmark/sweeps/paper_*.json)
# ------------------------------------------------------------------------------------------
PAPER_GRIDS = sorted(f for f in os.listdir(os.path.join(ROOT, "benchmark", "sweeps")) if f.startswith("paper_"))


def test_grid_parts_give_each_method_its_own_ratios_tasks_and_flags():
    grid = {"seeds": [1, 2], "flags": "--eval-episodes 5", "env_flags": {"Hopper-v5": "--total-timesteps 125000"},
            "env_ids": ["Hopper-v5", "dog-run"],
            "parts": [{"methods": ["sac"], "replay_ratios": [1]},
                      {"methods": ["scaleac"], "replay_ratios": [256], "env_ids": ["dog-run"],
                       "flags": "--total-timesteps 1000000"}]}
    points = sweep.expand_grid(grid)
    assert [p.name for p in points] == ["sac__Hopper-v5__rr1__s1", "sac__Hopper-v5__rr1__s2", "sac__dog-run__rr1__s1",
                                        "sac__dog-run__rr1__s2", "scaleac__dog-run__rr256__s1",
                                        "scaleac__dog-run__rr256__s2"]
    assert points[0].flags == ["--eval-episodes", "5", "--total-timesteps", "125000"]  # the grid's, then the task's
    assert points[2].flags == ["--eval-episodes", "5"]
    assert points[4].flags == ["--eval-episodes", "5", "--total-timesteps", "1000000"]  # and the part's
    for argv, names in [(["--methods", "scaleac"], ["scaleac__dog-run__rr256__s1", "scaleac__dog-run__rr256__s2"]),
                        (["--env-ids", "Hopper-v5", "--seeds", "3"], ["sac__Hopper-v5__rr1__s3"]),
                        (["--replay-ratios", "256", "--seeds", "1"], ["scaleac__dog-run__rr256__s1"])]:
        selected = sweep.expand_grid(select_from_command_line(grid, argv))  # among the parts' points
        assert [p.name for p in selected] == names, argv
    for bad, message in [({**grid, "env_id": ["x"]}, "unknown grid entries env_id"),
                         ({**grid, "parts": [{"methods": ["sac"], "replay_ratio": [1]}]}, "part 1: unknown entries"),
                         ({**grid, "parts": [{"methods": ["sac"], "replay_ratios": []}]}, "part 1: --replay-ratios"),
                         ({**grid, "parts": [{"methods": ["sac"], "replay_ratios": [0.5]}]}, "not a whole number")]:
        with pytest.raises(ValueError, match=message):
            sweep.expand_grid(bad)


def select_from_command_line(grid, argv):
    """The grid as sweep.py reads it with these command-line flags."""
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(grid, f)
    try:
        return sweep.parse_args(["--grid", f.name, *argv])[1]
    finally:
        os.remove(f.name)


def test_the_paper_grids_can_share_one_sweep_folder():
    """Where two paper grids name the same run, its command is the same: one --out for all of them
    runs it once and each figure plots it."""
    commands = {}
    for name in PAPER_GRIDS:
        for point in sweep.expand_grid(json.load(open(os.path.join(ROOT, "benchmark", "sweeps", name)))):
            argv = (point.script, sweep.configuration(point))
            assert commands.setdefault(point.name, argv) == argv, f"{point.name} differs in {name}"
    points = sum(len(sweep.expand_grid(json.load(open(os.path.join(ROOT, "benchmark", "sweeps", n)))))
                 for n in PAPER_GRIDS)
    assert len(commands) < points  # some runs are shared: the README's counts are these
    readme = " ".join(open(os.path.join(ROOT, "README.md")).read().split())
    assert f"the grids share {points - len(commands)} runs" in readme
    assert f"the {points:,} grid points are {len(commands):,} runs" in readme


def test_command_line_flags_are_added_after_a_grids_own(tmp_path):
    path = tmp_path / "grid.json"
    path.write_text(json.dumps({"methods": ["scaleac"], "env_ids": ["dog-run"], "replay_ratios": [64], "seeds": [1],
                                "flags": "--total-timesteps 1000000 --eval-episodes 5"}))
    _, grid = sweep.parse_args(["--grid", str(path), "--flags", "--total-timesteps 20000 --cudagraphs"])
    point, = sweep.expand_grid(grid)
    assert point.flags == ["--total-timesteps", "1000000", "--eval-episodes", "5", "--total-timesteps", "20000",
                           "--cudagraphs"]
    assert sweep.grid_cost([point])["updates"] == (20_000 - 10_000) * 64  # the later flag wins, as in tyro


def test_cost_counts_the_updates_each_script_makes():
    """Critic updates = (env steps - the learning starts the script resolves) x replay ratio; hours at
    the measured rates of the same script and actor interval, interpolated in the observation size."""
    rates = json.load(open(sweep.RATES))
    grid = {"seeds": [1], "parts": [
        {"methods": ["scaleac"], "env_ids": ["Hopper-v5"], "replay_ratios": [64], "flags": "--total-timesteps 125000"},
        {"methods": ["sac"], "env_ids": ["dog-run"], "replay_ratios": [1], "flags": "--total-timesteps 1000000"}]}
    hopper, dog = sweep.expand_grid(grid)
    assert sweep.grid_cost([hopper])["updates"] == (125_000 - 5000) * 64  # REDQ's 5000 random steps
    assert sweep.grid_cost([dog])["updates"] == 1_000_000 - 10_000  # SR-SAC's 10k on DMC
    rate = next(r["updates_per_s"] for r in rates["rows"] if r["row"] == "scaleac_state Hopper (11, 3) T_theta=20")
    assert sweep.grid_cost([hopper])["hours"] == pytest.approx(120_000 * 64 / rate / 3600)
    # DMC humanoid (67 observations, actor every update): between the measured Hopper (11) and dog (223) rows
    humanoid, = sweep.expand_grid({"methods": ["scaleac"], "env_ids": ["humanoid-run"], "replay_ratios": [256],
                                   "seeds": [1], "flags": "--total-timesteps 20000"})
    by_row = {r["row"]: r["updates_per_s"] for r in rates["rows"]}
    share = (67 - 11) / (223 - 11)
    seconds = (1 - share) / by_row["scaleac_state Hopper (11, 3) T_theta=1"] + share / by_row[
        "scaleac_state dog (223, 38) T_theta=1"]
    cost = sweep.grid_cost([humanoid])
    assert cost["hours"] == pytest.approx(10_000 * 256 * seconds / 3600)
    assert cost["rows"] == ["scaleac_state Hopper (11, 3) T_theta=1 .. scaleac_state dog (223, 38) T_theta=1"]
    pixel = sweep.expand_grid({"methods": ["adaptive-rr"], "env_ids": ["hopper-hop"], "replay_ratios": [0.5],
                               "seeds": [1], "flags": "--total-timesteps 12000"})
    assert sweep.grid_cost(pixel)["updates"] == (12_000 - 2000) * 2.0  # Adaptive RR at its higher ratio: a bound
    with pytest.raises(ValueError, match="refused these flags"):
        sweep.grid_cost(sweep.expand_grid({"methods": ["sac"], "env_ids": ["Hopper-v5"], "replay_ratios": [1],
                                           "seeds": [1], "flags": "--no-such-flag 1"}))


def test_rates_are_those_of_the_committed_benchmark_output():
    rates = json.load(open(sweep.RATES))
    with open(os.path.join(ROOT, "benchmark", "results", "update_speed_3d1b7c4.txt")) as f:
        measured = f.read()
    for row in rates["rows"]:
        assert f"{row['row']}: ours {row['updates_per_s']:g} upd/s" in measured


@pytest.mark.parametrize("name", PAPER_GRIDS)
def test_each_paper_grid_dry_runs_and_states_its_current_cost(name, tmp_path):
    path = os.path.join(ROOT, "benchmark", "sweeps", name)
    grid = json.load(open(path))
    points = sweep.expand_grid(grid)
    assert {p.seed for p in points} == {1, 2, 3, 4, 5, 6}
    result = run_sweep("--grid", path, "--dry-run", "--out", str(tmp_path))  # every point parsed by its script
    assert result.returncode == 0, result.stderr
    assert result.stdout.count("--run-name") == len(points) == len({p.name for p in points})
    cost = sweep.grid_cost(points)
    assert f"Cost: {sweep.cost_sentence(cost)}." in grid["about"]
    assert grid["plot"]["metrics"]
    readme = open(os.path.join(ROOT, "README.md")).read().splitlines()
    row, = [line for line in readme if f"`--grid benchmark/sweeps/{name}`" in line]  # its README row, current
    assert row.endswith("| " + " | ".join(sweep.cost_cells(cost)) + " |")


def test_a_paper_figure_from_a_grid_output(tmp_path, capsys):
    """plot.py --grid: only the grid's runs, its tasks as panels in its order, one row per metric,
    the mean over 6 seeds with a 95% bootstrap interval."""
    grid = {"seeds": [1, 2, 3, 4, 5, 6], "env_ids": ["walker-walk", "Hopper-v5"],
            "parts": [{"methods": ["scaleac"], "replay_ratios": [64]}, {"methods": ["sac"], "replay_ratios": [1]}],
            "plot": {"metrics": ["eval/episodic_return", "dormant/critic"], "label": "replay_ratio"}}
    path = tmp_path / "grid.json"
    path.write_text(json.dumps(grid))
    for point in sweep.expand_grid(grid):
        high = 6.0 if point.seed > 3 else 0.0  # seeds 1-3 end at 0, 4-6 at 6: mean 3
        value = high if point.method == "scaleac" else 1.0
        for tag in grid["plot"]["metrics"]:
            fake_run(tmp_path / tag.replace("/", "_"), point.method, point.env_id, point.seed, [value, value],
                     ratio=int(point.replay_ratio), tag=tag)
    fake_run(tmp_path / "other", "redq", "Hopper-v5", 1, [5.0, 5.0], ratio=20)  # not the grid's
    # one run directory per point: merge the two metrics' rows
    for point in sweep.expand_grid(grid):
        merged = tmp_path / "out" / "runs" / point.name
        merged.mkdir(parents=True)
        first, second = (tmp_path / t.replace("/", "_") / "runs" / point.name for t in grid["plot"]["metrics"])
        (merged / "run.json").write_text((first / "run.json").read_text())
        (merged / "scalars.csv").write_text((first / "scalars.csv").read_text()
                                            + "".join((second / "scalars.csv").read_text().splitlines(True)[1:]))
    shutil.copytree(tmp_path / "other" / "runs", tmp_path / "out" / "runs", dirs_exist_ok=True)
    out = tmp_path / "fig"
    assert plot.main([str(tmp_path / "out"), "--grid", str(path), "--out", str(out), "--table-steps", "10000"]) == 0
    text = capsys.readouterr().out
    assert "grid " + str(path) + ": 24 of its 24 runs found finished" in text
    assert "95% bootstrap CI of the mean over seeds" in text and "redq" not in text
    row = next(line for line in text.splitlines() if line.startswith("| walker-walk | 10000 |")).split("|")
    header = next(line for line in text.splitlines() if line.startswith("| task | step |")).split("|")
    cells = {header[i].strip(): row[i].strip() for i in range(3, len(header) - 1)}
    low, high = (float(x) for x in cells["scaleac RR 64"].split("[")[1].split("]")[0].split(","))
    assert cells["scaleac RR 64"].startswith("3 [") and 0.5 < low < 1.6 and 4.4 < high < 5.5  # not the range 0-6
    assert cells["sac RR 1"].startswith("1 [1, 1]")  # identical seeds: no width
    meta = json.loads((tmp_path / "fig.json").read_text())
    assert meta["grid"]["points"] == 24 and meta["runs"] == 24 and meta["seeds"] == [1, 2, 3, 4, 5, 6]
    runs, spec, _ = plot.grid_runs(str(path), plot.load_runs([str(tmp_path / "out")]))
    fig, _ = plot.plot_curves(runs, spec["metrics"], spec["label"], "none", "ci95")
    titles = [(ax.get_ylabel(), ax.get_title()) for ax in fig.axes if ax.get_visible()]
    assert titles == [(m, e) for m in spec["metrics"] for e in ["walker-walk", "Hopper-v5"]]
    fig, _ = plot.plot_curves(runs, spec["metrics"], spec["label"], "none", "ci95", columns=1,
                              names={"sac RR 1": "SAC"})
    rows = [(ax.get_ylabel(), ax.get_title()) for ax in fig.axes]  # one task a row, each metric's block in turn
    assert rows == [(m, e) for m in spec["metrics"] for e in ["walker-walk", "Hopper-v5"]]
    legends = [[t.get_text() for t in ax.get_legend().get_texts()] for ax in fig.axes]
    assert all(labels == ["scaleac RR 64 (n=6)", "SAC (n=6)"] for labels in legends)
    pairs = {(line.get_label(), line.get_color()) for ax in fig.axes for line in ax.get_lines()
             if "n=6" in line.get_label()}
    assert len(pairs) == 2  # a curve has one colour in every panel
    fake_run(tmp_path / "out2", "sac", "Hopper-v5", 1, [1.0, 1.0], ratio=1)  # a second sweep folder with a grid run
    with pytest.raises(SystemExit, match="found twice under the paths"):
        plot.main([str(tmp_path / "out"), str(tmp_path / "out2"), "--grid", str(path), "--out", str(out)])


def test_a_benchmark_run_writes_rates_the_cost_reads(tmp_path, monkeypatch):
    """benchmark/update_speed.py --rates-out (gpu_session.sh's stage 4 uses it): the rows it measured
    as a rates file that sweep.py --cost takes, so a GPU's rates give a grid's GPU-hours directly."""
    import update_speed

    monkeypatch.setattr(sys, "argv", ["update_speed.py", "--device", "cuda"])
    rows = [{"name": "scaleac_state Humanoid (348, 17) T_theta=20", "fast": 900.0},
            {"name": "scaleac_state Hopper T_theta=20, both sides with glibc defaults (one process)", "fast": 1.0},
            {"name": "sac_rr Hopper (11, 3)", "fast": 2000.0}]
    specs = {rows[0]["name"]: ("scaleac", dict(obs_dim=348, act_dim=17, policy_update_interval=20)),
             rows[1]["name"]: ("scaleac", dict(obs_dim=11, act_dim=3, policy_update_interval=20)),
             rows[2]["name"]: ("sac", dict(obs_dim=11, act_dim=3))}
    path = tmp_path / "rates.json"
    update_speed.write_rates(str(path), rows, specs, threads=1)
    written = json.loads(path.read_text())
    assert [r["row"] for r in written["rows"]] == [rows[0]["name"], rows[2]["name"]]  # not the one-process row
    grid = {"seeds": [1], "parts": [
        {"methods": ["scaleac"], "env_ids": ["Humanoid-v5"], "replay_ratios": [64], "flags": "--total-timesteps 6000"},
        {"methods": ["sac"], "env_ids": ["Hopper-v5"], "replay_ratios": [1], "flags": "--total-timesteps 7000"}]}
    cost = sweep.grid_cost(sweep.expand_grid(grid), str(path))
    assert cost["hours"] == pytest.approx((1000 * 64 / 900 + 2000 / 2000) / 3600)  # at the measured rows' rates
    assert cost["updates"] == 1000 * 64 + 2000 and written["device"] in sweep.cost_sentence(cost)


def test_a_failed_local_run_is_named_with_the_end_of_its_log(tmp_path):
    """The script's own error reaches the sweep's output with the run's name, not only a log path."""
    result = run_sweep("--methods", "sac", "--env-ids", "Hopper-v5", "--replay-ratios", "1", "--seeds", "1",
                       f"--flags={TINY} --q-lr -1", "--out", str(tmp_path), "--parallel", "1")
    assert result.returncode == 1
    failed = result.stdout.split("FAILED ", 1)[1].splitlines()
    assert failed[0].startswith("sac__Hopper-v5__rr1__s1 (log: ")
    # the script's message, then the line naming the run, its script and its exit status; not submitit's traceback
    assert [line.strip() for line in failed[1:3]] == ["error: --q-lr must be > 0 (got -1.0)",
                                                      "sac__Hopper-v5__rr1__s1: sac_rr.py exited with 1"]


@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGUSR2])
def test_a_run_stopped_by_a_signal_is_not_a_failed_job(tmp_path, monkeypatch, stop):
    """Pre-emption or scancel SIGTERMs the script too, and Slurm's time-limit warning (SIGUSR2) reaches
    it directly: it checkpoints and exits 128 + the signal; the job reports it stopped (a requeue or the
    next sweep resumes it) instead of failing."""
    point, = sweep.expand_grid({"methods": ["sac"], "env_ids": ["Hopper-v5"], "replay_ratios": [1], "seeds": [1]})
    exit_code = 128 + int(stop)
    monkeypatch.setattr(sweep, "command", lambda *a: [sys.executable, "-c", f"import sys; sys.exit({exit_code})"])
    stopped = sweep.RunJob(point, str(tmp_path), 1)()
    assert stopped.endswith(f"stopped by signal {int(stop)}; a requeue or the next sweep resumes it")
    monkeypatch.setattr(sweep, "command", lambda *a: [sys.executable, "-c", "import sys; sys.exit(3)"])
    with pytest.raises(RuntimeError, match="exited with 3"):
        sweep.RunJob(point, str(tmp_path), 1)()


def test_a_table_on_the_frame_axis_heads_its_column_frames():
    """Figure 7's grid plots against frames: its table's column says so (its values are frame counts)."""
    plotted = {("eval/episodic_return_by_frame", "cartpole-swingup", "drqv2"):
               (np.array([2000, 4000]), np.array([1.0, 2.0]), np.array([0.5, 1.5]), np.array([1.5, 2.5]), 3)}
    table = plot.curves_table(plotted, "eval/episodic_return_by_frame", [4000], x_label="frames")
    assert "| task | frames | drqv2 |" in table and "| cartpole-swingup | 4000 | 2 [1.5, 2.5] (n=3) |" in table
    assert "| task | step |" in plot.curves_table(plotted, "eval/episodic_return_by_frame", [4000])


def test_the_cost_says_which_rates_are_approximations():
    """The rates file has no sac_rr row with the actor every 20th update and no pixel row at batch 512:
    those points are priced at other rows' rates, and the cost says so."""
    points = sweep.expand_grid({"methods": ["sac-critic-rr", "sac"], "env_ids": ["Hopper-v5"], "replay_ratios": [8],
                                "seeds": [1]})
    notes = sweep.grid_cost(points)["approximations"]
    assert notes == ["sac-critic-rr: the actor every 20 updates, priced at the rate of the actor every 1 "
                     "(no row at its interval)"]
    walker, = sweep.expand_grid({"methods": ["drqv2"], "env_ids": ["walker-stand"], "replay_ratios": [1],
                                 "seeds": [1]})
    assert sweep.grid_cost([walker])["approximations"] == [
        "drqv2 on walker-stand: batch 512, priced at the rate of batch 256 (no row at its batch size)"]
    # Figure 2's Ant-v5 and Walker2d-v5 have no rows of their own: priced between the measured sizes, said so
    ant, = sweep.expand_grid({"methods": ["scaleac"], "env_ids": ["Ant-v5"], "replay_ratios": [64], "seeds": [1],
                              "flags": "--total-timesteps 300000"})
    assert sweep.grid_cost([ant])["approximations"] == [
        "Ant-v5 (observation size 105): no row measured on it; its rate interpolated by observation size from the "
        "scaleac_state Hopper (11, 3) T_theta=20 and scaleac_state dog (223, 38) T_theta=20 rows"]
    hopper, = sweep.expand_grid({"methods": ["scaleac"], "env_ids": ["Hopper-v5"], "replay_ratios": [64],
                                 "seeds": [1]})
    assert sweep.grid_cost([hopper])["approximations"] == []  # a measured task: no note


def test_run_json_keeps_the_gpu_peak_memory_a_run_logged(tmp_path):
    """What a GPU job of the run needs: the largest charts/gpu_peak_memory_gib the script logged (on CUDA
    only; a CPU run's run.json has none)."""
    from torch.utils.tensorboard import SummaryWriter

    for name, peaks in (("gpu", [1.5, 2.25, 2.0]), ("cpu", [])):
        with SummaryWriter(str(tmp_path / name)) as writer:
            writer.add_scalar("charts/SPS", 10.0, 1)
            for step, value in enumerate(peaks, 1):
                writer.add_scalar(sweep.GPU_PEAK_TAG, value, step)
        measured = sweep.export_scalars(str(tmp_path / name))
        assert measured == ({"gpu_peak_memory_gib": 2.25} if peaks else {})


# ------------------------------------------------------------------------------------------
# --runs-per-gpu: K runs in one job, sharing its GPU (CUDA MPS) and its CPUs
# ------------------------------------------------------------------------------------------
STAND_IN_RUN = ("import json, os, sys, time; start = time.time(); time.sleep(1.0); "
                "json.dump({{'pipe': os.environ.get('CUDA_MPS_PIPE_DIRECTORY'), 'threads': {threads}, "
                "'start': start, 'end': time.time()}}, open({path!r}, 'w')); sys.exit({code})")


def _fake_mps_control(tmp_path, monkeypatch, exit_code=0):
    """A stand-in nvidia-cuda-mps-control that logs each call: its arguments, its stdin, its pipe folder."""
    fake_bin = tmp_path / "bin"
    fake_bin.mkdir()
    log = tmp_path / "mps.log"
    tool = fake_bin / sweep.MPS_CONTROL
    tool.write_text(f'#!/bin/sh\nif [ "$1" = "-d" ]; then echo "start $CUDA_MPS_PIPE_DIRECTORY" >> {log}; '
                    f'exit {exit_code}; fi\nread line; echo "$line $CUDA_MPS_PIPE_DIRECTORY" >> {log}\n')
    tool.chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake_bin}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.delenv("CUDA_MPS_PIPE_DIRECTORY", raising=False)
    return log


def _stand_in_runs(tmp_path, monkeypatch, codes: dict):
    monkeypatch.setattr(sweep, "command", lambda point, out, threads: [sys.executable, "-c", STAND_IN_RUN.format(
        threads=threads, path=str(tmp_path / f"s{point.seed}.json"), code=codes.get(point.seed, 0))])
    monkeypatch.setattr(sweep, "export_scalars", lambda run_dir: {})  # the stand-ins log no scalars


def test_runs_per_gpu_puts_k_runs_at_once_in_one_job_with_its_own_mps_daemon(tmp_path, monkeypatch):
    mps_log = _fake_mps_control(tmp_path, monkeypatch)
    _stand_in_runs(tmp_path, monkeypatch, {})
    args, grid = sweep.parse_args(["--methods", "sac", "--env-ids", "Hopper-v5", "--replay-ratios", "1", "--seeds",
                                   "1", "2", "3", "--executor", "slurm", "--cpus", "4", "--runs-per-gpu", "2",
                                   "--out", str(tmp_path / "out")])
    jobs = sweep.make_jobs(sweep.expand_grid(grid), args)
    assert [[p.seed for p in job.points] for job in jobs] == [[1, 2], [3]]  # consecutive seeds, the rest alone
    mixed = sweep.make_jobs(sweep.expand_grid({**grid, "methods": ["sac", "sr-sac"]}), args)
    assert [[p.name.split("__rr")[0] + f"/{p.seed}" for p in job.points] for job in mixed] == [
        ["sac__Hopper-v5/1", "sac__Hopper-v5/2"], ["sac__Hopper-v5/3"],
        ["sr-sac__Hopper-v5/1", "sr-sac__Hopper-v5/2"], ["sr-sac__Hopper-v5/3"]]  # a job never mixes methods
    assert jobs[0]().splitlines() == ["sac__Hopper-v5__rr1__s1: done", "sac__Hopper-v5__rr1__s2: done"]
    runs = [json.loads((tmp_path / f"s{seed}.json").read_text()) for seed in (1, 2)]
    assert all(run["threads"] == 2 for run in runs)  # --cpus 4 split between the 2 runs
    assert runs[0]["start"] < runs[1]["end"] and runs[1]["start"] < runs[0]["end"]  # at once, not one after the other
    calls = mps_log.read_text().splitlines()
    pipe = runs[0]["pipe"]
    assert pipe and runs[1]["pipe"] == pipe and calls == [f"start {pipe}", f"quit {pipe}"]  # started, then stopped
    assert not os.path.exists(pipe)
    for flags in (["--no-mps"], []):  # turned off, or no daemon on the node: the runs go on without MPS
        if not flags:
            monkeypatch.setenv("PATH", os.environ["PATH"].split(os.pathsep, 1)[1])
        args, _ = sweep.parse_args(["--methods", "sac", "--runs-per-gpu", "2", *flags, "--out", str(tmp_path / "o")])
        sweep.make_jobs(sweep.expand_grid(grid), args)[0]()
        assert json.loads((tmp_path / "s1.json").read_text())["pipe"] is None
    assert len(mps_log.read_text().splitlines()) == 2


def test_a_run_stopped_before_its_process_started_does_not_start(tmp_path, monkeypatch):
    """A pre-emption while a shared job is still starting its runs: a run that had not started keeps the stop."""
    _stand_in_runs(tmp_path, monkeypatch, {})
    point, = sweep.expand_grid({"methods": ["sac"], "env_ids": ["Hopper-v5"], "replay_ratios": [1], "seeds": [1]})
    job = sweep.RunJob(point, str(tmp_path / "out"), 1)
    job.stop()
    assert job().endswith("stopped before it started; a requeue or the next sweep runs it")
    assert not (tmp_path / "s1.json").exists()


def test_a_daemon_that_fails_to_start_leaves_the_runs_without_mps(tmp_path, monkeypatch, capsys):
    _fake_mps_control(tmp_path, monkeypatch, exit_code=1)
    _stand_in_runs(tmp_path, monkeypatch, {})
    points = sweep.expand_grid({"methods": ["sac"], "env_ids": ["Hopper-v5"], "replay_ratios": [1], "seeds": [1, 2]})
    sweep.SharedJob(points, str(tmp_path / "out"), 1)()
    assert "CUDA MPS not started" in capsys.readouterr().out
    assert json.loads((tmp_path / "s1.json").read_text())["pipe"] is None


def test_a_failed_run_of_a_shared_job_fails_the_job_after_the_others_end(tmp_path, monkeypatch):
    _stand_in_runs(tmp_path, monkeypatch, {1: 3})
    points = sweep.expand_grid({"methods": ["sac"], "env_ids": ["Hopper-v5"], "replay_ratios": [1], "seeds": [1, 2]})
    job = sweep.SharedJob(points, str(tmp_path / "out"), 1, mps=False)
    with pytest.raises(RuntimeError, match=r"^sac__Hopper-v5__rr1__s1: -c exited with 3$"):  # -c: the stand-in
        job()
    assert (tmp_path / "s2.json").exists()  # the other run ended on its own
    assert json.loads((tmp_path / "out" / "runs" / points[1].name / "run.json").read_text())["finished"]
    assert job.failure_lines() == tuple(sweep.failure_line(p, "sac_rr.py") for p in points)


def test_a_shared_job_checkpoints_all_its_runs_and_requeues_them_together(tmp_path, monkeypatch):
    """On pre-emption submitit calls checkpoint(): every run gets SIGTERM at once (each checkpoints its
    step), and the requeued job holds the same runs."""
    stopped_by_sigterm = ("import signal, sys, time; signal.signal(signal.SIGTERM, lambda *a: sys.exit(143)); "
                          "time.sleep(60)")
    monkeypatch.setattr(sweep, "command", lambda point, out, threads: [sys.executable, "-c", stopped_by_sigterm])
    points = sweep.expand_grid({"methods": ["sac"], "env_ids": ["Hopper-v5"], "replay_ratios": [1], "seeds": [1, 2]})
    job = sweep.SharedJob(points, str(tmp_path), 1, mps=False)
    outcome = []
    thread = threading.Thread(target=lambda: outcome.append(_capture(job)))
    thread.start()
    deadline = time.time() + 60
    while time.time() < deadline and not (len(job.jobs) == 2 and all(j.process for j in job.jobs)):
        time.sleep(0.01)
    time.sleep(0.5)  # the stand-ins have set their handlers
    requeued = job.checkpoint()
    thread.join(timeout=60)
    assert outcome[0].splitlines() == [f"{p.name}: stopped by signal 15; a requeue or the next sweep resumes it"
                                       for p in points]
    again = pickle.loads(pickle.dumps(requeued)).function
    assert isinstance(again, sweep.SharedJob) and [p.name for p in again.points] == [p.name for p in points]
    assert again.jobs == [] and again.threads == 1 and again.mps is False


def test_runs_per_gpu_on_slurm_is_an_array_of_shared_jobs(tmp_path, monkeypatch):
    _fake_slurm(tmp_path, monkeypatch)
    argv = ["--methods", "redq", "--env-ids", "Hopper-v5", "--replay-ratios", "20", "--seeds", "1", "2", "3", "4",
            "5", "--executor", "slurm", "--gpus", "1", "--cpus", "8", "--runs-per-gpu", "4",
            "--out", str(tmp_path / "out")]
    assert sweep.main(argv) == 0
    assert "#SBATCH --array=0-1" in (tmp_path / "submitted.sh").read_text()  # 5 runs, 2 jobs
    pickles = list((tmp_path / "out" / "submitit").rglob("*submitted.pkl"))
    jobs = sorted((pickle.load(open(p, "rb")).function for p in pickles), key=lambda j: -len(j.points))
    assert [[p.seed for p in job.points] for job in jobs] == [[1, 2, 3, 4], [5]]
    assert all(job.threads == 2 and job.mps for job in jobs)
    result = run_sweep(*argv[:-2], "--cpus", "2", "--dry-run", "--out", str(tmp_path / "out"))
    assert result.returncode == 2 and "--cpus 2 is fewer than --runs-per-gpu 4: each run needs a CPU" in result.stderr


def test_the_cost_with_runs_per_gpu_says_what_it_leaves_to_measure():
    result = run_sweep("--methods", "redq", "--env-ids", "Hopper-v5", "--replay-ratios", "20", "--seeds", "1", "2",
                       "3", "--cost", "--runs-per-gpu", "2")
    assert result.returncode == 0, result.stderr
    last = result.stdout.splitlines()[-1]
    assert last.startswith("with --runs-per-gpu 2: 2 jobs of up to 2 runs instead of 3;")
    assert "benchmark/runs_per_gpu.py measures s" in last and "2 times a run's host and GPU memory" in last


def test_sweep_accepts_both_spellings_of_a_dmc_task(tmp_path):
    """dm_control/cheetah-run-v0 (Shimmy's, CleanRL's) is cheetah-run, as the scripts take it: one run name."""
    for spelling in ("dm_control/cheetah-run-v0", "cheetah-run"):
        point, = sweep.expand_grid({"methods": ["sac"], "env_ids": [spelling], "replay_ratios": [1], "seeds": [1],
                                    "env_flags": {spelling: "--total-timesteps 20000"}})
        assert point.env_id == "cheetah-run" and point.name == "sac__cheetah-run__rr1__s1"
        assert "--total-timesteps" in point.flags
    result = run_sweep("--methods", "sac", "--env-ids", "dm_control/cheetah-run-v0", "--replay-ratios", "1", "--seeds",
                       "1", "--flags=--total-timesteps 20000", "--dry-run", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    assert "--env-id cheetah-run" in result.stdout and "sac__cheetah-run__rr1__s1" in result.stdout


def test_appendix_f_variants_are_told_apart_by_wandb_tags_and_the_shared_run_stands_for_each_sweep(tmp_path):
    """Each Appendix F variant is tagged with its grid's label (alpha0.5, T_R500, z0.5-1.5); the run they share
    without a variant (alpha0.8 = T_R2000 = z0.8-1.2) is tagged with every sweep's label it stands for, however
    it is launched (Figure 2 runs it too); the dry run shows them; tags are not part of a run's configuration."""
    result = run_sweep("--grid", os.path.join(ROOT, "benchmark", "sweeps", "paper_appF_alpha.json"), "--env-ids",
                       "Hopper-v5", "--seeds", "1", "--dry-run", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    commands = dict(zip(re.findall(r"^# (\S+)", result.stdout, re.M), re.findall(r"^\(cd .*\)$", result.stdout, re.M)))
    assert "--wandb-tags alpha0.5" in commands["scaleac__Hopper-v5__rr64__s1__alpha0.5"]
    assert "--wandb-tags T_R2000,alpha0.8,z0.8-1.2" in commands["scaleac__Hopper-v5__rr64__s1"]
    for grid, label in (("paper_appF_reset_interval.json", "T_R500"), ("paper_appF_amplitude.json", "z0.5-1.5")):
        with open(os.path.join(ROOT, "benchmark", "sweeps", grid)) as f:
            points = sweep.expand_grid(json.load(f))
        assert any(p.wandb_tags == [label] for p in points)
        shared = next(p for p in points if p.name == "scaleac__Hopper-v5__rr64__s1")
        assert shared.wandb_tags == ["T_R2000", "alpha0.8", "z0.8-1.2"]
    with open(os.path.join(ROOT, "benchmark", "sweeps", "paper_fig2.json")) as f:
        fig2 = next(p for p in sweep.expand_grid(json.load(f)) if p.name == "scaleac__Hopper-v5__rr64__s1")
    assert fig2.wandb_tags == ["T_R2000", "alpha0.8", "z0.8-1.2"]
    assert "wandb_tags" not in sweep.configuration(fig2)


def test_a_resumed_sweep_run_is_still_its_grid_points_run(tmp_path, monkeypatch):
    """A sweep resumes a run with --resume alone; its config.json then records the flags as given (a None left
    None where it resolves as the run resolved it), so the next sweep call finds no mismatch with its point."""
    point, = sweep.expand_grid({"methods": ["scaleac"], "env_ids": ["Hopper-v5"], "replay_ratios": [2], "seeds": [1],
                                "flags": "--total-timesteps 120 --learning-starts 100 --batch-size 16 --hidden-dim 16 "
                                         "--num-critics 2 --eval-interval 0 --dormant-interval 0 --max-episode-steps 30"})
    module = sweep.load_script(point.script)
    monkeypatch.chdir(tmp_path)
    assert module.train(module.parse_args(point.argv(1))) == 0
    run_dir = str(tmp_path / "runs" / point.name)
    assert sweep.recorded_mismatch(run_dir, point) is None
    assert module.train(module.parse_args(["--resume", run_dir, "--no-progress-bar", "--num-threads", "1"])) == 0
    assert json.load(open(os.path.join(run_dir, "config.json")))["resumes"]  # it did resume
    assert sweep.recorded_mismatch(run_dir, point) is None
