import os
import signal
import subprocess
import sys

import dm_env
import numpy as np
import pytest
import torch

import sac_rr
from conftest import assert_console_lines, read_scalars, resolved_args, trained


def tiny_args(**overrides):
    """A run short enough for CI that still reaches every part of the loop."""
    values = dict(env_id="Hopper-v5", total_timesteps=300, learning_starts=200, batch_size=32, hidden_dim=32,
                  eval_interval=0, dormant_interval=0, progress_bar=False, log_interval=50)
    values.update(overrides)
    return sac_rr.Args(**values)


# ------------------------------------------------------------------------------------------
# Dormant metric, Definition 1 / Eq. (5)
# ------------------------------------------------------------------------------------------
def constant_actor(first_layer_bias, obs_dim=3):
    """An actor whose first hidden layer outputs relu(bias) for every input."""
    hidden = len(first_layer_bias)
    actor = sac_rr.Actor(obs_dim, 1, hidden, -np.ones(1), np.ones(1))
    with torch.no_grad():
        actor.fc1.weight.zero_()
        actor.fc1.bias.copy_(torch.tensor(first_layer_bias))
    return actor


def test_dormant_dead_units_from_zeroed_weights():
    actor = sac_rr.Actor(5, 2, 8, -np.ones(2), np.ones(2))
    with torch.no_grad():
        actor.fc1.weight[[1, 4]] = 0.0  # units 1 and 4 of layer 1 output relu(0) = 0
        actor.fc1.bias.zero_()
    obs = torch.randn(256, 5)
    h1, h2 = actor.hidden_activations(obs)
    scores = sac_rr.dormant_scores(h1)
    assert scores[1] == 0 and scores[4] == 0
    ratio, per_layer = sac_rr.dormant_ratios([h1], tau=0.01)
    assert per_layer[0] == pytest.approx(2 / 8) and ratio == pytest.approx(2 / 8)


def test_dormant_score_exactly_at_tau_counts_as_dormant():
    # mean |activation| = [1, 1, 1.5, 0.5]: layer mean 1, so the last unit scores exactly 0.5
    actor = constant_actor([1.0, 1.0, 1.5, 0.5])
    h1 = actor.hidden_activations(torch.randn(256, 3))[0]
    assert torch.equal(sac_rr.dormant_scores(h1), torch.tensor([1.0, 1.0, 1.5, 0.5]))
    assert sac_rr.dormant_ratios([h1], tau=0.5)[1][0] == pytest.approx(0.25)
    assert sac_rr.dormant_ratios([h1], tau=0.4999)[1][0] == 0.0
    # a silent layer is all dormant, not NaN
    h_dead = constant_actor([0.0, 0.0]).hidden_activations(torch.randn(4, 3))[0]
    assert sac_rr.dormant_ratios([h_dead], tau=0.0)[0] == 1.0


def test_dormant_layer_by_layer_and_scale_invariance():
    torch.manual_seed(0)
    actor = sac_rr.Actor(6, 2, 16, -np.ones(2), np.ones(2))
    with torch.no_grad():
        actor.fc2.weight[3] = 0.0
        actor.fc2.bias[3] = 0.0
        actor.fc2.bias[:3] = -100.0  # units 0-2 of layer 2 never fire
    obs = torch.randn(512, 6)
    ratio, per_layer = sac_rr.dormant_ratios(actor.hidden_activations(obs), tau=0.01)
    assert per_layer[1] == pytest.approx(4 / 16)
    assert ratio == pytest.approx((per_layer[0] * 16 + 4) / 32)
    before = [sac_rr.dormant_scores(h) for h in actor.hidden_activations(obs)]
    with torch.no_grad():  # relu is positively homogeneous: scaling layer 1 scales both layers
        actor.fc1.weight.mul_(7.0)
        actor.fc1.bias.mul_(7.0)
        actor.fc2.bias.mul_(7.0)
    after = [sac_rr.dormant_scores(h) for h in actor.hidden_activations(obs)]
    for b, a in zip(before, after):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_dormant_ensemble_members_are_separate_layers():
    torch.manual_seed(0)
    critic = sac_rr.EnsembleCritic(2, 3, 1, 10)
    with torch.no_grad():
        critic.fc1.weight[1, :, :5] = 0.0  # critic 2, units 0-4: dead
        critic.fc1.bias.zero_()
    h1, h2 = critic.hidden_activations(torch.randn(300, 3), torch.randn(300, 1))
    scores = sac_rr.dormant_scores(h1)
    assert scores.shape == (2, 10)
    assert torch.all(scores[1, :5] == 0)
    # each member is normalised by its own layer mean
    torch.testing.assert_close(scores.mean(dim=1), torch.ones(2))
    assert sac_rr.dormant_ratios([h1], 0.01)[0] == pytest.approx(5 / 20, abs=1 / 20)


