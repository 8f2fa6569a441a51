"""What a new user meets first (issue 13): every bad input refused in one line naming the flag,
before a run directory exists; the ecosystem's DMC spelling accepted; a failed start leaves nothing."""
import importlib.util
import json
import os
import re
import subprocess
import sys

import pytest
import torch

import sac_rr
import scaleac_pixel as px
import scaleac_state as sa
from conftest import trained
from test_sac_rr import tiny_args as sac_args
from test_scaleac_pixel import tiny_args as pixel_args
from test_scaleac_state import tiny_args as state_args

SCRIPTS = {"sac_rr": (sac_rr, sac_args), "scaleac_state": (sa, state_args), "scaleac_pixel": (px, pixel_args)}


def cases():
    for name in SCRIPTS:
        yield name, dict(hidden_dim=0), "--hidden-dim"
        yield name, dict(batch_size=0), "--batch-size"
        yield name, dict(total_timesteps=100, learning_starts=100), "--learning-starts"  # no update would ever run
        yield name, dict(buffer_size=16, batch_size=32), "--batch-size"  # more than the replay holds
        yield name, dict(total_timesteps=300, learning_starts=10, batch_size=301, buffer_size=1000), "--batch-size"
    for name in ("sac_rr", "scaleac_state"):
        yield name, dict(buffer_size=0), "--buffer-size"
        yield name, dict(q_lr=0.0), "--q-lr"
        yield name, dict(policy_lr=-1e-4), "--policy-lr"
        yield name, dict(alpha_lr=0.0), "--alpha-lr"
        yield name, dict(total_timesteps=3000, learning_starts=None), "--learning-starts"  # the suite default, 5000
    yield "scaleac_state", dict(num_critics=0, num_min_critics=0), "--num-min-critics"  # 1 <= M <= N: N >= 1
    # choice flags set from Python (tyro checks them on the CLI only); these fell back to a default silently
    yield "sac_rr", dict(network_style="sr_sac"), "--network-style"
    yield "scaleac_state", dict(network_style="jaxrl"), "--network-style"
    yield "scaleac_state", dict(shrink_perturb_networks="both"), "--shrink-perturb-networks"
    yield "scaleac_state", dict(shrink_perturb_targets="reset"), "--shrink-perturb-targets"
    yield "scaleac_pixel", dict(actor_q="max"), "--actor-q"
    yield "scaleac_pixel", dict(shrink_perturb_optimizer="zero"), "--shrink-perturb-optimizer"
    yield "scaleac_pixel", dict(feature_dim=0), "--feature-dim"
    yield "scaleac_pixel", dict(buffer_size=1), "--buffer-size"
    yield "scaleac_pixel", dict(frame_stack=0), "--frame-stack"
    # None from Python where the field is not Optional (it used to be a TypeError deep inside the run)
    for name in SCRIPTS:
        yield name, dict(gamma=None), "--gamma"
        yield name, dict(env_id=None), "--env-id"
        yield name, dict(seed=None), "--seed"
        yield name, dict(torch_deterministic=None), "--torch-deterministic"


@pytest.mark.parametrize("script, overrides, flag", list(cases()))
def test_size_and_consistency_flags_are_refused(script, overrides, flag):
    module, make_args = SCRIPTS[script]
    with pytest.raises(ValueError, match=f"^{flag} must be") as error:
        module.validate_args(make_args(**overrides))
    assert "\n" not in str(error.value)


@pytest.mark.parametrize("script", list(SCRIPTS))
def test_the_defaults_pass(script):
    module, make_args = SCRIPTS[script]
    module.validate_args(make_args())
    # None where the field is Optional means the suite's or the task's default
    optional = dict(n_step=None, lr=None) if script == "scaleac_pixel" else dict(learning_starts=None, total_timesteps=6000)
    module.validate_args(make_args(**optional))
    module.validate_args(make_args(total_timesteps=None))  # the task's length


@pytest.mark.parametrize("script", list(SCRIPTS))
def test_track_without_wandb_names_the_extra(script, monkeypatch):
    module, make_args = SCRIPTS[script]
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    with pytest.raises(ValueError, match=r"^--track .*pip install -e '\.\[track\]'"):
        module.validate_args(make_args(track=True))


