import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import scaleac_pixel as px
from conftest import assert_console_lines, read_scalars, trained


def tiny_args(**overrides):
    values = dict(env_id="cartpole-swingup", total_timesteps=60, learning_starts=40, batch_size=8, hidden_dim=32,
                  feature_dim=16, replay_ratio=1.0, num_critics=4, eval_interval=0, dormant_interval=0,
                  progress_bar=False, log_interval=10, max_episode_steps=25)
    values.update(overrides)
    return px.Args(**values)


# ------------------------------------------------------------------------------------------
# Random shift
# ------------------------------------------------------------------------------------------
def test_random_shift_is_an_integer_shift_of_the_padded_image():
    torch.manual_seed(0)
    images = torch.randint(0, 256, (64, 9, 84, 84), dtype=torch.uint8).float()
    out = px.random_shift(images)
    assert out.shape == images.shape and out.dtype == images.dtype
    padded = F.pad(images, (4, 4, 4, 4), mode="replicate")
    found = []
    for i in range(images.shape[0]):
        matches = [(dx, dy) for dy in range(9) for dx in range(9)
                   if torch.allclose(out[i], padded[i, :, dy:dy + 84, dx:dx + 84], atol=1e-2, rtol=0)]
        assert len(matches) == 1, i  # exactly one shift within +-4 pixels per axis (to fp32 rounding of the grid)
        found.append(matches[0])
    assert len(set(found)) > 20  # different samples get different shifts


def test_random_shift_with_given_offsets():
    images = torch.arange(2 * 3 * 84 * 84, dtype=torch.float32).reshape(2, 3, 84, 84)
    out = px.random_shift(images, shifts=torch.tensor([[4, 4], [0, 8]]))
    torch.testing.assert_close(out[0], images[0], atol=1e-2, rtol=0)  # offset 4 = the original window
    padded = F.pad(images, (4, 4, 4, 4), mode="replicate")
    torch.testing.assert_close(out[1], padded[1, :, 8:92, 0:84], atol=1e-2, rtol=0)


# ------------------------------------------------------------------------------------------
# Frame replay: stacks, n-step returns, bytes
# ------------------------------------------------------------------------------------------
def fill_with_episodes(rb, rng, num_episodes, lengths=(3, 12)):
    """Feeds random episodes; returns slot -> (episode, t) for the frames still stored, and the episodes."""
    episodes, owner = [], {}

    for e in range(num_episodes):
        length = int(rng.integers(*lengths))
        terminated_at_end = bool(rng.random() < 0.5)
        frames = [rng.integers(0, 256, rb.frame_shape, dtype=np.uint8) for _ in range(length + 1)]
        rewards = rng.standard_normal(length).astype(np.float32)
        actions = rng.uniform(-1, 1, (length, rb.act_dim)).astype(np.float32)
        episodes.append({"frames": frames, "rewards": rewards, "length": length, "terminated": terminated_at_end})
        rb.add_first(frames[0])
        owner[(rb.ptr - 1) % rb.capacity] = (e, 0)
        for t in range(length):
            last = t == length - 1
            rb.add(actions[t], rewards[t], last and terminated_at_end, last and not terminated_at_end, frames[t + 1])
            owner[(rb.ptr - 1) % rb.capacity] = (e, t + 1)
    return episodes, owner


def brute_force(episodes, e, t, frame_stack, n_step, gamma, in_progress_frames=None):
    ep = episodes[e]
    stack = np.concatenate([ep["frames"][max(t - o, 0)] for o in range(frame_stack - 1, -1, -1)])
    available = ep["length"] - t if in_progress_frames is None else in_progress_frames - 1 - t
    k = min(n_step, available)
    ret = sum(gamma**j * ep["rewards"][t + j] for j in range(k))
    terminated = ep["terminated"] and t + k == ep["length"] and in_progress_frames is None
    discount = 0.0 if terminated else gamma**k
    next_stack = np.concatenate([ep["frames"][max(t + k - o, 0)] for o in range(frame_stack - 1, -1, -1)])
    return stack, ret, discount, next_stack