# ------------------------------------------------------------------------------------------
# SR-SAC reset
# ------------------------------------------------------------------------------------------
def filled_buffer(n=500, obs_dim=4, act_dim=2):
    rb = sac_rr.ReplayBuffer(n, obs_dim, act_dim, "cpu")
    for _ in range(n):
        rb.add(np.random.randn(obs_dim), np.random.uniform(-1, 1, act_dim), np.random.randn(), np.random.randn(obs_dim),
               np.random.rand() < 0.1)
    return rb


def test_reset_restores_initial_parameters_and_optimizer_state():
    torch.manual_seed(0)
    args = tiny_args()
    agent = sac_rr.SAC(4, 2, -np.ones(2), np.ones(2), resolved_args(sac_rr, args, 2), torch.device("cpu"))
    initial = {k: [p.clone() for p in v] for k, v in agent.param_groups().items()}
    rb = filled_buffer()
    buffer_before = {k: v[: rb.size].clone() for k, v in vars(rb).items() if torch.is_tensor(v) and v.dim() > 0}
    for _ in range(5):
        agent.update(rb, with_actor=True)
    assert not torch.equal(agent.qf.fc1.weight, initial["qf"][0])
    assert not torch.equal(agent.qf_target.fc1.weight, initial["qf_target"][0])
    assert agent.log_alpha.item() != initial["log_alpha"][0].item()
    agent.reset()
    for name, params in agent.param_groups().items():
        for p, p0 in zip(params, initial[name]):
            assert torch.equal(p, p0), name
    for optimizer in (agent.q_optimizer, agent.actor_optimizer, agent.alpha_optimizer):
        assert optimizer.state, "the optimizers had state before the reset"
        for state in optimizer.state.values():
            for value in state.values():
                assert torch.count_nonzero(value) == 0
    for k, v in buffer_before.items():
        assert torch.equal(getattr(rb, k)[: rb.size], v)
    # after a reset the agent learns exactly as a freshly built one would
    fresh = sac_rr.SAC(4, 2, -np.ones(2), np.ones(2), resolved_args(sac_rr, args, 2), torch.device("cpu"))
    for name, params in fresh.param_groups().items():
        for p, p0 in zip(params, initial[name]):
            p.data.copy_(p0)
    torch.manual_seed(2)
    agent.update(rb, with_actor=True)
    torch.manual_seed(2)
    fresh.update(rb, with_actor=True)  # the same minibatch and noise
    for a, b in zip(agent.param_groups()["qf"], fresh.param_groups()["qf"]):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


# the reset schedule itself (SR-SAC's and the exact one): tests/test_faithful.py


# ------------------------------------------------------------------------------------------
# Replay ratio
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("replay_ratio", [1, 4])
def test_replay_ratio_counts_updates_and_none_before_learning_starts(monkeypatch, replay_ratio):
    buffer_sizes = []
    original = sac_rr.ReplayBuffer.sample

    def recording_sample(self, batch_size):
        buffer_sizes.append(self.size)
        return original(self, batch_size)

    monkeypatch.setattr(sac_rr.ReplayBuffer, "sample", recording_sample)
    out = trained(sac_rr, tiny_args(total_timesteps=260, learning_starts=250, replay_ratio=replay_ratio))
    assert out["critic_updates"] == 10 * replay_ratio
    # the buffer holds one transition per env step: sizes are the env steps at which updates ran
    steps, counts = np.unique(buffer_sizes, return_counts=True)
    assert steps.tolist() == list(range(251, 261))
    assert set(counts.tolist()) == {replay_ratio}