@pytest.mark.parametrize("script", list(SCRIPTS))
def test_track_with_a_wandb_folder_but_no_wandb_is_refused_in_one_line(script, tmp_path, monkeypatch):
    """W&B leaves a ./wandb/ folder of run files, which Python finds as a namespace package named wandb: with
    wandb absent, --track is refused naming the install command (not an AttributeError at wandb.init); a
    stand-in for an installed wandb beside the same folder passes."""
    import importlib.machinery
    import types

    module, make_args = SCRIPTS[script]
    (tmp_path / "wandb").mkdir()
    monkeypatch.syspath_prepend(str(tmp_path))
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: real(name, *a) if name != "wandb" else
                        importlib.machinery.PathFinder.find_spec("wandb", [str(tmp_path)]))
    with pytest.raises(ValueError) as error:
        module.validate_args(make_args(track=True))
    assert str(error.value).startswith("--track must be used with wandb installed") and "\n" not in str(error.value)
    assert "pip install -e '.[track]'" in str(error.value)
    installed = types.ModuleType("wandb")
    installed.__spec__ = importlib.machinery.ModuleSpec("wandb", None, origin="site-packages/wandb/__init__.py")
    monkeypatch.setattr(importlib.util, "find_spec", real)
    monkeypatch.setitem(sys.modules, "wandb", installed)
    module.validate_args(make_args(track=True))