@pytest.mark.parametrize("capacity", [10_000, 64])
def test_frame_stacks_and_nstep_returns_match_brute_force(capacity):
    rng = np.random.default_rng(0)
    rb = px.FrameReplayBuffer(capacity, (3, 6, 6), 2, frame_stack=3, n_step=3, gamma=0.9, device="cpu",
                              initial_capacity=16)
    episodes, owner = fill_with_episodes(rb, rng, num_episodes=25)
    # an episode still in progress: 4 frames so far
    ep = {"frames": [rng.integers(0, 256, (3, 6, 6), dtype=np.uint8) for _ in range(4)],
          "rewards": rng.standard_normal(3).astype(np.float32), "length": 10, "terminated": False}
    episodes.append(ep)
    rb.add_first(ep["frames"][0])
    owner[(rb.ptr - 1) % rb.capacity] = (len(episodes) - 1, 0)
    for t in range(3):
        rb.add(np.zeros(2), ep["rewards"][t], False, False, ep["frames"][t + 1])
        owner[(rb.ptr - 1) % rb.capacity] = (len(episodes) - 1, t + 1)
    assert rb.capacity == min(capacity, 16 * 2 ** 4)  # grew by doubling from 16
    valid = torch.nonzero(rb.valid).squeeze(1)
    assert valid.numel() > 20
    stacks = rb.stack(valid)
    rets, discounts, next_slots = rb.nstep(valid)
    next_stacks = rb.stack(next_slots)
    checked = 0
    for i, slot in enumerate(valid.tolist()):
        e, t = owner[slot]
        in_progress = 4 if e == len(episodes) - 1 else None
        stack, ret, discount, next_stack = brute_force(episodes, e, t, 3, 3, 0.9, in_progress)
        np.testing.assert_array_equal(stacks[i].numpy(), stack)
        assert rets[i].item() == pytest.approx(ret, abs=1e-5)
        assert discounts[i].item() == pytest.approx(discount, abs=1e-6)
        np.testing.assert_array_equal(next_stacks[i].numpy(), next_stack)
        checked += 1
    if capacity == 64:  # wrapped: every slot whose stack reached into overwritten frames is invalid
        assert rb.ptr > 0 and rb.size == 64
    # episode starts repeat the first frame
    starts = [s for s in valid.tolist() if owner[s][1] == 0]
    assert starts
    for s in starts:
        st = rb.stack(torch.tensor([s]))[0]
        assert torch.equal(st[0:3], st[6:9]) and torch.equal(st[3:6], st[6:9])
    # the final frame of an episode and the newest frame start no transition
    for slot, (e, t) in owner.items():
        if t == episodes[e]["length"] or slot == (rb.ptr - 1) % rb.capacity:
            assert not rb.valid[slot]
    assert checked == valid.numel()


def test_sampling_only_returns_valid_slots():
    rng = np.random.default_rng(1)
    rb = px.FrameReplayBuffer(200, (3, 4, 4), 1, frame_stack=3, n_step=3, gamma=0.99, device="cpu")
    fill_with_episodes(rb, rng, num_episodes=20)
    slots = torch.cat([rb.sample_slots(64) for _ in range(20)])
    assert rb.valid[slots].all()
    assert slots.unique().numel() > 100  # spread over the buffer


def test_bytes_per_transition_is_about_one_frame():
    rb = px.FrameReplayBuffer(1000, (3, 84, 84), 6, frame_stack=3, n_step=3, gamma=0.99, device="cpu")
    frame_bytes = 3 * 84 * 84
    assert rb.frames.shape[1:] == (3, 84, 84)  # single frames, never stacks
    assert frame_bytes <= rb.bytes_per_slot() <= frame_bytes + 64
    # an episode of 500 agent steps takes 501 slots
    assert rb.bytes_per_slot() * 501 / 500 < 1.01 * frame_bytes + 64


def test_capacity_grows_instead_of_being_allocated_up_front():
    rb = px.FrameReplayBuffer(1_000_000, (3, 84, 84), 6, 3, 3, 0.99, "cpu", initial_capacity=8)
    assert rb.capacity == 8
    for t in range(20):
        (rb.add_first if t == 0 else lambda f: rb.add(np.zeros(6), 0.0, False, False, f))(
            np.full((3, 84, 84), t, dtype=np.uint8))
    assert rb.capacity == 32 and rb.version == 2
    assert [int(rb.frames[i, 0, 0, 0]) for i in range(20)] == list(range(20))


