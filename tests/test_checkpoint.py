"""Checkpoint and resume, non-finite guards, safe loading: all three scripts."""
import errno
import importlib.metadata
import dataclasses
import json
import os
import platform
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

import sac_rr
import scaleac_pixel as px
import scaleac_state as sa
from conftest import ROOT, checkpoints_doc_snippet, read_scalars, trained

COMMON = ["--env-id", "Hopper-v5", "--learning-starts", "200", "--max-episode-steps", "40", "--checkpoint-interval",
          "100", "--hidden-dim", "32", "--batch-size", "32", "--replay-ratio", "4", "--eval-interval", "700",
          "--eval-episodes", "1", "--dormant-interval", "350", "--log-interval", "50", "--num-threads", "1", "--seed", "7",
          "--no-progress-bar"]


def agent_tensors(checkpoint_path):
    state = torch.load(checkpoint_path, weights_only=True)

    def flatten(prefix, value, out):
        if torch.is_tensor(value):
            out[prefix] = value
        elif isinstance(value, dict):
            for k, v in value.items():
                flatten(f"{prefix}/{k}", v, out)
        elif isinstance(value, (list, tuple)):
            for i, v in enumerate(value):
                flatten(f"{prefix}/{i}", v, out)
        return out

    return flatten("agent", state["agent"], {}), state