# ------------------------------------------------------------------------------------------
# Truncation vs termination
# ------------------------------------------------------------------------------------------
def hopper_is_healthy(obs):
    # Gymnasium Hopper-v5: obs[0] = torso height z, obs[1] = torso angle; the rest within +-100
    return (obs[0] > 0.7) and (abs(obs[1]) < 0.2) and np.all(np.abs(obs[1:]) < 100.0)


def test_truncation_and_termination_gymnasium():
    out = trained(sac_rr, tiny_args(total_timesteps=400, learning_starts=399, max_episode_steps=25))
    rb, agent = out["buffer"], out["agent"]
    obs, next_obs = rb.obs[: rb.size].numpy(), rb.next_obs[: rb.size].numpy()
    terminations = rb.terminations[: rb.size].numpy()
    episode_end = np.array([not np.array_equal(next_obs[i], obs[i + 1]) for i in range(rb.size - 1)] + [True])
    assert terminations.sum() > 0, "random Hopper falls: some episodes terminate"
    assert (episode_end & (terminations == 0)).sum() > 0, "some episodes hit the 25-step limit"
    for i in range(rb.size):
        assert bool(terminations[i]) == (not hopper_is_healthy(next_obs[i])), i
        if terminations[i]:
            assert episode_end[i]
    # the stored flags drive the target: termination -> y = r; truncation -> y bootstraps from s'
    idx = torch.arange(rb.size)
    data = rb.gather(idx)
    target = agent.critic_target(data)
    term = data["terminations"] == 1
    torch.testing.assert_close(target[term], data["rewards"][term])
    truncated = torch.as_tensor(episode_end) & ~term
    assert torch.all(target[truncated] != data["rewards"][truncated])


def test_dmc_time_step_mapping():
    env = sac_rr.DMCEnv("cartpole", "swingup", seed=0)
    obs = env._env.reset().observation
    last_terminal = dm_env.TimeStep(dm_env.StepType.LAST, 1.0, 0.0, obs)
    last_timeout = dm_env.TimeStep(dm_env.StepType.LAST, 1.0, 1.0, obs)
    mid = dm_env.TimeStep(dm_env.StepType.MID, 0.5, 1.0, obs)
    assert env.time_step_to_gym(last_terminal)[2:] == (True, False)
    assert env.time_step_to_gym(last_timeout)[2:] == (False, True)
    assert env.time_step_to_gym(mid)[1:] == (0.5, False, False)
    flat = env.time_step_to_gym(mid)[0]
    assert flat.dtype == np.float32
    expected = np.concatenate([np.asarray(obs[k], np.float32).ravel() for k in obs])  # the spec's order
    np.testing.assert_array_equal(flat, expected)


def test_dmc_time_limit_is_a_truncation():
    out = trained(sac_rr, tiny_args(env_id="cartpole-swingup", total_timesteps=100, learning_starts=99))
    rb, agent = out["buffer"], out["agent"]
    # DMC episodes end only by the 1000-step limit: nothing terminates within 100 steps ...
    assert rb.terminations[: rb.size].sum() == 0
    out = trained(sac_rr, tiny_args(env_id="cartpole-swingup", total_timesteps=60, learning_starts=59, max_episode_steps=20))
    rb = out["buffer"]
    # ... and a time-limit end is stored as a truncation whose s' is the final state, not the reset state
    assert rb.terminations[: rb.size].sum() == 0
    for end in (19, 39):
        assert not torch.equal(rb.next_obs[end], rb.obs[end + 1])
        assert not torch.equal(rb.next_obs[end], rb.obs[end])
    assert torch.equal(rb.next_obs[18], rb.obs[19])
    # the real DMC time limit reports discount 1: a truncation in the wrapper too
    env = sac_rr.DMCEnv("cartpole", "swingup", seed=0)
    env.reset(seed=0)
    done, steps = (False, False), 0
    while not any(done):
        done, steps = env.step(np.zeros(1))[2:4], steps + 1
    assert done == (False, True) and steps == 1000
    assert agent.actor.action_scale.tolist() == [1.0]