# ------------------------------------------------------------------------------------------
# Algorithm 2's pieces
# ------------------------------------------------------------------------------------------
def make_agent(**overrides):
    args = px.resolve(tiny_args(**overrides))
    return px.VisualScaleAC((9, 84, 84), 2, args, torch.device("cpu")), args


def snapshot(module):
    return [p.detach().clone() for p in module.parameters()]


def one_update(agent, args):
    rb = px.FrameReplayBuffer(100, (3, 84, 84), 2, 3, 3, 0.99, "cpu")
    fill_with_episodes(rb, np.random.default_rng(0), 3, lengths=(8, 10))
    px.make_update_step(agent, rb, args)(True)
    return rb


def test_shrink_perturb_on_encoder_actor_and_critic():
    torch.manual_seed(0)
    agent, args = make_agent(shrink_perturb_alpha=0.8, shrink_perturb_networks="encoder+critic+actor")
    one_update(agent, args)
    before = {name: snapshot(m) for name, m in agent.networks().items()}
    target_before = snapshot(agent.critic_target)
    agent.shrink_perturb()
    for name, module in agent.networks().items():
        for p, b, p0 in zip(module.parameters(), before[name], agent.initial_params[name]):
            torch.testing.assert_close(p, 0.8 * b + 0.2 * p0, rtol=1e-6, atol=1e-7)
    for p, b, p0 in zip(agent.critic_target.parameters(), target_before, agent.initial_params["critic"]):
        torch.testing.assert_close(p, 0.8 * b + 0.2 * p0, rtol=1e-6, atol=1e-7)
    # alpha = 0 on the encoder alone restores it and leaves the others
    agent.args.shrink_perturb_alpha, agent.args.shrink_perturb_networks = 0.0, "encoder"
    actor_before = snapshot(agent.actor)
    agent.shrink_perturb()
    assert all(torch.equal(p, p0) for p, p0 in zip(agent.encoder.parameters(), agent.initial_params["encoder"]))
    assert all(torch.equal(p, b) for p, b in zip(agent.actor.parameters(), actor_before))


def test_redq_target_uses_the_drawn_distinct_heads():
    torch.manual_seed(0)
    agent, args = make_agent(num_critics=5, num_min_critics=2)
    with torch.no_grad():
        for p in agent.critic_target.parameters():
            p.add_(torch.randn_like(p) * 0.2)
    for _ in range(100):
        idx = px.sample_target_indices(5, 2, "cpu")
        assert idx.unique().numel() == 2
    h = torch.randn(8, agent.encoder.repr_dim)
    data = {"rewards": torch.randn(8), "discounts": torch.full((8,), 0.97), "actions": torch.zeros(8, 2)}
    noise = torch.randn(8, 2)
    members = torch.tensor([3, 0])
    y = agent.critic_target_value(h, data, members, noise)
    next_action = px.sample_action(agent.actor(h), agent.std, args.std_clip, noise)
    q = agent.critic_target(h, next_action).detach()
    torch.testing.assert_close(y, data["rewards"] + 0.97 * torch.minimum(q[3], q[0]))


@pytest.mark.parametrize("replay_ratio, steps, expected", [(0.5, 10, [0, 1] * 5), (8.0, 3, [8, 8, 8]),
                                                             (0.25, 8, [0, 0, 0, 1] * 2), (1.5, 4, [1, 2, 1, 2])])
def test_fractional_replay_ratio(replay_ratio, steps, expected):
    schedule = px.UpdateSchedule(tiny_args(replay_ratio=replay_ratio))
    assert [schedule.updates_this_step() for _ in range(steps)] == expected


def test_fractional_replay_ratio_in_a_run():
    out = trained(px, tiny_args(total_timesteps=50, learning_starts=40, replay_ratio=0.5))
    assert out["critic_updates"] == 5