def start(script, args, cwd):
    return subprocess.Popen([sys.executable, script, *args], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def run_dir_of(cwd, exp_name):
    (path,) = [p for p in (cwd / "runs").iterdir() if f"__{exp_name}__" in p.name]
    return path


PIXEL = ["--env-id", "cartpole-swingup", "--learning-starts", "30", "--max-episode-steps", "25",
         "--checkpoint-interval", "40", "--hidden-dim", "32", "--feature-dim", "16", "--batch-size", "8",
         "--replay-ratio", "1", "--num-critics", "3", "--shrink-perturb-interval", "35", "--eval-interval", "60",
         "--eval-episodes", "1", "--dormant-interval", "30", "--log-interval", "10", "--num-threads", "1",
         "--seed", "7", "--no-progress-bar", "--total-timesteps", "140"]
STATE_TOTAL = ["--total-timesteps", "500", "--learning-starts", "100", "--eval-interval", "400", "--dormant-interval",
               "250"]  # after COMMON's: the last value of a flag wins
# script, flags, the checkpoint counter that must show an event before the kill: the kill lands
# where the state is rich (reset / S&P done, optimizer moments restarted, targets moved since)
SIGKILL_CASES = {
    "sac_rr-Hopper": ("sac_rr.py", [*COMMON, *STATE_TOTAL, "--reset-interval", "300", "--reset-check-interval", "100"],
                      "reset_steps"),
    "sac_rr-cartpole": ("sac_rr.py", [*COMMON, *STATE_TOTAL, "--env-id", "cartpole-swingup", "--reset-interval", "300",
                                      "--reset-check-interval", "100"], "reset_steps"),
    "scaleac_state-Hopper": ("scaleac_state.py", [*COMMON, *STATE_TOTAL, "--shrink-perturb-interval", "150",
                                                  "--num-critics", "5"], "shrink_perturb_steps"),
    "scaleac_state-cartpole": ("scaleac_state.py", [*COMMON, *STATE_TOTAL, "--env-id", "cartpole-swingup",
                                                    "--shrink-perturb-interval", "150", "--num-critics", "5"],
                               "shrink_perturb_steps"),
    "scaleac_state-Hopper-layer-norm": ("scaleac_state.py", [*COMMON, *STATE_TOTAL, "--shrink-perturb-interval", "150",
                                                             "--num-critics", "5", "--critic-norm", "layer"],
                                        "shrink_perturb_steps"),  # RLPD's critics (issue 46)
    "scaleac_pixel-cartpole": ("scaleac_pixel.py", PIXEL, "shrink_perturb_steps"),
}


def kill_past_the_first_event(proc, run_glob, cwd, counter: str, timeout_s: float = 300.0) -> dict:
    """Polls the run's checkpoint (each new version once) and SIGKILLs the run as soon as one holds
    the first reset / S&P event; returns that checkpoint's counters."""
    deadline, seen = time.time() + timeout_s, None
    while time.time() < deadline and proc.poll() is None:
        found = list(cwd.glob(run_glob))
        if found and found[0].stat().st_mtime_ns != seen:
            seen = found[0].stat().st_mtime_ns
            run = torch.load(found[0], weights_only=True)["run"]
            if run[counter]:
                proc.send_signal(signal.SIGKILL)
                proc.wait(timeout=60)
                return run
        time.sleep(0.01)
    raise AssertionError(f"the run ended (rc {proc.poll()}) or timed out before a checkpoint held an event: "
                         "make it longer")


@pytest.mark.slow
@pytest.mark.parametrize("case", list(SIGKILL_CASES))
def test_sigkill_past_an_event_and_resume_is_bit_identical(tmp_path, script_path, case, request):
    """SIGKILL at a checkpoint that holds a reset (SR-SAC) or an S&P event, on MuJoCo and DMC state
    and on pixels; the resumed run ends bit-identical to the run left alone: parameters, optimizer
    state, replay contents, counters and every logged scalar. Only the pixel case renders."""
    name, flags, counter = SIGKILL_CASES[case]
    if name == "scaleac_pixel.py":
        request.getfixturevalue("rendering")
    script = script_path(name)
    full = start(script, [*flags, "--exp-name", "full"], tmp_path)
    assert full.wait(timeout=600) == 0, full.stderr.read()

    killed = start(script, [*flags, "--exp-name", "killed"], tmp_path)
    at_kill = kill_past_the_first_event(killed, "runs/*__killed__*/checkpoint.pt", tmp_path, counter)
    killed_dir = run_dir_of(tmp_path, "killed")
    assert torch.load(killed_dir / "checkpoint.pt", weights_only=True)["run"]["global_step"] == at_kill["global_step"]

    resumed = start(script, ["--resume", str(killed_dir), "--no-progress-bar"], tmp_path)
    assert resumed.wait(timeout=600) == 0, resumed.stderr.read()

    tensors_full, state_full = agent_tensors(run_dir_of(tmp_path, "full") / "checkpoint.pt")
    tensors_resumed, state_resumed = agent_tensors(killed_dir / "checkpoint.pt")
    assert state_resumed["run"] == state_full["run"]  # counters, the events' steps among them
    assert len(state_full["run"][counter]) > len(at_kill[counter])  # an event after the kill, too
    assert tensors_full.keys() == tensors_resumed.keys()
    for key in tensors_full:
        assert torch.equal(tensors_full[key], tensors_resumed[key]), key
    assert state_full["buffer"].keys() == state_resumed["buffer"].keys()
    for key, value in state_full["buffer"].items():
        if torch.is_tensor(value):
            assert torch.equal(value, state_resumed["buffer"][key]), key
        else:
            assert value == state_resumed["buffer"][key], key
    # the logs: the same tags with the same (step, value) pairs, none missing or doubled
    scalars_full = read_scalars(str(run_dir_of(tmp_path, "full")))
    scalars_resumed = read_scalars(str(killed_dir))
    assert scalars_full.keys() == scalars_resumed.keys()
    for tag in scalars_full:
        if tag != "charts/SPS":
            assert scalars_full[tag] == scalars_resumed[tag], tag
    assert [s for s, _ in scalars_resumed["charts/SPS"]] == [s for s, _ in scalars_full["charts/SPS"]]


@pytest.mark.slow
def test_sigterm_writes_a_checkpoint_and_the_run_resumes(tmp_path, script_path):
    script = script_path("scaleac_state.py")
    args = [*COMMON, "--total-timesteps", "3000", "--checkpoint-interval", "0", "--num-critics", "3", "--exp-name", "term"]
    proc = start(script, args, tmp_path)
    deadline = time.time() + 300
    while time.time() < deadline and not list((tmp_path / "runs").glob("*__term__*/events.out.tfevents.*")):
        time.sleep(0.05)
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=120) == 128 + signal.SIGTERM
    assert "resume with --resume" in proc.stderr.read()
    run_dir = run_dir_of(tmp_path, "term")
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    stopped_at = state["run"]["global_step"]
    assert 0 < stopped_at < 3000
    resumed = start(script, ["--resume", str(run_dir), "--total-timesteps", str(stopped_at + 50), "--no-progress-bar"],
                    tmp_path)
    assert resumed.wait(timeout=600) == 0, resumed.stderr.read()
    assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["run"]["global_step"] == stopped_at + 50


# ------------------------------------------------------------------------------------------
# In-process: exact resume of the pixel script, refusals, safe loading, guards
# ------------------------------------------------------------------------------------------
def pixel_args(**overrides):
    values = dict(env_id="cartpole-swingup", total_timesteps=80, learning_starts=30, batch_size=8, hidden_dim=32,
                  feature_dim=16, replay_ratio=1.0, num_critics=3, eval_interval=0, dormant_interval=0,
                  progress_bar=False, log_interval=10, max_episode_steps=25, checkpoint_interval=40,
                  shrink_perturb_interval=35)
    values.update(overrides)
    return px.Args(**values)