# ------------------------------------------------------------------------------------------
# Bad input
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("overrides, flag", [
    (dict(replay_ratio=0), "--replay-ratio"),
    (dict(reset_interval=-1), "--reset-interval"),
    (dict(dormant_tau=1.0), "--dormant-tau"),
    (dict(dormant_tau=-0.1), "--dormant-tau"),
    (dict(eval_episodes=0), "--eval-episodes"),
    (dict(env_id="Hoper-v5"), "--env-id"),
    (dict(env_id="walker-wlk"), "--env-id"),
])
def test_bad_input_names_the_flag(overrides, flag):
    with pytest.raises(ValueError, match=flag):
        sac_rr.validate_args(tiny_args(**overrides))


def test_bad_input_cli_one_line_before_any_work(tmp_path, script_path):
    result = subprocess.run([sys.executable, script_path("sac_rr.py"), "--env-id", "Nope-v0"], cwd=tmp_path,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "--env-id" in lines[0] and "Hopper-v5" in lines[0] and "walker-walk" in lines[0]
    assert not os.path.exists(tmp_path / "runs"), "nothing is built or logged for bad input"


def test_known_ids_pass():
    for env_id in ["Hopper-v5", "Humanoid-v5", "dog-run", "humanoid-walk", "ball_in_cup-catch"]:
        sac_rr.check_env_id(env_id)


# ------------------------------------------------------------------------------------------
# End to end
# ------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_smoke_cli_hopper(tmp_path, script_path):
    cmd = [sys.executable, script_path("sac_rr.py"), "--env-id", "Hopper-v5", "--total-timesteps", "400",
           "--learning-starts", "300", "--batch-size", "64", "--replay-ratio", "2", "--reset-interval", "50",
           "--reset-check-interval", "20",
           "--eval-interval", "400", "--eval-episodes", "1", "--dormant-interval", "350", "--log-interval", "50",
           "--num-threads", "1"]
    result = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    (run_dir,) = (tmp_path / "runs").iterdir()
    scalars = read_scalars(str(run_dir))
    assert_console_lines(result.stdout, run_dir, 400)
    for tag in ["charts/episodic_return", "charts/SPS", "charts/gradient_updates", "losses/qf_loss",
                "losses/actor_loss", "losses/alpha", "losses/alpha_loss", "eval/episodic_return", "dormant/critic",
                "dormant/actor", "dormant/critic_layer1", "dormant/actor_layer2", "charts/resets"]:
        assert tag in scalars, tag
    assert scalars["charts/gradient_updates"][-1] == (400, 200.0)
    # more than 50 updates since the last reset at a multiple of 20 steps: steps 340 and 380
    assert scalars["charts/resets"] == [(340, 1.0), (380, 2.0)]


@pytest.mark.slow
def test_smoke_dmc_with_video(tmp_path, monkeypatch, rendering):
    monkeypatch.chdir(tmp_path)
    out = trained(sac_rr, tiny_args(env_id="cartpole-swingup", total_timesteps=300, learning_starts=250, replay_ratio=2,
                                 reset_interval=40, reset_check_interval=0, eval_interval=300, eval_episodes=1, dormant_interval=300,
                                 max_episode_steps=50, capture_video=True))
    scalars = read_scalars(out["run_dir"])
    for tag in ["eval/episodic_return", "dormant/critic", "losses/qf_loss", "charts/resets"]:
        assert tag in scalars, tag
    videos = list((tmp_path / "videos").rglob("*.mp4"))
    assert videos and videos[0].stat().st_size > 0


@pytest.mark.slow
def test_sac_learns_inverted_pendulum():
    """SAC at replay ratio 4 balances the pendulum for the whole episode (1000) by 6000 env steps;
    random play scores about 25. A check that learning works, with margin: `python
    benchmark/learning_margin.py sac_rr` over seeds 1-5 (AVX2 CPU, 1 and 2 torch threads alike)
    evaluated every 1000 steps: 16-169 up to 4000 (62-169 at 4000, the length this test had), 1000
    for every seed at 5000 and 6000. Hidden width 128: a quarter of the FLOPs of 256."""
    args = sac_rr.Args(env_id="InvertedPendulum-v5", seed=1, total_timesteps=6000, learning_starts=1000, replay_ratio=4,
                       hidden_dim=128, eval_interval=6000, eval_episodes=5, dormant_interval=0, progress_bar=False)
    out = trained(sac_rr, args)
    assert out["last_eval"] >= 500.0


def test_one_bar_for_the_run_and_sps_from_the_first_learning_step(tmp_path, monkeypatch):
    """The warm-up's random steps are a thousand times faster than learning steps: the SPS clock
    starts at the first learning step in this process, so they do not inflate it; the bar stays one
    (tqdm's moving-average rate follows the change)."""
    import io

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    monkeypatch.setattr(sys, "stdout", Terminal())
    clock = [100.0]
    monkeypatch.setattr(sac_rr.time, "time", lambda: clock[0])
    with sac_rr.Run(tiny_args(total_timesteps=2000, progress_bar=True), str(tmp_path)) as run:
        progress = run.restore(sac_rr.Progress())
        bar = run.bar
        assert not bar.disable and not run.lines
        for step in range(1, 1001):  # the warm-up, within a second
            progress.global_step = step
            run.end_step(episode_done=False)
        clock[0] += 1.0
        for step in range(1001, 1011):  # ten learning steps of 2 s each
            progress.global_step = step
            run.after_updates({"losses/qf_loss": torch.zeros(())})
            clock[0] += 2.0
            run.end_step(episode_done=False)
        assert run.sps(1010) == 0.5 and run.bar is bar and bar.n == 1010
        run.stop = signal.SIGINT  # leave without the final checkpoint


def test_episode_lines_are_rate_limited_without_a_terminal(tmp_path, capsys, monkeypatch):
    clock = [100.0]
    monkeypatch.setattr(sac_rr.time, "time", lambda: clock[0])
    with sac_rr.Run(tiny_args(), str(tmp_path)) as run:
        for step in (10, 20, 30):  # three short episodes within one second: one line
            clock[0] += 0.3
            run.log({"charts/episodic_return": 1.0, "charts/episodic_length": 10}, step)
        clock[0] += sac_rr.PRINT_INTERVAL_S
        run.log({"charts/episodic_return": 2.0, "charts/episodic_length": 10}, 40)
        run.stop = signal.SIGINT  # leave without the final checkpoint
    lines = capsys.readouterr().out.splitlines()
    assert lines == [f"run directory: {tmp_path}", "global_step=10, episodic_return=1.0",
                     "global_step=40, episodic_return=2.0"]


def test_qf_loss_is_the_mean_over_critics_and_each_is_logged():
    """losses/qf_loss means the same in every script and in CleanRL: the mean of the critics' MSEs
    (the sum is what is minimised); qf1_loss / qf2_loss are each critic's own."""
    torch.manual_seed(0)
    agent = sac_rr.SAC(4, 2, -np.ones(2), np.ones(2), resolved_args(sac_rr, tiny_args(), 2), torch.device("cpu"))
    data = filled_buffer().sample(32)
    target = agent.critic_target(data, noise=torch.zeros(32, 2))
    q_values = agent.qf(data["obs"], data["actions"]).detach()
    stats = agent.update_critic(data, noise=torch.zeros(32, 2))
    for i, key in enumerate(["losses/qf1_loss", "losses/qf2_loss"]):
        torch.testing.assert_close(stats[key], (q_values[i] - target).pow(2).mean())
        torch.testing.assert_close(stats[f"losses/qf{i + 1}_values"], q_values[i].mean())
    torch.testing.assert_close(stats["losses/qf_loss"], (stats["losses/qf1_loss"] + stats["losses/qf2_loss"]) / 2)


def test_one_precision_for_matmuls_and_convolutions(tmp_path):
    """torch's defaults differ (TF32 convolutions, FP32 matmuls): a run sets both from --tf32."""
    defaults = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    try:
        for tf32 in (True, False):
            trained(sac_rr, tiny_args(total_timesteps=20, learning_starts=10, batch_size=8, tf32=tf32),
                         run_dir=str(tmp_path / str(tf32)))
            assert torch.backends.cuda.matmul.allow_tf32 is tf32 and torch.backends.cudnn.allow_tf32 is tf32
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = defaults