def test_adaptive_rr_switches_when_the_critic_fau_settles():
    args = tiny_args(adaptive_rr=True, adaptive_rr_check_episodes=2, adaptive_rr_fau_gap=0.01)
    schedule = px.UpdateSchedule(args)
    agent, _ = make_agent()
    assert schedule.replay_ratio == 0.5
    agent.fau_sum.fill_(0.6)
    schedule.count_updates(agent, 1)
    assert schedule.last_fau == pytest.approx(0.6)

    def episode_with_fau(episode, fau, step):
        agent.fau_sum.fill_(fau * 10)
        agent.fau_count = 10
        schedule.on_episode_end(episode, agent, step)

    episode_with_fau(1, 0.99, 100)   # the window before the check at episode 2 starts here
    assert agent.fau_count == 0
    episode_with_fau(2, 0.40, 200)   # 0.4 vs the first update's 0.6: stay low
    assert schedule.replay_ratio == 0.5 and schedule.last_fau == pytest.approx(0.40)
    episode_with_fau(3, 0.0, 300)
    episode_with_fau(4, 0.30, 400)   # moved by 0.1 > gap: stay low
    assert schedule.replay_ratio == 0.5
    episode_with_fau(5, 0.0, 500)
    episode_with_fau(6, 0.305, 600)  # moved by 0.005 <= gap: switch, once
    assert schedule.replay_ratio == 2.0 and schedule.switched_at == 600
    episode_with_fau(8, 0.9, 800)
    assert schedule.switched_at == 600


def test_dormant_covers_encoder_critic_actor():
    torch.manual_seed(0)
    agent, args = make_agent()
    rb = one_update(agent, args)
    out = agent.dormant(rb.sample(16), 0.01)
    for key in ["dormant/encoder", "dormant/encoder_layer4", "dormant/critic", "dormant/critic_layer3",
                "dormant/actor", "dormant/actor_layer3"]:
        assert 0.0 <= out[key] <= 1.0, key


# ------------------------------------------------------------------------------------------
# Bad input
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("overrides, flag", [
    (dict(env_id="Hopper-v5"), "--env-id"),
    (dict(replay_ratio=0.0), "--replay-ratio"),
    (dict(replay_ratio=-1.0), "--replay-ratio"),
    (dict(frame_stack=0), "--frame-stack"),
    (dict(action_repeat=0), "--action-repeat"),
    (dict(num_min_critics=5), "--num-min-critics"),
    (dict(shrink_perturb_alpha=2.0), "--shrink-perturb-alpha"),
    (dict(shrink_perturb_interval=0), "--shrink-perturb-interval"),
    (dict(shrink_perturb_networks="critic+decoder"), "--shrink-perturb-networks"),
])
def test_bad_input_names_the_flag(overrides, flag):
    with pytest.raises(ValueError, match=flag):
        px.validate_args(tiny_args(**overrides))