@pytest.mark.slow
def test_pixel_resume_restores_buffer_and_parameters_exactly(tmp_path, rendering):
    full = trained(px, pixel_args(exp_name="full"))
    first = trained(px, pixel_args(exp_name="part", total_timesteps=50))  # checkpoint at the episode end, step 50
    checkpoint = torch.load(first["checkpoint_path"], weights_only=True)
    assert checkpoint["run"]["global_step"] == 50
    # resuming with nothing left to do gives back exactly what was saved
    same = trained(px, pixel_args(exp_name="part", total_timesteps=50, resume=first["checkpoint_path"]))
    for key in px.BUFFER_FIELDS:
        assert torch.equal(getattr(same["buffer"], key)[: same["buffer"].size],
                           getattr(first["buffer"], key)[: first["buffer"].size]), key
    for (name, p), q in zip(same["agent"].encoder.named_parameters(), first["agent"].encoder.parameters()):
        assert torch.equal(p, q), name
    # continuing to 80 ends where the uninterrupted run ended
    resumed = trained(px, pixel_args(exp_name="part", resume=first["checkpoint_path"]))
    assert resumed["critic_updates"] == full["critic_updates"] == 50
    for net in ["encoder", "critic", "actor"]:
        for p, q in zip(getattr(resumed["agent"], net).parameters(), getattr(full["agent"], net).parameters()):
            assert torch.equal(p, q), net
    assert torch.equal(resumed["buffer"].frames[: resumed["buffer"].size], full["buffer"].frames[: full["buffer"].size])


def tiny_sac(**overrides):
    values = dict(env_id="Hopper-v5", total_timesteps=260, learning_starts=200, batch_size=16, hidden_dim=16,
                  eval_interval=0, dormant_interval=0, progress_bar=False, log_interval=50, max_episode_steps=30,
                  checkpoint_interval=50)
    values.update(overrides)
    return sac_rr.Args(**values)