@pytest.mark.skipif(importlib.util.find_spec("wandb") is None, reason="needs wandb (the track extra)")
def test_a_tracked_run_runs_with_the_real_wandb_offline(tmp_path, script_path):
    """The real wandb (offline: no server): a tracked run ends and leaves its offline W&B run."""
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_DIR": str(tmp_path), "WANDB_SILENT": "true"}
    result = subprocess.run([sys.executable, script_path("sac_rr.py"), "--env-id", "InvertedPendulum-v5",
                             "--total-timesteps", "110", "--learning-starts", "100", "--batch-size", "16",
                             "--hidden-dim", "16", "--eval-interval", "110", "--eval-episodes", "1", "--track",
                             "--wandb-tags", "mine", "--num-threads", "1", "--no-progress-bar"], cwd=tmp_path,
                            env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    wandb_id = json.loads(next((tmp_path / "runs").glob("*/config.json")).read_text())["wandb_id"]
    assert list((tmp_path / "wandb").glob(f"offline-run-*-{wandb_id}"))  # the run's own id


def stand_in_wandb(monkeypatch) -> list:
    """A wandb module that records the kwargs of each wandb.init call (the list returned)."""
    import importlib.machinery
    import types

    calls = []
    fake = types.ModuleType("wandb")
    fake.__spec__ = importlib.machinery.ModuleSpec("wandb", None)
    fake.init = lambda **kwargs: calls.append(kwargs)
    fake.define_metric = lambda name, step_metric: None
    monkeypatch.setitem(sys.modules, "wandb", fake)
    return calls


def test_wandb_tags_from_the_flag_and_from_wandb_tags_join_the_runs_own(tmp_path, monkeypatch):
    """--wandb-tags a,b and W&B's own WANDB_TAGS (which wandb.init(tags=...) would otherwise override) add to
    the tags the run sets itself (exp_name, env id, rrK), each once, in order."""
    calls = stand_in_wandb(monkeypatch)
    monkeypatch.setenv("WANDB_TAGS", "sweep7, a")
    monkeypatch.chdir(tmp_path)
    trained(sac_rr, sac_args(total_timesteps=210, learning_starts=200, track=True, wandb_tags="a,b"))
    assert calls[0]["tags"] == ["sac", "Hopper-v5", "rr1", "a", "b", "sweep7"]
    monkeypatch.delenv("WANDB_TAGS")
    trained(sac_rr, sac_args(total_timesteps=210, learning_starts=200, track=True))
    assert calls[1]["tags"] == ["sac", "Hopper-v5", "rr1"]


@pytest.mark.parametrize("script", list(SCRIPTS))
def test_one_exp_name_per_algorithm_however_it_is_launched(script):
    """A plain run, --method <the script's first method> and the sweep's entry for it record one exp_name, the
    method's: openrlbenchmark and W&B find the algorithm under one name."""
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmark"))
    import sweep

    module = SCRIPTS[script][0]
    first = list(module.METHODS)[0]
    env_id = "cartpole-swingup" if script == "scaleac_pixel" else "Hopper-v5"
    point, = sweep.expand_grid({"methods": [first], "env_ids": [env_id], "replay_ratios": [1], "seeds": [1]})
    names = {module.resolve(module.parse_args([])).exp_name, module.resolve(module.parse_args(["--method", first])).exp_name,
             module.resolve(module.Args()).exp_name, module.resolve(module.parse_args(point.argv(0))).exp_name}
    assert names == {first}


@pytest.mark.parametrize("script, argv, says", [
    ("scaleac_state", ["--method", "sr-sac"], "--method sr-sac: a method of sac_rr.py (python sac_rr.py --method sr-sac)"),
    ("sac_rr", ["--method=drqv2"], "--method drqv2: a method of scaleac_pixel.py"),
    ("scaleac_pixel", ["--method", "redq"], "--method redq: a method of scaleac_state.py"),
])
def test_a_method_of_another_script_names_the_script_that_runs_it(script, argv, says):
    module = SCRIPTS[script][0]
    with pytest.raises(module.FlagError, match="^" + re.escape(says)):
        module.parse_args(argv)
    assert set(module.SCRIPT_OF_METHOD) == set(sac_rr.METHODS) | set(sa.METHODS) | set(px.METHODS)
    assert {m for m, s in module.SCRIPT_OF_METHOD.items() if s == f"{script}.py"} == set(module.METHODS)


@pytest.mark.parametrize("script, env_id, suggestion", [
    ("scaleac_state", "Humanod-v5", "Humanoid-v5"), ("sac_rr", "hopper-hopp", "hopper-hop"),
    ("scaleac_pixel", "hopper-hopp", "hopper-hop"), ("scaleac_pixel", "walkr-walk", "walker-walk")])
def test_a_mistyped_env_id_says_did_you_mean(script, env_id, suggestion, rendering):
    module, make_args = SCRIPTS[script]
    with pytest.raises(module.FlagError, match=f"^--env-id must be .*; did you mean {suggestion}\\?$"):
        module.validate_args(make_args(env_id=env_id))


@pytest.mark.parametrize("script, argv, words", [
    ("sac_rr.py", ["--hidden-dim", "0"], ["--hidden-dim", ">= 1"]),
    ("scaleac_state.py", ["--total-timesteps", "3000"], ["--learning-starts", "5000", "3000"]),
    ("scaleac_pixel.py", ["--batch-size", "512", "--buffer-size", "100"], ["--batch-size", "100"]),
])
def test_bad_input_on_the_command_line_is_one_line_and_makes_nothing(tmp_path, script_path, script, argv, words):
    """What tyro cannot know (ranges, flags that contradict each other): our one line naming the flag."""
    result = subprocess.run([sys.executable, script_path(script), *argv], cwd=tmp_path, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and all(word in lines[0] for word in words), result.stderr
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("script, argv, words", [
    ("sac_rr.py", ["--hidden-dim", "abc"], ["--hidden-dim", "abc", "INT"]),
    ("scaleac_state.py", ["--shrink-perturb-networks", "foo"], ["--shrink-perturb-networks", "critic+actor"]),
    ("scaleac_state.py", ["--learning-starts", "x"], ["--learning-starts"]),
    ("scaleac_pixel.py", ["--hiden-dim", "3"], ["--hiden-dim", "--hidden-dim INT"]),
    ("scaleac_pixel.py", ["--seed"], ["--seed"]),
    ("scaleac_state.py", ["--replay-ratio", "0.5"], ["--replay-ratio", "0.5", "INT", "scaleac_pixel.py"]),
    ("sac_rr.py", ["--replay-ratio=0.25"], ["--replay-ratio", "0.25", "INT", "scaleac_pixel.py"]),
])
def test_what_tyro_cannot_read_is_tyros_message_and_makes_nothing(tmp_path, script_path, script, argv, words):
    """A wrong type, an unknown flag, a bad choice, a missing value: tyro's own message (CleanRL's
    convention), which names the flag and what it takes; nothing is created."""
    result = subprocess.run([sys.executable, script_path(script), *argv], cwd=tmp_path, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert all(word in result.stderr for word in words), result.stderr
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("script", ["sac_rr.py", "scaleac_state.py", "scaleac_pixel.py"])
def test_an_error_we_did_not_foresee_keeps_its_traceback(tmp_path, script_path, script):
    """Only our own errors (a bad flag, a checkpoint, a non-finite value) are one line: a ValueError
    from a library, or from a reader's edit of the algorithm, prints its whole traceback."""
    planted = ("import random, runpy, sys\n"
               "def broken(*args): raise ValueError('planted inside the run')\n"
               "random.seed = broken  # seed_everything's first call, after the flag checks\n"
               f"sys.argv = [{script_path(script)!r}, '--total-timesteps', '300', '--learning-starts', '10', '--batch-size', '8']\n"
               f"runpy.run_path({script_path(script)!r}, run_name='__main__')\n")
    result = subprocess.run([sys.executable, "-c", planted], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert result.returncode == 1
    assert "Traceback (most recent call last)" in result.stderr and "in seed_everything" in result.stderr
    assert result.stderr.strip().splitlines()[-1] == "ValueError: planted inside the run"


@pytest.mark.parametrize("script", ["sac_rr.py", "scaleac_state.py", "scaleac_pixel.py"])
def test_help_still_prints_the_flags(tmp_path, script_path, script):
    result = subprocess.run([sys.executable, script_path(script), "--help"], cwd=tmp_path, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0 and "--replay-ratio" in result.stdout and not result.stderr


@pytest.mark.parametrize("script, env_id, canonical", [
    ("sac_rr", "dm_control/hopper-hop-v0", "hopper-hop"),
    ("scaleac_state", "dm_control/cartpole-swingup-v0", "cartpole-swingup"),
    ("scaleac_pixel", "dm_control/walker-stand-v0", "walker-stand"),
    ("scaleac_state", "Hopper-v5", "Hopper-v5"),
])
def test_the_ecosystem_spelling_of_dmc_tasks_is_accepted(script, env_id, canonical):
    module, make_args = SCRIPTS[script]
    args = make_args(env_id=env_id)
    assert args.env_id == canonical  # resolved once, so run names, suite defaults and checkpoints see one id
    module.validate_args(args)


@pytest.mark.parametrize("script", list(SCRIPTS))
def test_a_failed_start_leaves_no_run_directory(script, tmp_path, monkeypatch):
    module, make_args = SCRIPTS[script]

    def broken_env(*args, **kwargs):
        raise RuntimeError("the simulator would not start")

    monkeypatch.setattr(module, "make_env", broken_env)
    with pytest.raises(RuntimeError, match="would not start"):
        trained(module, make_args())
    assert not os.path.exists(tmp_path / "runs")


@pytest.mark.slow
def test_capture_video_records_the_first_episode_of_each_evaluation_and_uploads_it(tmp_path, monkeypatch,
                                                                                    rendering):
    """--capture-video: one video per evaluation, of its first episode only, named by the env step, playing
    at the env's rate; with --track each goes to W&B at its env step (`global_step`, the videos' step metric),
    in the W&B run the run's first start made (its id in config.json and the checkpoint: a resume goes on in
    it, another run never appends to it), grouped and tagged by method, env and replay ratio (a stand-in
    wandb module records the calls)."""
    import dataclasses
    import importlib.machinery
    import json
    import types

    from moviepy import VideoFileClip

    calls = []
    fake = types.ModuleType("wandb")
    fake.__spec__ = importlib.machinery.ModuleSpec("wandb", None)
    fake.init = lambda **kwargs: calls.append(("init", kwargs))
    fake.define_metric = lambda name, step_metric: calls.append(("define_metric", name, step_metric))
    fake.Video = lambda path, format: ("Video", path, format)
    fake.log = lambda values, commit=True: calls.append(("log", values, commit))
    monkeypatch.setitem(sys.modules, "wandb", fake)
    episode_steps = 20
    args = sac_args(total_timesteps=300, learning_starts=250, eval_interval=150, eval_episodes=2, exp_name="sac",
                    max_episode_steps=episode_steps, capture_video=True, track=True)
    out = trained(sac_rr, args)
    run_name = os.path.basename(out["run_dir"])
    videos = sorted((tmp_path / "videos" / run_name).iterdir())
    assert [v.name for v in videos] == ["eval_150.mp4", "eval_300.mp4"]
    fps = sac_rr.make_env("Hopper-v5", 0).metadata["render_fps"]
    with VideoFileClip(str(videos[0])) as clip:  # one episode of at most 20 steps at Hopper's 125 fps, not both
        assert clip.fps == pytest.approx(fps, rel=0.01) and 0 < clip.duration <= episode_steps / fps + 0.05
    wandb_id = json.loads((tmp_path / out["run_dir"] / "config.json").read_text())["wandb_id"]
    assert torch.load(out["checkpoint_path"], weights_only=True)["wandb_id"] == wandb_id
    init = calls[0][1]
    assert (init["id"], init["resume"], init["name"], init["group"]) == (wandb_id, "never", run_name, "sac")
    assert init["tags"] == ["sac", "Hopper-v5", "rr1"] and init["sync_tensorboard"]
    assert calls[1] == ("define_metric", "videos/*", "global_step")
    uploads = [call[1:] for call in calls if call[0] == "log"]
    assert uploads == [({"videos/eval": ("Video", os.path.join("videos", run_name, f"eval_{step}.mp4"), "mp4"),
                         "global_step": step}, True) for step in (150, 300)]  # each its own row at its step
    calls.clear()
    trained(sac_rr, dataclasses.replace(args, resume=out["run_dir"], total_timesteps=450))
    assert (calls[0][1]["id"], calls[0][1]["resume"]) == (wandb_id, "allow")  # the same W&B run goes on
    calls.clear()
    trained(sac_rr, dataclasses.replace(args, run_name=run_name), run_dir=str(tmp_path / "elsewhere" / run_name))
    assert calls[0][1]["name"] == run_name and calls[0][1]["id"] != wandb_id  # same name, another W&B run


@pytest.mark.slow
def test_a_resumed_capture_video_run_still_renders(tmp_path, monkeypatch, script_path, rendering):
    """The rendering backend follows the flags the run uses, which --resume merges from the
    checkpoint: resuming a --capture-video run from the command line records its next video
    (a backend chosen from the command line alone, before the merge, would be MUJOCO_GL=disable)."""
    monkeypatch.chdir(tmp_path)
    out = trained(sac_rr, sac_args(total_timesteps=240, learning_starts=200, eval_interval=240, eval_episodes=1,
                                max_episode_steps=20, capture_video=True))
    env = {key: value for key, value in os.environ.items() if key != "MUJOCO_GL"}
    result = subprocess.run([sys.executable, script_path("sac_rr.py"), "--resume", out["run_dir"],
                             "--total-timesteps", "480"],
                            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    videos = sorted(path.name for path in (tmp_path / "videos" / os.path.basename(out["run_dir"])).iterdir())
    assert videos == ["eval_240.mp4", "eval_480.mp4"]


def test_a_tracked_pixel_run_has_its_own_wandb_run_grouped_by_method(tmp_path, monkeypatch, rendering):
    """The pixel script's W&B run as the state scripts' (the test above): an id of its own in config.json and
    the checkpoint, never appending to another run, grouped and tagged by method, env and replay ratio."""
    calls = stand_in_wandb(monkeypatch)
    out = trained(px, pixel_args(track=True, exp_name="drqv2", replay_ratio=0.5))
    wandb_id = json.loads((tmp_path / out["run_dir"] / "config.json").read_text())["wandb_id"]
    assert torch.load(out["checkpoint_path"], weights_only=True)["wandb_id"] == wandb_id
    assert (calls[0]["id"], calls[0]["resume"], calls[0]["group"]) == (wandb_id, "never", "drqv2")
    assert calls[0]["tags"] == ["drqv2", out["args"].env_id, "rr0.5"]


# -- the paper's methods by name (--method), and other codebases' spellings ----------------------
README_PRESETS = {  # the README's table of the paper's methods: what each preset must equal
    "sac_rr": {"sac": "", "sac-critic-rr": "--policy-update-interval 20",
               "sr-sac": "--replay-ratio 128 --reset-interval 2560000"},
    "scaleac_state": {"scaleac": "", "redq": "--replay-ratio 20 --policy-update-interval 20 --no-shrink-perturb "
                                             "--no-amplitude-scaling",
                      "scaleac-no-sp": "--no-shrink-perturb", "scaleac-no-ras": "--no-amplitude-scaling"},
    "scaleac_pixel": {"visual-scaleac": "", "drqv2": "--num-critics 2 --replay-ratio 0.5 --no-shrink-perturb "
                                                     "--actor-q min",
                      "adaptive-rr": "--num-critics 2 --replay-ratio 0.5 --no-shrink-perturb --actor-q min "
                                     "--adaptive-rr"}}


@pytest.mark.parametrize("script", list(SCRIPTS))
def test_method_presets_are_the_readmes_flags_and_every_flag_still_wins(script):
    """--method NAME: the README's flags of that method as the defaults, its name as --exp-name and in the
    Args (config.json's flags), any flag typed overriding; the sweep runs each method as its preset; the
    Literal of --method (what --help lists) is the METHODS table."""
    import shlex
    import typing

    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmark"))
    import sweep

    module = SCRIPTS[script][0]
    assert list(module.METHODS) == list(README_PRESETS[script])
    assert typing.get_args(typing.get_type_hints(module.Args)["method"]) == tuple(module.METHODS)
    for method, flags in README_PRESETS[script].items():
        preset, by_hand = module.parse_args(["--method", method]), module.parse_args(shlex.split(flags))
        assert (preset.method, preset.exp_name) == (method, method)
        assert by_hand.method == module.Args().method  # the flags typed by hand run under the default method
        assert {**vars(preset), "method": by_hand.method, "exp_name": by_hand.exp_name} == vars(by_hand)
        python = module.resolve(module.Args(method=method))  # the same settings from Python, no parse_args
        assert {**vars(python), "method": by_hand.method, "exp_name": by_hand.exp_name} == vars(module.resolve(by_hand))
        assert sweep.METHODS[method] == (f"{script}.py", ["--method", method])
    first = list(module.METHODS)[1]
    typed = module.parse_args(["--method", first, "--replay-ratio", "5", "--exp-name", "mine"])
    assert (typed.replay_ratio, typed.exp_name) == (5, "mine")
    with open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "README.md")) as f:
        readme = f.read()
    for method, flags in README_PRESETS[script].items():  # the README's table shows both ways
        assert f"`--method {method}`" + (f" = `{flags}`" if flags else "") in readme, method
    assert {name for name, (path, _) in sweep.METHODS.items() if path == f"{script}.py"} == set(module.METHODS)


@pytest.mark.parametrize("script, typed, says", [
    ("sac_rr", "--alpha 0.2", "--init-temperature"), ("sac_rr", "--tau=0.005", "--rho 0.995"),
    ("scaleac_state", "--alpha 0.2", "--shrink-perturb-alpha"), ("scaleac_state", "--tau 0.005", "--rho 0.995"),
    ("scaleac_pixel", "--rho 0.99", "--tau 0.01"), ("scaleac_pixel", "--alpha 0.2", "--shrink-perturb-alpha")])
def test_cleanrl_spellings_are_refused_naming_the_flag_to_use(script, typed, says):
    module = SCRIPTS[script][0]
    with pytest.raises(module.FlagError, match=f"^{typed.split('=')[0].split()[0]}: not a flag here; ") as error:
        module.parse_args(["--env-id", "Hopper-v5", *typed.split()])
    assert says in str(error.value)


@pytest.mark.parametrize("script, argv, shown", [
    ("scaleac_state.py", ["--method", "redq"], {"--replay-ratio INT": "20", "--policy-update-interval INT": "20"}),
    ("scaleac_state.py", ["--env-id", "humanoid-run"], {"--replay-ratio INT": "256"}),
    ("sac_rr.py", ["--method", "sr-sac"], {"--replay-ratio INT": "128", "--reset-interval INT": "2560000"}),
    ("scaleac_pixel.py", ["--method", "drqv2"], {"--replay-ratio FLOAT": "0.5", "--num-critics INT": "2"})])
def test_help_shows_the_methods_defaults_in_two_groups(script, argv, shown, capsys):
    """--method NAME --help (and --env-id's task) shows that method's values as the defaults, in two groups:
    the paper's settings and the run's; the flags keep their names (a bool its --no- form)."""
    module = SCRIPTS[script.removesuffix(".py")][0]
    with pytest.raises(SystemExit) as exit_code:
        module.parse_args([*argv, "--help"])
    assert exit_code.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # the boxes' line breaks and borders aside
    text = re.sub(r"[│╭╮╰╯─]+", " ", text)
    text = " ".join(text.split())
    assert "algorithm options" in text and "run options" in text
    assert text.index("algorithm options") < text.index("--replay-ratio") < text.index("run options") < \
        text.index("--eval-interval") < text.index("--checkpoint-interval")
    assert script == "sac_rr.py" or "--shrink-perturb, --no-shrink-perturb" in text
    for flag, value in shown.items():
        after = text[text.index(flag):]
        assert after[:after.index("(default:") + 30].split("(default: ")[1].startswith(value + ")"), flag