def test_bad_input_cli(tmp_path, script_path):
    result = subprocess.run([sys.executable, script_path("scaleac_pixel.py"), "--frame-stack", "0"], cwd=tmp_path,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "--frame-stack" in lines[0]
    assert not (tmp_path / "runs").exists()


def test_broken_opengl_is_one_clear_error(tmp_path, script_path):
    env = {**__import__("os").environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "osmesa"}  # EGL cannot load
    result = subprocess.run([sys.executable, script_path("scaleac_pixel.py"), "--total-timesteps", "5",
                             "--learning-starts", "2", "--batch-size", "2"], cwd=tmp_path,
                            capture_output=True, text=True, timeout=120, env=env)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "headless rendering failed" in lines[0] and "libegl1" in lines[0]


# ------------------------------------------------------------------------------------------
# End to end, with real rendering
# ------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_smoke_renders_real_frames(rendering, tmp_path):
    out = trained(px, tiny_args(total_timesteps=70, learning_starts=40, replay_ratio=2.0, shrink_perturb_interval=50,
                             eval_interval=70, eval_episodes=1, dormant_interval=60, dormant_batch_size=256,
                             capture_video=True))
    assert out["critic_updates"] == 60 and out["shrink_perturb_steps"] == [50]
    rb = out["buffer"]
    frames = rb.frames[: rb.size]
    assert frames.float().std() > 5  # real rendered images, not blanks
    assert not torch.equal(frames[0], frames[10])
    scalars = read_scalars(out["run_dir"])
    for tag in ["losses/qf_loss", "losses/actor_loss", "losses/q_ensemble_std", "charts/frames",
                "charts/gradient_updates", "charts/shrink_perturb_events", "eval/episodic_return",
                "eval/episodic_return_by_frame", "dormant/encoder", "dormant/critic", "dormant/actor",
                "charts/episodic_return_by_frame"]:
        assert tag in scalars, tag
    assert scalars["eval/episodic_return_by_frame"][0][0] == 140  # 70 agent steps x action repeat 2
    assert [p.name for p in (tmp_path / "videos").rglob("*.mp4")] == ["eval_70.mp4"]  # named by the env step


@pytest.mark.slow
def test_smoke_cli_prints_lines_without_a_terminal(rendering, tmp_path, script_path):
    cmd = [sys.executable, script_path("scaleac_pixel.py"), "--env-id", "cartpole-swingup", "--total-timesteps", "60",
           "--learning-starts", "40", "--batch-size", "8", "--hidden-dim", "32", "--feature-dim", "16",
           "--num-critics", "4", "--eval-interval", "60", "--eval-episodes", "1", "--dormant-interval", "0",
           "--max-episode-steps", "25", "--log-interval", "10", "--num-threads", "1"]
    result = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert_console_lines(result.stdout, run_dir, 60)


@pytest.mark.slow
def test_smoke_drqv2_and_adaptive_rr_presets(rendering):
    out = trained(px, tiny_args(num_critics=2, replay_ratio=0.5, shrink_perturb=False, total_timesteps=60))
    assert out["critic_updates"] == 10 and out["shrink_perturb_steps"] == []
    out = trained(px, tiny_args(num_critics=2, shrink_perturb=False, adaptive_rr=True, adaptive_rr_check_episodes=1,
                             adaptive_rr_fau_gap=1.0, total_timesteps=80, learning_starts=20))
    # 25-step episodes: updates at steps 22 and 24 (RR 0.5); the check at episode 1's end (step 25)
    # switches (gap 1.0 always passes) before that step's updates: RR 2 for steps 25-80
    assert out["adaptive_rr_switch"] == 25
    assert out["critic_updates"] == 2 + 56 * 2
    assert "charts/adaptive_rr_switch_step" in read_scalars(out["run_dir"])


@pytest.mark.parametrize("targets, optimizer", [("shrink", "keep"), ("keep", "reset")])
def test_pixel_shrink_perturb_options_for_targets_and_optimizer(targets, optimizer):
    """--shrink-perturb-targets: the target critic is moved towards phi_0 as the critic (shrink) or
    left as it is (keep); --shrink-perturb-optimizer: Adam's moments and step counts of the moved
    networks restart from zero (reset) or are kept (keep). Eq. (6)-(7) computed independently."""
    from conftest import fill_pixel_buffer

    torch.manual_seed(0)
    args = tiny_args(shrink_perturb_targets=targets, shrink_perturb_optimizer=optimizer, shrink_perturb_alpha=0.6,
                     num_critics=3, batch_size=8, hidden_dim=16, feature_dim=8)
    agent = px.VisualScaleAC((9, 32, 32), 2, px.resolve(args), torch.device("cpu"))
    rb = fill_pixel_buffer(px.FrameReplayBuffer(200, (3, 32, 32), 2, 3, 3, 0.99, "cpu"), act_dim=2)
    update = px.make_update_step(agent, rb, args)
    for _ in range(3):
        update(True)
    networks = {**agent.networks(), "critic_target": agent.critic_target}
    before = {name: [p.detach().clone() for p in net.parameters()] for name, net in networks.items()}
    moments = {name: [v.clone() for state in opt.state.values() for v in state.values() if torch.is_tensor(v)]
               for name, opt in agent.optimizers().items()}
    assert all(any(v.abs().sum() > 0 for v in vs) for vs in moments.values())  # the updates made moments
    agent.shrink_perturb()
    for name, net in networks.items():
        initial = agent.initial_params["critic" if name == "critic_target" else name]
        expected = before[name] if name == "critic_target" and targets == "keep" else [
            0.6 * p + 0.4 * p0 for p, p0 in zip(before[name], initial)]
        for p, e in zip(net.parameters(), expected):
            torch.testing.assert_close(p, e, rtol=0, atol=1e-6)
    for name, opt in agent.optimizers().items():
        now = [v for state in opt.state.values() for v in state.values() if torch.is_tensor(v)]
        if optimizer == "reset":
            assert all(int(torch.count_nonzero(v)) == 0 for v in now), name
        else:
            assert all(torch.equal(v, w) for v, w in zip(now, moments[name])), name


def test_pixel_policy_update_interval_follows_line_14(monkeypatch, tmp_path, rendering):
    """Line 14 with T_theta = 2 at replay ratio 5: actor and temperature on the 2nd, 4th and last
    critic update of each agent step, in that order."""
    calls, real = [], px.make_update_step

    def counted(agent, rb, args):
        update = real(agent, rb, args)

        def counted_update(with_actor):
            calls.append(with_actor)
            return update(with_actor)

        return counted_update

    monkeypatch.setattr(px, "make_update_step", counted)
    out = trained(px, tiny_args(total_timesteps=44, learning_starts=40, replay_ratio=5.0, policy_update_interval=2),
                   run_dir=str(tmp_path / "run"))
    assert out["critic_updates"] == 20 and out["actor_updates"] == 12
    assert calls == [False, True, False, True, True] * 4


def test_adaptive_rr_fau_is_the_share_of_active_q_head_units_on_the_minibatch(monkeypatch):
    """The FAU a critic update adds: the fraction of positive units of the Q heads' two hidden
    layers (not the trunk's features) on that update's minibatch, computed here from the weights
    before the update."""
    import copy

    from conftest import fill_pixel_buffer

    torch.manual_seed(0)
    args = tiny_args(adaptive_rr=True, num_critics=3, batch_size=16, hidden_dim=16, feature_dim=8)
    agent = px.VisualScaleAC((9, 32, 32), 2, px.resolve(args), torch.device("cpu"))
    with torch.no_grad():
        agent.critic.fc1.bias[:, :, :5] -= 30.0  # some units off, so the share is not trivially 1/2
    rb = fill_pixel_buffer(px.FrameReplayBuffer(200, (3, 32, 32), 2, 3, 3, 0.99, "cpu"), act_dim=2)
    batch = rb.sample(16, torch.Generator().manual_seed(3))
    monkeypatch.setattr(px.FrameReplayBuffer, "sample", lambda self, b, gen=None: batch)
    monkeypatch.setattr(px, "random_shift", lambda images, pad=4, shifts=None: images.float())
    before = copy.deepcopy(agent)
    px.make_update_step(agent, rb, args)(False)
    with torch.no_grad():
        features = before.critic.trunk(before.encoder(batch["obs"].float()).flatten(1))
        x = torch.cat([features, batch["actions"]], dim=-1)
        h1 = torch.relu(torch.einsum("bi,nio->nbo", x, before.critic.fc1.weight) + before.critic.fc1.bias)
        h2 = torch.relu(torch.einsum("nbi,nio->nbo", h1, before.critic.fc2.weight) + before.critic.fc2.bias)
    expected = float(((h1 > 0).sum() + (h2 > 0).sum()) / (h1.numel() + h2.numel()))
    assert agent.fau_count == 0 and float(agent.fau_sum) == pytest.approx(expected, abs=1e-6)  # counted by the loop
    with_features = float(((h1 > 0).sum() + (h2 > 0).sum() + (features > 0).sum())
                          / (h1.numel() + h2.numel() + features.numel()))
    assert abs(with_features - expected) > 1e-3  # counting the trunk's features would show


def test_adaptive_rr_switches_in_a_run_at_the_first_check_within_the_gap(monkeypatch, tmp_path, rendering):
    """A run that never switches (gap -1) records the FAU change at each check; a second run with the
    gap set to the smallest of them switches exactly at that check's step, and not at an earlier one."""
    checks, real = [], px.UpdateSchedule.on_episode_end

    def recorded(self, episode, agent, global_step):
        if episode % self.args.adaptive_rr_check_episodes == 0 and agent.fau_count > 0 and self.last_fau is not None:
            checks.append((global_step, abs(agent.fau_sum.item() / agent.fau_count - self.last_fau)))
        return real(self, episode, agent, global_step)

    monkeypatch.setattr(px.UpdateSchedule, "on_episode_end", recorded)
    flags = dict(num_critics=2, shrink_perturb=False, adaptive_rr=True, adaptive_rr_check_episodes=1,
                 total_timesteps=125, learning_starts=20, max_episode_steps=25)
    never = trained(px, tiny_args(adaptive_rr_fau_gap=-1.0, **flags), run_dir=str(tmp_path / "never"))
    assert never["adaptive_rr_switch"] is None and [step for step, _ in checks] == [25, 50, 75, 100, 125]
    k = min(range(1, len(checks)), key=lambda i: checks[i][1])  # the smallest change after the first check
    assert all(checks[i][1] > checks[k][1] for i in range(k))
    switched = trained(px, tiny_args(adaptive_rr_fau_gap=checks[k][1], **flags), run_dir=str(tmp_path / "switch"))
    assert switched["adaptive_rr_switch"] == checks[k][0]


def test_logged_dormant_ratios_are_those_of_encoder_critic_and_actor_on_obs():
    """agent.dormant(sample) against Eq. (5) computed from scratch in float64 on the encoder's conv
    layers (a channel is a neuron), the critic's trunk and heads and the actor's trunk and layers, at
    (obs, actions): per network and per layer. Units are silenced differently in each network and
    in the target critic, and next_obs differs from obs, so a swap would show."""
    import torch.nn.functional as F

    torch.manual_seed(0)
    args = tiny_args(num_critics=3, hidden_dim=16, feature_dim=8)
    agent = px.VisualScaleAC((9, 32, 32), 2, px.resolve(args), torch.device("cpu"))
    with torch.no_grad():
        agent.encoder.convs[1].bias[:4] = -50.0
        agent.critic.fc1.bias[:, :, :5] = -50.0
        agent.critic_target.fc2.bias[:, :, :8] = -50.0
        agent.actor.fc2.bias[:3] = -50.0
    g = torch.Generator().manual_seed(1)
    data = {"obs": torch.randint(0, 256, (64, 9, 32, 32), generator=g, dtype=torch.uint8),
            "next_obs": torch.randint(0, 256, (64, 9, 32, 32), generator=g, dtype=torch.uint8),
            "actions": torch.rand(64, 2, generator=g) * 2 - 1}
    tau = 0.1
    out = agent.dormant(data, tau)

    def d(t):
        return t.detach().double()

    def ratios(layers):
        flags = []
        for a in layers:
            score = a.abs().mean(dim=(0, 2, 3)) if a.dim() == 4 else a.abs().mean(dim=-2)
            flags.append(score / (score.mean(dim=-1, keepdim=True) + 1e-9) <= tau)
        return sum(int(f.sum()) for f in flags) / sum(f.numel() for f in flags), [float(f.float().mean()) for f in flags]

    def trunk(module, h):
        linear, norm = module.trunk[0], module.trunk[1]
        x = h @ d(linear.weight).T + d(linear.bias)
        return torch.tanh(F.layer_norm(x, x.shape[-1:], d(norm.weight), d(norm.bias), norm.eps))

    with torch.no_grad():
        h, encoder = data["obs"].double() / 255.0 - 0.5, []
        for conv in agent.encoder.convs:
            h = torch.relu(F.conv2d(h, d(conv.weight), d(conv.bias), stride=conv.stride))
            encoder.append(h)
        flat = h.flatten(1)
        feats = trunk(agent.critic, flat)
        x = torch.cat([feats, data["actions"].double()], dim=-1)
        c1 = torch.relu(torch.einsum("bi,nio->nbo", x, d(agent.critic.fc1.weight)) + d(agent.critic.fc1.bias))
        c2 = torch.relu(torch.einsum("nbi,nio->nbo", c1, d(agent.critic.fc2.weight)) + d(agent.critic.fc2.bias))
        afeats = trunk(agent.actor, flat)
        a1 = torch.relu(afeats @ d(agent.actor.fc1.weight).T + d(agent.actor.fc1.bias))
        a2 = torch.relu(a1 @ d(agent.actor.fc2.weight).T + d(agent.actor.fc2.bias))
    for name, layers in [("encoder", encoder), ("critic", [feats, c1, c2]), ("actor", [afeats, a1, a2])]:
        total, per_layer = ratios(layers)
        assert out[f"dormant/{name}"] == total, name
        assert [out[f"dormant/{name}_layer{i + 1}"] for i in range(len(layers))] == per_layer, name
    assert out["dormant/critic"] != out["dormant/actor"]


def test_dormant_convolution_channel_is_one_neuron():
    activation = torch.ones(8, 4, 5, 5)
    activation[:, 2] = 0.0
    scores = px.dormant_scores(activation)
    assert scores.shape == (4,) and scores[2] == 0
    assert px.dormant_ratios([activation], 0.01)[0] == pytest.approx(0.25)