def test_resume_refuses_another_script_env_or_flags(tmp_path, script_path):
    out = trained(sac_rr, tiny_sac())
    path = out["checkpoint_path"]
    with pytest.raises(sa.CheckpointError, match="written by sac_rr.py, not scaleac_state.py"):
        trained(sa, sa.Args(resume=path, progress_bar=False))
    with pytest.raises(sac_rr.CheckpointError, match="--env-id 'Walker2d-v5'"):
        trained(sac_rr, tiny_sac(env_id="Walker2d-v5", resume=path))
    with pytest.raises(sac_rr.CheckpointError, match="--replay-ratio 3"):
        trained(sac_rr, tiny_sac(replay_ratio=3, resume=path))
    # from the command line: one line naming the flag; resumable flags (total steps) may change
    result = subprocess.run([sys.executable, script_path("sac_rr.py"), "--resume", path, "--batch-size", "64"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "--batch-size 64 (checkpoint: 16)" in lines[0]
    result = subprocess.run([sys.executable, script_path("sac_rr.py"), "--resume", path, "--total-timesteps", "280",
                             "--num-threads", "1"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert torch.load(path, weights_only=True)["run"]["global_step"] == 280


def test_the_measurement_generator_is_a_cpu_one(tmp_path):
    """Across devices: the measurement generator's state is a CPU generator's (portable), and a CPU
    run saves no CUDA state."""
    out = trained(sac_rr, tiny_sac())
    state = torch.load(out["checkpoint_path"], weights_only=True)
    assert state["rng"]["measure_rng"].numel() == torch.Generator().get_state().numel() and "cuda" not in state["rng"]


def short_run(script: str):
    """(module, args, its output) of a short run of any of the three scripts."""
    if script == "scaleac_pixel":
        module, args = px, pixel_args(total_timesteps=50)
    else:
        module = sac_rr if script == "sac_rr" else sa
        args = module.Args(env_id="InvertedPendulum-v5", total_timesteps=260, learning_starts=200, batch_size=16,
                           hidden_dim=16, eval_interval=0, dormant_interval=0, progress_bar=False, checkpoint_interval=0)
    return module, args, trained(module, args)


@pytest.mark.parametrize("script", ["sac_rr", "scaleac_state", "scaleac_pixel"])
def test_resume_refuses_a_shorter_run_and_leaves_the_checkpoint_as_it_was(script, tmp_path, rendering, monkeypatch):
    """A run resumed with --total-timesteps below its checkpoint's step used to build a smaller
    replay, keep its newest rows, train zero steps and save over the checkpoint: transitions lost
    for good. It is refused, naming the flag and the step, before anything is written; so is a length
    left to the task (None) that resolves below the step (a checkpoint made before that default)."""
    module, args, out = short_run(script)
    path = out["checkpoint_path"]
    before, files = open(path, "rb").read(), sorted(os.listdir(out["run_dir"]))
    step = torch.load(path, weights_only=True)["run"]["global_step"]
    shorter = module.Args(**{**vars(args), "total_timesteps": step - 10, "resume": out["run_dir"]})
    with pytest.raises(module.FlagError, match=rf"^--total-timesteps must be at least the checkpoint's global_step "
                                               rf"\({step}\) \(got {step - 10}\)$"):
        trained(module, shorter)
    if module is px:
        monkeypatch.setitem(px.TRAIN_FRAMES, px.difficulty(args.env_id), (step - 10) * args.action_repeat)
    else:
        monkeypatch.setattr(module, "MUJOCO_TIMESTEPS", step - 10)  # InvertedPendulum's length, were it this short
    with pytest.raises(module.FlagError, match=rf"^--total-timesteps must be at least the checkpoint's global_step "
                                               rf"\({step}\) \(got {step - 10}\)$"):
        trained(module, module.Args(**{**vars(shorter), "total_timesteps": None}))
    assert open(path, "rb").read() == before and sorted(os.listdir(out["run_dir"])) == files
    same = trained(module, module.Args(**{**vars(shorter), "total_timesteps": step}))  # nothing left to do: allowed
    assert same["buffer"].size == out["buffer"].size


@pytest.mark.parametrize("script", ["sac_rr", "scaleac_state", "scaleac_pixel"])
def test_the_run_directory_says_what_ran_and_what_a_resume_changed(script, tmp_path, rendering, monkeypatch):
    """config.json: every flag, the suite defaults resolved from them (--actor-q, --network-style,
    ...), torch's version and the commit, so a results folder says what its runs were; a resume
    records the flags it changed and their old values."""
    module, args, out = short_run(script)
    path = os.path.join(out["run_dir"], "config.json")
    with open(path) as f:
        config = json.load(f)
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=os.path.dirname(module.__file__), capture_output=True,
                          text=True).stdout.strip()
    assert config["script"] == script and config["torch"] == torch.__version__
    # where it ran: the device used (this machine has no CUDA), torch's threads, the versions, the replay's size
    buffer = out["buffer"]
    ran = {"replay_capacity": buffer.max_capacity if script == "scaleac_pixel" else buffer.capacity, "device": "cpu",
           "torch_threads": torch.get_num_threads(), "python": platform.python_version(),
           **{name: importlib.metadata.version(name) for name in ("numpy", "gymnasium", "mujoco", "dm_control")}}
    assert {k: config[k] for k in ran} == ran  # the replay capacity as train() built the buffer
    assert config["commit"] is None if not head else config["commit"].split("+")[0] == head
    assert config["flags"] == json.loads(json.dumps(vars(args))) and config["resumes"] == []
    # what the suite defaults changed from the flags as given, with the suite (pixels: the difficulty)
    resolved = json.loads(json.dumps(out["resolved"]))
    extra = {"scaleac_pixel": "difficulty"}.get(script, "suite")
    assert config["resolved"].pop(extra) and config["resolved"] == {
        k: v for k, v in resolved.items() if v != config["flags"][k]} and config["resolved"]
    step = torch.load(out["checkpoint_path"], weights_only=True)["run"]["global_step"]
    # resumed on "another machine": the top level keeps where the run started, the resume says where it went on
    elsewhere = {**module.machine(torch.device("cpu")), "device": "cuda (another GPU)", "torch_threads": 64}
    monkeypatch.setattr(module, "machine", lambda device: elsewhere)
    longer = trained(module, module.Args(**{**vars(args), "total_timesteps": step + 10, "resume": out["run_dir"]}))
    with open(path) as f:
        resumed = json.load(f)
    buffer = longer["buffer"]  # a longer run's replay holds more
    capacity = buffer.max_capacity if script == "scaleac_pixel" else buffer.capacity
    assert resumed["flags"]["total_timesteps"] == step + 10
    assert {k: resumed[k] for k in ran} == {**ran, "replay_capacity": capacity}
    assert resumed["commit"] == config["commit"] and resumed["torch"] == config["torch"]
    assert len(config["wandb_id"]) == 12 and resumed["wandb_id"] == config["wandb_id"]  # the same W&B run goes on
    assert resumed["resumes"] == [{"global_step": step, "changed": {"total_timesteps": [args.total_timesteps, step + 10],
                                                                    "resume": [None, out["run_dir"]]},
                                   "torch": torch.__version__, "commit": config["commit"], **elsewhere,
                                   "replay_capacity": capacity, "wandb_id": config["wandb_id"]}]


@pytest.mark.parametrize("module", [sac_rr, sa, px])
def test_a_run_never_draws_from_pythons_or_numpys_global_generator(module, monkeypatch, tmp_path, rendering):
    """Which is why checkpoints do not keep their states: after the seeding, a run with every
    feature on (evaluations, dormant measurements, resets / S&P, a checkpoint) leaves both as seeded."""
    seeded = {}
    original = module.seed_everything

    def seed_and_record(*a, **k):
        original(*a, **k)
        seeded.update(python=random.getstate(), numpy=np.random.get_state())

    monkeypatch.setattr(module, "seed_everything", seed_and_record)
    if module is px:
        args = pixel_args(total_timesteps=70, eval_interval=35, eval_episodes=1, dormant_interval=20)
    else:
        extra = {"reset_interval": 40, "reset_check_interval": 20} if module is sac_rr else {"shrink_perturb_interval": 30}
        args = module.Args(env_id="cartpole-swingup", total_timesteps=260, learning_starts=200, batch_size=16,
                           hidden_dim=16, eval_interval=30, eval_episodes=1, dormant_interval=20, progress_bar=False,
                           max_episode_steps=30, checkpoint_interval=50, **extra)
    trained(module, args, run_dir=str(tmp_path / "run"))
    assert random.getstate() == seeded["python"]
    now, then = np.random.get_state(), seeded["numpy"]
    assert now[0] == then[0] and np.array_equal(now[1], then[1]) and now[2:] == then[2:]


def test_a_crafted_pickle_is_not_executed(tmp_path):
    marker = tmp_path / "code_ran"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    path = tmp_path / "evil.pt"
    torch.save({"script": "sac_rr", "payload": Evil()}, path)
    for module in (sac_rr, sa, px):
        with pytest.raises(module.CheckpointError, match="not a loadable checkpoint"):
            module.load_checkpoint(str(path), module.SCRIPT, "cpu")
    assert not marker.exists()


def test_a_save_killed_mid_write_leaves_the_previous_checkpoint(tmp_path, monkeypatch):
    path = str(tmp_path / "checkpoint.pt")
    sa.save_checkpoint({"script": "scaleac_state", "format": sa.CHECKPOINT_FORMAT, "value": torch.arange(10)}, path)

    def dies_halfway(obj, f):
        f.write(b"\x80\x02partial")
        raise SystemExit("killed")  # what a kill looks like from inside: no cleanup code runs

    with monkeypatch.context() as patch:
        patch.setattr(sa.torch, "save", dies_halfway)
        with pytest.raises(SystemExit):
            sa.save_checkpoint({"script": "scaleac_state", "format": sa.CHECKPOINT_FORMAT, "value": torch.zeros(10)},
                               path)
    assert os.path.exists(path + ".tmp")  # the half-written file sits beside, never in place
    state = sa.load_checkpoint(path, "scaleac_state", "cpu")
    assert torch.equal(state["value"], torch.arange(10))


def test_full_disk_is_a_clear_error_and_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    out = trained(sac_rr, tiny_sac())
    before = torch.load(out["checkpoint_path"], weights_only=True)["run"]["global_step"]

    def disk_full(obj, f):
        raise OSError(errno.ENOSPC, "No space left on device")

    with monkeypatch.context() as patch:
        patch.setattr(sac_rr.torch, "save", disk_full)
        with pytest.raises(sac_rr.CheckpointError, match="No space left on device.*previous checkpoint, if any, is intact"):
            trained(sac_rr, tiny_sac(total_timesteps=300, resume=out["checkpoint_path"]))
    assert torch.load(out["checkpoint_path"], weights_only=True)["run"]["global_step"] == before
    assert not os.path.exists(out["checkpoint_path"] + ".tmp")


def test_unwritable_run_directory_fails_before_any_work(tmp_path):
    (tmp_path / "runs").write_text("a file where the runs directory should be")
    with pytest.raises(sac_rr.CheckpointError, match="not writable"):
        trained(sac_rr, tiny_sac())


@pytest.mark.parametrize("module", [sac_rr, sa])
def test_an_injected_nan_stops_the_run(monkeypatch, module):
    calls = []
    cls = module.SAC if module is sac_rr else module.ScaleAC
    original = cls.update_critic

    def corrupting(self, *a, **k):
        calls.append(1)
        if len(calls) == 90:  # the 90th critic update: env step 200 + 90 / 2 = 245
            with torch.no_grad():
                self.qf.fc2.weight[0, 0, 0] = float("nan")
        return original(self, *a, **k)

    monkeypatch.setattr(cls, "update_critic", corrupting)
    args = dict(total_timesteps=300, learning_starts=200, batch_size=16, hidden_dim=16, eval_interval=0,
                dormant_interval=0, progress_bar=False, max_episode_steps=30, checkpoint_interval=20, replay_ratio=2,
                env_id="Hopper-v5")
    if module is sa:
        args.update(num_critics=3)
    with pytest.raises(module.NonFiniteError) as error:
        trained(module, module.Args(**args))
    message = str(error.value)
    assert "at env step 245" in message and "losses/qf_loss" in message and "last good checkpoint" in message
    assert "fc" not in message and ("critic" in message or "qf" in message)
    assert "\n" not in message
    checkpoint_path = message.split("the last good checkpoint ")[1].split(" is kept")[0]
    state = torch.load(checkpoint_path, weights_only=True)
    assert state["run"]["global_step"] < 245
    assert all(torch.isfinite(t).all() for t in state["agent"]["qf"].values())


def test_save_model_is_small_and_loads_for_evaluation(tmp_path):
    out = trained(sa, sa.Args(env_id="Hopper-v5", total_timesteps=230, learning_starts=200, batch_size=16, hidden_dim=16,
                           num_critics=3, replay_ratio=2, eval_interval=0, dormant_interval=0, progress_bar=False,
                           save_model=True, exp_name="saved"))
    model_path = os.path.join(out["run_dir"], "saved.model")
    assert os.path.getsize(model_path) < os.path.getsize(out["checkpoint_path"])
    load_model = checkpoints_doc_snippet()["load_model"]  # the documented loader
    actor, qf = load_model(sa, model_path)
    for p, q in zip(actor.parameters(), out["agent"].actor.parameters()):
        assert torch.equal(p, q)
    returns = sa.evaluate(actor, sa.make_env("Hopper-v5", 0), 1, seed=0)
    assert np.isfinite(returns[0])
    actor2, _ = load_model(sac_rr, os.path.join(trained(sac_rr, tiny_sac(save_model=True, exp_name="m"))["run_dir"],
                                                "m.model"))
    assert np.isfinite(sac_rr.evaluate(actor2, sac_rr.make_env("Hopper-v5", 0), 1, seed=0)[0])


def test_a_pixel_model_file_loads_with_the_documented_code(tmp_path, rendering):
    out = trained(px, pixel_args(total_timesteps=40, save_model=True, exp_name="saved"))
    agent = checkpoints_doc_snippet()["load_pixel_model"](os.path.join(out["run_dir"], "saved.model"))
    for name, network in agent.networks().items():
        for p, q in zip(network.parameters(), out["agent"].networks()[name].parameters()):
            assert torch.equal(p, q), name
    args = px.Args(**{**vars(agent.args), "eval_episodes": 1})
    assert np.isfinite(px.evaluate(agent, px.make_env(args, 0), args, seed=0)[0])


@pytest.mark.parametrize("name", ["sac_rr", "scaleac_state", "scaleac_pixel"])
def test_evaluate_runs_a_model_file_or_a_checkpoint_as_the_run_evaluated_it(name, tmp_path, monkeypatch, rendering):
    """`python <script>.py evaluate PATH`: the model file and the checkpoint give the returns the run's own
    last evaluation logged (same seeds: the actor is the trained one, rebuilt from the Args the file keeps);
    a model file keeps the resolved Args, the commit and the versions; --capture-video plays at the env's rate;
    another script's file is refused naming the script to use."""
    module = {"sac_rr": sac_rr, "scaleac_state": sa, "scaleac_pixel": px}[name]
    monkeypatch.chdir(tmp_path)
    if module is px:
        args = pixel_args(total_timesteps=40, eval_interval=40, eval_episodes=2, save_model=True, exp_name="saved")
    else:
        values = dict(env_id="Hopper-v5", total_timesteps=230, learning_starts=200, batch_size=16, hidden_dim=16,
                      replay_ratio=2, eval_interval=230, eval_episodes=2, dormant_interval=0, progress_bar=False,
                      max_episode_steps=30, save_model=True, exp_name="saved")
        args = sac_rr.Args(**values) if module is sac_rr else sa.Args(**values, num_critics=3)
    out = trained(module, args, run_dir=str(tmp_path / "run"))
    last_eval = read_scalars(out["run_dir"])["eval/episodic_return"][-1]
    assert last_eval[0] == args.total_timesteps
    seed = str(args.seed + module.EVAL_SEED_OFFSET + args.total_timesteps)  # the run's last evaluation's episodes
    model = os.path.join(out["run_dir"], "saved.model")
    said = []
    for path, video in [(model, []), (out["run_dir"], ["--capture-video"])]:
        result = subprocess.run([sys.executable, os.path.join(ROOT, f"{name}.py"), "evaluate", path, "--episodes", "2",
                                 "--seed", seed, *video], capture_output=True, text=True, timeout=600)
        assert result.returncode == 0, result.stderr
        said.append(json.loads(result.stdout.splitlines()[0]))
    assert said[0]["returns"] == said[1]["returns"] and len(said[0]["returns"]) == 2
    assert said[0]["mean_return"] == pytest.approx(last_eval[1], rel=1e-6)  # TensorBoard keeps float32
    saved = torch.load(model, weights_only=True)
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["args"] == json.loads(json.dumps(out["resolved"])) and saved["commit"] == config["commit"]
    assert {k: saved[k] for k in ("torch", "python", "numpy", "gymnasium", "mujoco", "dm_control")} == {
        k: config[k] for k in ("torch", "python", "numpy", "gymnasium", "mujoco", "dm_control")}
    from moviepy import VideoFileClip

    env = px.make_env(out["args"], 0) if module is px else module.make_env(args.env_id, 0)
    with VideoFileClip(str(tmp_path / "videos" / "evaluate" / "run__checkpoint.mp4")) as clip:
        assert clip.fps == pytest.approx(env.metadata["render_fps"], rel=0.01)  # Hopper 125; cartpole, repeat 2: 50
    other = "scaleac_state" if module is sac_rr else "sac_rr"
    result = subprocess.run([sys.executable, os.path.join(ROOT, f"{other}.py"), "evaluate", model], capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 1
    assert result.stderr.strip() == f"error: PATH {model!r}: written by {name}.py, not {other}.py (give it to {name}.py)"


@pytest.mark.parametrize("name", ["sac_rr", "scaleac_state", "scaleac_pixel"])
def test_the_best_and_the_last_model_and_a_final_checkpoint_without_its_replay(name, tmp_path, monkeypatch, capsys,
                                                                               rendering):
    """--save-model keeps the last model and best.model, the agent of the evaluation with the best
    eval/episodic_return (the first of equals), which evaluate runs to that evaluation's returns; the last
    line gives the checkpoint's size; --drop-final-replay leaves a checkpoint that evaluate reads and --resume
    refuses, naming the flag."""
    module = {"sac_rr": sac_rr, "scaleac_state": sa, "scaleac_pixel": px}[name]
    monkeypatch.chdir(tmp_path)
    if module is px:
        args = pixel_args(total_timesteps=60, eval_interval=20, eval_episodes=2, save_model=True, exp_name="saved",
                          drop_final_replay=True)
    else:
        values = dict(env_id="Hopper-v5", total_timesteps=230, learning_starts=200, batch_size=16, hidden_dim=16,
                      replay_ratio=2, eval_interval=46, eval_episodes=2, dormant_interval=0, progress_bar=False,
                      max_episode_steps=30, save_model=True, exp_name="saved", drop_final_replay=True)
        args = sac_rr.Args(**values) if module is sac_rr else sa.Args(**values, num_critics=3)
    out = trained(module, args, run_dir=str(tmp_path / "run"))
    evaluations = read_scalars(out["run_dir"])["eval/episodic_return"]
    best_step, best_return = evaluations[int(np.argmax([value for _, value in evaluations]))]
    assert len(evaluations) >= 3 and len({value for _, value in evaluations}) > 1  # there is a best to choose
    best = torch.load(os.path.join(out["run_dir"], "best.model"), weights_only=True)
    assert best["evaluation"]["global_step"] == best_step
    assert best["evaluation"]["eval/episodic_return"] == pytest.approx(best_return, rel=1e-6)
    seed = str(args.seed + module.EVAL_SEED_OFFSET + best_step)  # the episodes of the evaluation that chose it
    for path, expected in [("best.model", best_return), ("saved.model", evaluations[-1][1]), ("", evaluations[-1][1])]:
        if path == "":
            seed = str(args.seed + module.EVAL_SEED_OFFSET + args.total_timesteps)  # the checkpoint: the last agent
        result = subprocess.run([sys.executable, os.path.join(ROOT, f"{name}.py"), "evaluate",
                                 os.path.join(out["run_dir"], path), "--episodes", "2", "--seed", seed],
                                capture_output=True, text=True, timeout=600)
        assert result.returncode == 0, result.stderr
        assert json.loads(result.stdout.splitlines()[0])["mean_return"] == pytest.approx(expected, rel=1e-6), path
    last_line = capsys.readouterr().out.strip().splitlines()[-1]
    size = os.path.getsize(out["checkpoint_path"]) / 2**20
    assert last_line.startswith("done: ") and f"checkpoint {size:,.1f} MiB (without its replay)" in last_line
    assert "buffer" not in torch.load(out["checkpoint_path"], weights_only=True)
    with pytest.raises(module.CheckpointError, match="without the replay buffer \\(--drop-final-replay\\).*evaluate"):
        module.train(dataclasses.replace(args, resume=out["run_dir"], total_timesteps=args.total_timesteps + 10))


def test_resume_goes_on_with_the_settings_the_run_used(tmp_path, monkeypatch):
    """A checkpoint keeps the settings its run resolved: --resume goes on with them (a Python run's None flags
    included, so the command line keeps --no-shrink-perturb), even where a default changed since, and a Python
    resume whose flags now resolve otherwise is refused naming the flag. A checkpoint from before (method None,
    exp_name scaleac_state, no settings) resumes from the command line and from Python."""
    monkeypatch.chdir(tmp_path)
    values = dict(env_id="Hopper-v5", total_timesteps=230, learning_starts=200, batch_size=16, hidden_dim=16,
                  num_critics=3, eval_interval=0, dormant_interval=0, progress_bar=False, max_episode_steps=30)
    out = trained(sa, sa.Args(method="redq", **values), run_dir=str(tmp_path / "redq"))
    state = torch.load(out["checkpoint_path"], weights_only=True)
    assert state["args"]["replay_ratio"] is None and state["settings"]["replay_ratio"] == 20
    assert sa.resolve(sa.resolve(sa.Args(method="redq", **values))) == sa.resolve(sa.Args(method="redq", **values))
    state["settings"]["replay_ratio"] = 7  # as if REDQ's default had been 7 when this run started
    torch.save(state, out["checkpoint_path"])
    resumed = sa.parse_args(["--resume", out["run_dir"], "--total-timesteps", "240"])
    assert (resumed.replay_ratio, resumed.shrink_perturb, resumed.method) == (7, False, "redq")
    with pytest.raises(sa.CheckpointError, match=r"--replay-ratio 20 \(checkpoint: 7\)"):
        sa.train(sa.Args(method="redq", **{**values, "total_timesteps": 240}, resume=out["run_dir"]))
    assert sa.train(resumed) == 0
    assert torch.load(out["checkpoint_path"], weights_only=True)["settings"]["replay_ratio"] == 7

    out = trained(sa, sa.Args(**values, replay_ratio=2), run_dir=str(tmp_path / "old"))
    state = torch.load(out["checkpoint_path"], weights_only=True)
    del state["settings"]  # a checkpoint written before 2026-12-25: every method setting given, no method
    state["args"].update(method=None, exp_name="scaleac_state", shrink_perturb=True, amplitude_scaling=True)
    torch.save(state, out["checkpoint_path"])
    result = subprocess.run([sys.executable, os.path.join(ROOT, "scaleac_state.py"), "--resume", out["run_dir"],
                             "--total-timesteps", "240", "--num-threads", "1"], capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stderr
    assert sa.train(sa.Args(**{**values, "total_timesteps": 250}, replay_ratio=2, resume=out["run_dir"])) == 0
    assert torch.load(out["checkpoint_path"], weights_only=True)["run"]["global_step"] == 250


def test_checkpoint_size_per_transition(tmp_path):
    out = trained(sac_rr, tiny_sac(total_timesteps=2000, learning_starts=1999))
    size = os.path.getsize(out["checkpoint_path"])
    per_transition = (2 * 11 + 3 + 2) * 4  # obs, next obs, action, reward, termination (float32)
    assert 2000 * per_transition <= size <= 2000 * per_transition + 3_000_000  # + networks and optimizer state


@pytest.mark.slow
@pytest.mark.parametrize("to", ["process", "process group"])
def test_slurms_time_limit_signal_checkpoints_the_step_reached_and_the_requeue_resumes_there(tmp_path, script_path, to):
    """Slurm's `--signal=USR2@300` reaches the training script itself (without `B:`, every process of the
    job step, so the process group): the script finishes its step, checkpoints it (no periodic
    checkpoint here) and exits with 128 + SIGUSR2; the requeued run resumes from that step."""
    script = script_path("sac_rr.py")
    args = [*COMMON, "--total-timesteps", "3000", "--checkpoint-interval", "0", "--exp-name", "usr2"]
    proc = subprocess.Popen([sys.executable, script, *args], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)  # its own process group
    deadline = time.time() + 300
    while time.time() < deadline and not list((tmp_path / "runs").glob("*__usr2__*/events.out.tfevents.*")):
        time.sleep(0.05)
    time.sleep(1.0)
    if to == "process":
        proc.send_signal(signal.SIGUSR2)
    else:
        os.killpg(proc.pid, signal.SIGUSR2)
    assert proc.wait(timeout=120) == 128 + signal.SIGUSR2
    run_dir = run_dir_of(tmp_path, "usr2")
    assert f"stopped by signal {int(signal.SIGUSR2)}; resume with --resume {os.path.relpath(run_dir, tmp_path)}" in \
        proc.stderr.read()
    stopped_at = torch.load(run_dir / "checkpoint.pt", weights_only=True)["run"]["global_step"]
    assert 0 < stopped_at < 3000  # the step it had reached: no other checkpoint was written
    requeued = start(script, ["--resume", str(run_dir), "--total-timesteps", str(stopped_at + 20)], tmp_path)
    out, err = requeued.communicate(timeout=600)
    assert requeued.returncode == 0, err
    assert f"(resumed at global_step={stopped_at})" in out.splitlines()[0]
    assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["run"]["global_step"] == stopped_at + 20
