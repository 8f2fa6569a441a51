"""Update-throughput benchmark: the scripts' real update code against a plain reference.

    python benchmark/update_speed.py                 # the full table (under 10 minutes on 2 cores)
    python benchmark/update_speed.py --quick         # a short pass, to check it runs

For every configuration it alternates, window by window, timing `--window-updates` updates of the
script's code (imported as a module, not copied) and of a plain reference update written here the
straightforward way (N separate critic MLPs with one Adam each and a Python loop over them, a
NumPy replay buffer converted to tensors per minibatch, a Python loop for the Polyak step), with
the same hyperparameters. It reports the median updates/s of each and the median of the
per-window ratios; a window slower than 1.5x its implementation's median counts as disturbed
and is reported. FLOPs of one update are counted by torch's FlopCounterMode on the real code;
the fp32 matmul rate of this machine is measured in the same run, and the table gives the share
of that bound each update reaches.

Each side runs in its own fresh worker process (only one runs at a time), so that each has the
process-wide settings its script would have: ours the scripts' CPU allocator settings
(`keep_freed_cpu_memory()`, and `updates_on_the_heap()` for pixels: what their `train()` does on
CPU), the plain reference glibc's defaults. The rows marked "(one process)" put both sides under
the same settings, to show how much of a ratio is the code and how much the allocator. Every
worker runs under what the scripts' default flags set: deterministic mode (`seed_everything` with
`--torch-deterministic`) and full FP32 matmuls and convolutions (no `--tf32`). Besides replay ratio
20 (REDQ's), ScaleAC runs at 64, the user's command (`--env-id Humanoid-v5 --replay-ratio 64`).

On CUDA (`--device cuda`) the `--cudagraphs` rows come first and every row is also printed to
stderr as soon as it is measured. FLOPs of a `--compile` or `--cudagraphs` row are counted on the
same update run eagerly (the counter does not see compiled kernels or graph replays).
"""

import argparse
import contextlib
import io
import json
import multiprocessing
import os
import platform
import resource
import statistics
import tempfile
import sys
import time
import traceback
from dataclasses import replace

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.flop_counter import FlopCounterMode

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import sac_rr  # noqa: E402
import scaleac_pixel  # noqa: E402
import scaleac_state  # noqa: E402

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
TANH_EPS = 1e-6
DEVICE = torch.device("cpu")  # --device; both sides of every comparison run there


# ---------------------------------------------------------------------------------------------
# The plain reference: REDQ / CleanRL written the straightforward way
# ---------------------------------------------------------------------------------------------
def mlp(in_dim, out_dim, hidden):
    layers = [nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, out_dim)]
    for layer in layers:
        if isinstance(layer, nn.Linear):
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)
    return nn.Sequential(*layers)


class PlainActor(nn.Module):
    def __init__(self, obs_dim, act_dim, hidden):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(obs_dim, hidden), nn.Linear(hidden, hidden)
        self.fc_mean, self.fc_log_std = nn.Linear(hidden, act_dim), nn.Linear(hidden, act_dim)
        for layer in [self.fc1, self.fc2, self.fc_mean, self.fc_log_std]:
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)

    def sample(self, obs, noise=None):
        h = F.relu(self.fc2(F.relu(self.fc1(obs))))
        mean, log_std = self.fc_mean(h), self.fc_log_std(h).clamp(LOG_STD_MIN, LOG_STD_MAX)
        std = log_std.exp()
        normal = torch.distributions.Normal(mean, std)
        pre_tanh = mean + std * noise if noise is not None else normal.rsample()
        action = torch.tanh(pre_tanh)
        log_prob = normal.log_prob(pre_tanh).sum(-1) - torch.log(1 - action.pow(2) + TANH_EPS).sum(-1)
        return action, log_prob


class NumpyBuffer:
    def __init__(self, capacity, obs_dim, act_dim):
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros((capacity, act_dim), np.float32)
        self.rewards = np.zeros(capacity, np.float32)
        self.terminations = np.zeros(capacity, np.float32)
        self.size = 0

    def sample(self, batch_size, idx=None):
        idx = np.random.randint(0, self.size, batch_size) if idx is None else idx
        return {k: torch.as_tensor(getattr(self, k)[idx]).to(DEVICE)
                for k in ["obs", "actions", "rewards", "next_obs", "terminations"]}


class PlainREDQ:
    """REDQ's update written as its official code is: lists of modules and optimizers, one loop per
    critic; in our order (the critics step before the actor's loss), not REDQ's (docs/scaleac_state.md)."""

    def __init__(self, obs_dim, act_dim, num_critics=10, num_min=2, hidden=256, gamma=0.99, rho=0.995, lr=3e-4,
                 target_entropy=-1.0, min_policy=False):
        self.n, self.m, self.gamma, self.rho = num_critics, num_min, gamma, rho
        self.min_policy = min_policy  # SAC: min over the critics instead of REDQ's mean
        self.actor = PlainActor(obs_dim, act_dim, hidden)
        self.qs = [mlp(obs_dim + act_dim, 1, hidden) for _ in range(num_critics)]
        self.q_targets = [mlp(obs_dim + act_dim, 1, hidden) for _ in range(num_critics)]
        for q, qt in zip(self.qs, self.q_targets):
            qt.load_state_dict(q.state_dict())
        for module in [self.actor, *self.qs, *self.q_targets]:
            module.to(DEVICE)
        self.q_optimizers = [torch.optim.Adam(q.parameters(), lr=lr) for q in self.qs]
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=lr)
        self.log_alpha = torch.zeros((), requires_grad=True, device=DEVICE)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=lr)
        self.target_entropy = target_entropy

    def update(self, data, update_policy, members=None, target_noise=None, policy_noise=None):
        alpha = self.log_alpha.exp().detach()
        if members is None:
            members = np.random.choice(self.n, self.m, replace=False)
        with torch.no_grad():
            next_action, next_log_prob = self.actor.sample(data["next_obs"], target_noise)
            x_next = torch.cat([data["next_obs"], next_action], -1)
            next_q = torch.cat([self.q_targets[i](x_next) for i in members], 1).min(1).values
            y = data["rewards"] + self.gamma * (1 - data["terminations"]) * (next_q - alpha * next_log_prob)
        x = torch.cat([data["obs"], data["actions"]], -1)
        q_pred = torch.cat([q(x) for q in self.qs], 1)
        q_loss = F.mse_loss(q_pred, y.unsqueeze(1).expand(-1, self.n)) * self.n
        for opt in self.q_optimizers:
            opt.zero_grad()
        q_loss.backward()
        for opt in self.q_optimizers:
            opt.step()
        with torch.no_grad():
            for q, qt in zip(self.qs, self.q_targets):
                for p, pt in zip(q.parameters(), qt.parameters()):
                    pt.data.copy_(self.rho * pt.data + (1 - self.rho) * p.data)
        if update_policy:
            for q in self.qs:
                q.requires_grad_(False)
            action, log_prob = self.actor.sample(data["obs"], policy_noise)
            x_pi = torch.cat([data["obs"], action], -1)
            q_pi = torch.cat([q(x_pi) for q in self.qs], 1)
            q_pi = q_pi.min(1).values if self.min_policy else q_pi.mean(1)
            actor_loss = (alpha * log_prob - q_pi).mean()
            self.actor_optimizer.zero_grad()
            actor_loss.backward()
            self.actor_optimizer.step()
            for q in self.qs:
                q.requires_grad_(True)
            alpha_loss = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()
            self.alpha_optimizer.zero_grad()
            alpha_loss.backward()
            self.alpha_optimizer.step()


class PlainDrQ:
    """DrQ-v2's update with N critic heads written the straightforward way: a list of head MLPs
    in a Python loop, one Adam per module, pre-stacked observations in NumPy."""

    def __init__(self, act_dim, num_critics=10, feature_dim=50, hidden=1024, lr=1e-4, gamma=0.99, tau=0.01):
        self.n, self.gamma, self.tau = num_critics, gamma, tau
        convs = [nn.Conv2d(9, 32, 3, stride=2), nn.ReLU()]
        for _ in range(3):
            convs += [nn.Conv2d(32, 32, 3, stride=1), nn.ReLU()]
        self.encoder = nn.Sequential(*convs, nn.Flatten())
        repr_dim = 32 * 35 * 35

        def trunk():
            return nn.Sequential(nn.Linear(repr_dim, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())

        self.actor_trunk, self.actor_head = trunk(), mlp(feature_dim, act_dim, hidden)
        self.critic_trunk, self.heads = trunk(), [mlp(feature_dim + act_dim, 1, hidden) for _ in range(num_critics)]
        self.target_trunk, self.target_heads = trunk(), [mlp(feature_dim + act_dim, 1, hidden) for _ in range(num_critics)]
        self.target_trunk.load_state_dict(self.critic_trunk.state_dict())
        for h, th in zip(self.heads, self.target_heads):
            th.load_state_dict(h.state_dict())
        for module in [self.encoder, self.actor_trunk, self.actor_head, self.critic_trunk, self.target_trunk,
                       *self.heads, *self.target_heads]:
            module.to(DEVICE)
        self.optimizers = [torch.optim.Adam(m.parameters(), lr=lr) for m in
                           [self.encoder, self.critic_trunk, *self.heads]]
        self.actor_optimizer = torch.optim.Adam(list(self.actor_trunk.parameters()) + list(self.actor_head.parameters()), lr=lr)

    def actor(self, h):
        return torch.tanh(self.actor_head(self.actor_trunk(h)))

    def update(self, batch, std=0.2, clip=0.3):
        obs = scaleac_pixel.random_shift(torch.as_tensor(batch["obs"]).to(DEVICE).float())
        next_obs = scaleac_pixel.random_shift(torch.as_tensor(batch["next_obs"]).to(DEVICE).float())
        action, reward, discount = (torch.as_tensor(batch[k]).to(DEVICE) for k in ["actions", "rewards", "discounts"])
        h = self.encoder(obs / 255.0 - 0.5)
        with torch.no_grad():
            next_h = self.encoder(next_obs / 255.0 - 0.5)
            mu = self.actor(next_h)
            next_action = (mu + (torch.randn_like(mu) * std).clamp(-clip, clip)).clamp(-1, 1)
            x = torch.cat([self.target_trunk(next_h), next_action], -1)
            members = np.random.choice(self.n, 2, replace=False)
            y = reward + discount * torch.min(self.target_heads[members[0]](x), self.target_heads[members[1]](x)).squeeze(-1)
        x = torch.cat([self.critic_trunk(h), action], -1)
        loss = sum(F.mse_loss(head(x).squeeze(-1), y) for head in self.heads)
        for opt in self.optimizers:
            opt.zero_grad()
        loss.backward()
        for opt in self.optimizers:
            opt.step()
        for head in self.heads:
            head.requires_grad_(False)
        self.critic_trunk.requires_grad_(False)
        hd = h.detach()
        mu = self.actor(hd)
        pi = (mu + (torch.randn_like(mu) * std).clamp(-clip, clip)).clamp(-1, 1)
        x_pi = torch.cat([self.critic_trunk(hd), pi], -1)
        actor_loss = -torch.stack([head(x_pi) for head in self.heads]).mean()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.actor_optimizer.step()
        for head in self.heads:
            head.requires_grad_(True)
        self.critic_trunk.requires_grad_(True)
        with torch.no_grad():
            for src, dst in [(self.critic_trunk, self.target_trunk)] + list(zip(self.heads, self.target_heads)):
                for p, pt in zip(src.parameters(), dst.parameters()):
                    pt.data.copy_(self.tau * p.data + (1 - self.tau) * pt.data)


# ---------------------------------------------------------------------------------------------
# Timing
# ---------------------------------------------------------------------------------------------
def matmul_rate(windows=6, seconds=0.5):
    """fp32 GFLOP/s of a large square matmul, the best of several short windows: the machine's
    bound for these updates (the best window is the least disturbed one)."""
    n = 1024 if DEVICE.type == "cpu" else 8192
    a, b = torch.randn(n, n, device=DEVICE), torch.randn(n, n, device=DEVICE)
    for _ in range(3):
        a @ b
    rates = []
    for _ in range(windows):
        synchronize()
        count, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            a @ b
            count += 1
        synchronize()
        rates.append(2 * n**3 * count / (time.perf_counter() - start) / 1e9)
    return max(rates)


def fill(buffer_add, obs_dim, act_dim, n=20_000):
    rng = np.random.default_rng(0)
    for _ in range(n):
        buffer_add(rng.standard_normal(obs_dim), rng.uniform(-1, 1, act_dim), rng.standard_normal(),
                   rng.standard_normal(obs_dim), False)


def make_scaleac(obs_dim, act_dim, policy_update_interval, extra=None, replay_ratio=None):
    extra = extra or {}
    replay_ratio = replay_ratio or (policy_update_interval if policy_update_interval > 1 else 20)
    args = replace(scaleac_state.resolve(scaleac_state.Args(replay_ratio=replay_ratio, **extra)),
                   target_entropy=-float(act_dim))
    agent = scaleac_state.ScaleAC(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), args, DEVICE)
    rb = scaleac_state.ReplayBuffer(20_000, obs_dim, act_dim, DEVICE)
    fill(rb.add, obs_dim, act_dim)

    update = scaleac_state.make_update_step(agent, rb, args)  # compiled / graphed with the flags

    def run(n_updates):
        # whole env steps, as the training loop makes them (Lines 5 and 14): replay_ratio critic
        # updates, the actor with every policy_update_interval-th and the last
        done = 0
        while done < n_updates:
            for n in range(1, args.replay_ratio + 1):
                update(n % policy_update_interval == 0 or n == args.replay_ratio)
            done += args.replay_ratio
        return done

    return run, args.replay_ratio


def make_sac(obs_dim, act_dim, extra=None):  # the MuJoCo default: the actor on the critics' mean (REDQ's code)
    args = replace(sac_rr.resolve(sac_rr.Args(**(extra or {}))), target_entropy=-float(act_dim))
    agent = sac_rr.SAC(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), args, DEVICE)
    rb = sac_rr.ReplayBuffer(20_000, obs_dim, act_dim, DEVICE)
    fill(rb.add, obs_dim, act_dim)

    update = sac_rr.make_update_step(agent, rb, args)  # what the script runs (compiled / graphed with the flags)

    def run(n_updates):
        for _ in range(n_updates):
            update(True)  # the actor with every update (policy_update_interval 1)
        return n_updates

    return run, 1


def make_plain(obs_dim, act_dim, num_critics, policy_update_interval, min_policy=False):
    plain = PlainREDQ(obs_dim, act_dim, num_critics=num_critics, min_policy=min_policy)
    rb = NumpyBuffer(20_000, obs_dim, act_dim)

    def add(obs, action, reward, next_obs, terminated):
        i = rb.size
        rb.obs[i], rb.actions[i], rb.rewards[i], rb.next_obs[i], rb.terminations[i] = obs, action, reward, next_obs, terminated
        rb.size += 1

    fill(add, obs_dim, act_dim)

    def run(n_updates):
        for n in range(1, n_updates + 1):
            plain.update(rb.sample(256), update_policy=(n % policy_update_interval == 0))
        return n_updates

    return run


def make_pixel(act_dim=4):
    args = scaleac_pixel.resolve(scaleac_pixel.Args(batch_size=256))
    agent = scaleac_pixel.VisualScaleAC((9, 84, 84), act_dim, args, DEVICE)
    rb = scaleac_pixel.FrameReplayBuffer(5000, (3, 84, 84), act_dim, 3, 3, 0.99, DEVICE)
    rng = np.random.default_rng(0)
    for episode in range(8):
        rb.add_first(rng.integers(0, 256, (3, 84, 84), dtype=np.uint8))
        for _ in range(500):
            rb.add(rng.uniform(-1, 1, act_dim), rng.standard_normal(), False, False,
                   rng.integers(0, 256, (3, 84, 84), dtype=np.uint8))
    update = scaleac_pixel.make_update_step(agent, rb, args)  # each call on the heap, as the script's loop runs it

    def run(n_updates):
        for _ in range(n_updates):
            update(True)  # T_theta = 1
        return n_updates

    def info():  # after some updates, so that the Adam moments exist
        return {"bytes_per_slot": rb.bytes_per_slot(), "agent_bytes": serialized_bytes(agent.state_dict())}

    return run, 1, info


def make_plain_pixel(act_dim=4, size=2000, on_heap=False):
    plain = PlainDrQ(act_dim)
    rng = np.random.default_rng(0)
    data = {"obs": rng.integers(0, 256, (size, 9, 84, 84), dtype=np.uint8),
            "next_obs": rng.integers(0, 256, (size, 9, 84, 84), dtype=np.uint8),
            "actions": rng.uniform(-1, 1, (size, act_dim)).astype(np.float32),
            "rewards": rng.standard_normal(size).astype(np.float32),
            "discounts": np.full(size, 0.99**3, np.float32)}

    def run(n_updates):
        # on_heap: under the script's setting for its updates, to compare code with code
        with scaleac_pixel.updates_on_the_heap(DEVICE) if on_heap else contextlib.nullcontext():
            for _ in range(n_updates):
                idx = np.random.randint(0, size, 256)
                plain.update({k: v[idx] for k, v in data.items()})
        return n_updates

    return run


def run_throughput(threads, learning: int = 1500):
    """sac_rr.py at replay ratio 1: env steps/s of raw stepping, of the loop without updates, of a
    whole run with `learning` learning steps; and the updates that run made."""
    env = sac_rr.make_env("Hopper-v5", 0)
    env.reset(seed=0)
    steps, start = 3000, time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    raw = steps / (time.perf_counter() - start)
    common = dict(env_id="Hopper-v5", eval_interval=0, dormant_interval=0, progress_bar=False, num_threads=threads)
    # untimed first: a process's first run pays one-time costs (imports, the first update's setup)
    sac_rr.train(sac_rr.Args(total_timesteps=300, learning_starts=299, **common), run_dir=tempfile.mkdtemp())
    start = time.perf_counter()
    # the loop without updates (a run must make one: its last step does; ~6 ms of the whole)
    sac_rr.train(sac_rr.Args(total_timesteps=steps, learning_starts=steps - 1, **common), run_dir=tempfile.mkdtemp())
    loop = steps / (time.perf_counter() - start)
    start = time.perf_counter()
    run_dir = tempfile.mkdtemp()
    sac_rr.train(sac_rr.Args(total_timesteps=1000 + learning, learning_starts=1000, **common), run_dir=run_dir)
    whole = time.perf_counter() - start
    updates = torch.load(os.path.join(run_dir, sac_rr.CHECKPOINT_NAME), weights_only=True)["run"]["critic_updates"]
    return raw, loop, (1000 + learning) / whole, updates


def serialized_bytes(state) -> int:
    buffer = io.BytesIO()
    torch.save(state, buffer)
    return buffer.tell()


def checkpoint_fixed_bytes():
    """Bytes of a checkpoint's agent part (networks, targets, initial parameters, Adam moments) with
    default flags; the replay buffer adds a fixed number of bytes per stored transition."""
    def state_agent(obs_dim, act_dim):
        args = replace(scaleac_state.resolve(scaleac_state.Args()), target_entropy=-1.0)
        agent = scaleac_state.ScaleAC(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), args, torch.device("cpu"))
        rb = scaleac_state.ReplayBuffer(1000, obs_dim, act_dim, "cpu")
        fill(rb.add, obs_dim, act_dim, n=1000)
        update = scaleac_state.make_update_step(agent, rb, args)
        for _ in range(2):  # so that the Adam moments exist
            update(True)
        return serialized_bytes(agent.state_dict())

    rows = {f"scaleac_state {name}": (state_agent(*SIZES[name]), (2 * SIZES[name][0] + SIZES[name][1] + 2) * 4)
            for name in ("Hopper", "Humanoid")}
    sac_args = replace(sac_rr.resolve(sac_rr.Args()), target_entropy=-3.0)
    sac = sac_rr.SAC(11, 3, -np.ones(3), np.ones(3), sac_args, torch.device("cpu"))
    rb = sac_rr.ReplayBuffer(1000, 11, 3, "cpu")
    fill(rb.add, 11, 3, n=1000)
    sac.update(rb, with_actor=True)
    rows["sac_rr Hopper"] = (serialized_bytes(sac.state_dict()), (2 * 11 + 3 + 2) * 4)
    return rows


def count_flops(run, n_updates):
    with FlopCounterMode(display=False) as counter:
        run(n_updates)
    return counter.get_total_flops() / n_updates


def synchronize():
    if DEVICE.type == "cuda":
        torch.cuda.synchronize()


def minor_faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


BUILDERS = {"scaleac": make_scaleac, "sac": make_sac, "plain": make_plain, "pixel": make_pixel,
            "plain_pixel": make_plain_pixel}


def worker_main(conn, device: str, threads: int, keep_freed: bool) -> None:
    """A worker process: builds update functions and times windows of them on request."""
    global DEVICE
    DEVICE = torch.device(device)
    torch.set_num_threads(threads)
    # what the scripts set with their default flags: deterministic mode, full FP32 (no --tf32)
    scaleac_state.seed_everything(0, torch_deterministic=True)
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    if keep_freed and DEVICE.type == "cpu":
        scaleac_state.keep_freed_cpu_memory()  # as the scripts' train() does on CPU
    runs, infos, specs = {}, {}, {}
    while True:
        command, key, *rest = conn.recv()
        try:
            if command == "build":  # -> updates per call
                kind, kwargs = rest
                built = BUILDERS[kind](**kwargs)
                built = (built, 1, dict) if callable(built) else (*built, dict)[:3]
                runs[key], infos[key], specs[key] = built[0], built[2], (kind, kwargs)
                reply = built[1]
            elif command == "info":  # -> what the builder reports besides timings
                reply = infos[key]()
            elif command == "window":  # -> (updates/s, page faults per update)
                faults = minor_faults()
                synchronize()
                start = time.perf_counter()
                done = runs[key](rest[0])
                synchronize()
                reply = (done / (time.perf_counter() - start), (minor_faults() - faults) / done)
            elif command == "flops":
                run, (kind, kwargs) = runs[key], specs[key]
                extra = kwargs.get("extra") or {}
                if extra.get("cudagraphs") or extra.get("compile"):
                    # graph replays and compiled kernels are invisible to the counter: count the same update eagerly
                    eager = {k: v for k, v in extra.items() if k not in ("cudagraphs", "compile")}
                    run = BUILDERS[kind](**{**kwargs, "extra": eager})[0]
                reply = count_flops(run, rest[0])
            elif command == "drop":
                infos.pop(key, None)
                specs.pop(key, None)
                reply = runs.pop(key, None) is not None
            else:  # "exit"
                conn.send(True)
                return
        except Exception:  # noqa: BLE001 -- sent back and raised in the parent
            reply = ("error", traceback.format_exc())
        conn.send(reply)


class Worker:
    """The parent's handle on one worker process."""

    def __init__(self, threads: int, keep_freed: bool):
        context = multiprocessing.get_context("spawn")  # a fresh interpreter: no state shared with the parent
        self.conn, child = context.Pipe()
        self.process = context.Process(target=worker_main, args=(child, str(DEVICE), threads, keep_freed), daemon=True)
        self.process.start()

    def __call__(self, *message):
        self.conn.send(message)
        reply = self.conn.recv()
        if isinstance(reply, tuple) and reply[:1] == ("error",):
            raise RuntimeError(f"benchmark worker failed on {message[:2]}:\n{reply[1]}")
        return reply

    def close(self):
        self("exit", None)
        self.process.join()


def bench(name, ours, plain, windows, window_updates, bound_gflops, threads, same_process=False):
    """`ours` and `plain` are (keep_freed, builder name, builder kwargs); each side gets a fresh
    worker process (glibc's adaptive thresholds depend on a process's history), or both share one
    with `same_process`. Returns one table row."""
    (ours_keep, *ours_spec), (plain_keep, *plain_spec) = ours, plain
    ours_worker = Worker(threads, ours_keep)
    plain_worker = ours_worker if same_process else Worker(threads, plain_keep)
    try:
        return timed_row(name, ours_worker, ours_spec, plain_worker, plain_spec, windows, window_updates, bound_gflops)
    finally:
        ours_worker.close()
        if not same_process:
            plain_worker.close()


def timed_row(name, ours_worker, ours_spec, plain_worker, plain_spec, windows, window_updates, bound_gflops):
    block = ours_worker("build", "ours", *ours_spec)
    plain_worker("build", "plain", *plain_spec)
    window_updates = max(block, window_updates // block * block)
    ours_worker("window", "ours", block)  # warm-up (allocations, first-touch of Adam state)
    plain_worker("window", "plain", block)
    fast, slow = [], []
    for _ in range(windows):
        fast.append(ours_worker("window", "ours", window_updates))
        slow.append(plain_worker("window", "plain", window_updates))
    fast_rates, plain_rates = [r for r, _ in fast], [r for r, _ in slow]
    ratios = [f / p for f, p in zip(fast_rates, plain_rates)]
    flops = ours_worker("flops", "ours", block)
    info = ours_worker("info", "ours")
    ours_worker("drop", "ours")
    plain_worker("drop", "plain")
    fast_med, plain_med = statistics.median(fast_rates), statistics.median(plain_rates)
    # a window slower than 1.5x its implementation's median was disturbed by other load
    disturbed = sum(r < fast_med / 1.5 for r in fast_rates) + sum(r < plain_med / 1.5 for r in plain_rates)
    return {"name": name, "fast": fast_med, "plain": plain_med, "ratio": statistics.median(ratios),
            "ratio_min": min(ratios), "ratio_max": max(ratios), "gflop": flops / 1e9,
            "bound": flops * fast_med / (bound_gflops * 1e9), "disturbed": disturbed, "windows": windows,
            "faults": (statistics.median(f for _, f in fast), statistics.median(f for _, f in slow)), "info": info}


def progress(row, start):
    """A row's numbers as soon as it is measured (stderr), so that a run stopped early still reports."""
    print(f"  done ({time.time() - start:.0f}s): {row['name']}: ours {row['fast']:.3g} upd/s, plain {row['plain']:.3g}, "
          f"ratio {row['ratio']:.2f}x, {100 * row['bound']:.0f}% of bound", file=sys.stderr)


SIZES = {"Hopper": (11, 3), "Humanoid": (348, 17), "dog": (223, 38)}


def print_table(rows, bound, threads):
    where = torch.cuda.get_device_name(DEVICE) if DEVICE.type == "cuda" else f"{threads} threads"
    print(f"\nMachine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; torch {torch.__version__}, "
          f"{where}; fp32 matmul bound {bound:.0f} GFLOP/s (best of six 0.5 s windows of a square matmul, in this run)\n")
    print("| update (batch 256) | ours upd/s | plain upd/s | ratio (median, min-max) | GFLOP/update | share of bound "
          "| page faults/update (ours, plain) | disturbed windows |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        rate = (lambda x: f"{x:.2f}" if x < 10 else f"{x:.0f}")  # noqa: E731
        print(f"| {r['name']} | {rate(r['fast'])} | {rate(r['plain'])} | {r['ratio']:.2f}x ({r['ratio_min']:.2f}-{r['ratio_max']:.2f}) "
              f"| {r['gflop']:.3f} | {100 * r['bound']:.0f}% | {r['faults'][0]:.0f}, {r['faults'][1]:.0f} "
              f"| {r['disturbed']}/{2 * r['windows']} |")


SCRIPT_OF = {"scaleac": "scaleac_state.py", "sac": "sac_rr.py", "pixel": "scaleac_pixel.py"}


def write_rates(path: str, rows: list, specs: dict, threads: int) -> None:
    """The measured rows as a rates file for `benchmark/sweep.py --cost --rates PATH` (the format of
    benchmark/sweeps/rates_cpu_3d1b7c4.json): our update's critic updates per second, by script,
    observation size and actor interval; rows that put both sides in one process are left out."""
    where = torch.cuda.get_device_name(DEVICE) if DEVICE.type == "cuda" else f"a CPU with {threads} torch thread(s)"
    out = []
    for row in rows:
        kind, kwargs = specs[row["name"]]
        if "(one process)" in row["name"]:
            continue
        entry = {"script": SCRIPT_OF[kind], "row": row["name"], "policy_update_interval":
                 kwargs.get("policy_update_interval", 1), "updates_per_s": round(row["fast"], 3)}
        if "obs_dim" in kwargs:
            entry["obs_dim"] = kwargs["obs_dim"]
        out.append(entry)
    about = (f"python benchmark/update_speed.py {' '.join(sys.argv[1:])} on {where}, torch {torch.__version__}; "
             "sweep.py --cost takes, of the rows nearest a run, the first listed")
    with open(path, "w") as f:
        json.dump({"about": about, "device": f"{where}, one run at a time", "rows": out}, f, indent=1)
    print(f"wrote {path} ({len(out)} rows)", file=sys.stderr)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (2 = this machine's cores)")
    parser.add_argument("--windows", type=int, default=5, help="alternating timing windows per configuration")
    parser.add_argument("--window-updates", type=int, default=60, help="critic updates per window")
    parser.add_argument("--quick", action="store_true", help="2 windows of 20 updates, Hopper sizes only")
    parser.add_argument("--no-compile", action="store_true", help="skip the rows with --compile (each compile takes ~1 min)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda; on cuda, --cudagraphs rows come first")
    parser.add_argument("--exact", action="store_true", help="--only names whole rows (each row its own run)")
    parser.add_argument("--only", nargs="+", metavar="TEXT",
                        help="only the rows whose name contains one of these (e.g. cudagraphs scaleac_pixel); "
                             "the run-throughput and size lines only with `throughput` among them")
    parser.add_argument("--rates-out", metavar="PATH", help="also write the rows' rates for sweep.py --cost --rates")
    opts = parser.parse_args()
    global DEVICE
    DEVICE = torch.device(opts.device)
    torch.set_num_threads(opts.threads)
    torch.manual_seed(0)
    np.random.seed(0)
    windows, window_updates = (2, 20) if opts.quick else (opts.windows, opts.window_updates)

    bound = matmul_rate()
    # ours runs as the scripts run it (their allocator setting), the plain reference with glibc's defaults
    tuned, default = True, False  # keep_freed of a side's worker process
    configs = []
    sizes = {"Hopper": SIZES["Hopper"]} if opts.quick else SIZES
    for size_name, (obs_dim, act_dim) in sizes.items():
        for t_theta in (20, 1):
            configs.append((f"scaleac_state {size_name} ({obs_dim}, {act_dim}) T_theta={t_theta}",
                            (tuned, "scaleac", dict(obs_dim=obs_dim, act_dim=act_dim, policy_update_interval=t_theta)),
                            (default, "plain", dict(obs_dim=obs_dim, act_dim=act_dim, num_critics=10,
                                                    policy_update_interval=t_theta))))
    if not opts.quick:  # the user's command: Humanoid at replay ratio 64 (actor at updates 20, 40, 60 and 64)
        obs_dim, act_dim = SIZES["Humanoid"]
        configs.append((f"scaleac_state Humanoid ({obs_dim}, {act_dim}) T_theta=20, replay ratio 64",
                        (tuned, "scaleac", dict(obs_dim=obs_dim, act_dim=act_dim, policy_update_interval=20,
                                                replay_ratio=64)),
                        (default, "plain", dict(obs_dim=obs_dim, act_dim=act_dim, num_critics=10,
                                                policy_update_interval=20))))
    for size_name in (["Hopper"] if opts.quick else ["Hopper", "Humanoid"]):
        obs_dim, act_dim = SIZES[size_name]
        configs.append((f"sac_rr {size_name} ({obs_dim}, {act_dim})", (tuned, "sac", dict(obs_dim=obs_dim, act_dim=act_dim)),
                        (default, "plain", dict(obs_dim=obs_dim, act_dim=act_dim, num_critics=2,
                                                policy_update_interval=1))))
    hopper = dict(obs_dim=11, act_dim=3)
    plain_hopper = dict(hopper, num_critics=10, policy_update_interval=20)
    if DEVICE.type == "cpu":  # both sides under the same allocator setting: the code's share of the ratio
        for keep, label in ((default, "glibc defaults"), (tuned, "keep_freed_cpu_memory")):
            configs.append((f"scaleac_state Hopper T_theta=20, both sides with {label} (one process)",
                            (keep, "scaleac", dict(hopper, policy_update_interval=20)), (keep, "plain", plain_hopper),
                            True))
    if not opts.no_compile:  # --compile: the same updates through torch.compile (compile time not timed)
        configs.append(("scaleac_state Hopper (11, 3) T_theta=20, --compile",
                        (tuned, "scaleac", dict(hopper, policy_update_interval=20, extra={"compile": True})),
                        (default, "plain", plain_hopper)))
    if DEVICE.type == "cuda":  # the GPU path first: the whole update as one CUDA graph
        graphed = []
        for size_name, replay_ratio in (("Hopper", 20), ("Humanoid", 20), ("Humanoid", 64)):
            size = dict(obs_dim=SIZES[size_name][0], act_dim=SIZES[size_name][1])
            graphed.append((f"scaleac_state {size_name} T_theta=20, replay ratio {replay_ratio}, --cudagraphs",
                            (tuned, "scaleac", dict(size, policy_update_interval=20, replay_ratio=replay_ratio,
                                                    extra={"cudagraphs": True})),
                            (default, "plain", dict(size, num_critics=10, policy_update_interval=20))))
        graphed.append(("sac_rr Hopper, --cudagraphs", (tuned, "sac", dict(hopper, extra={"cudagraphs": True})),
                        (default, "plain", dict(hopper, num_critics=2, policy_update_interval=1))))
        configs = graphed + configs
        if not opts.no_compile:  # the user's command's size compiled; and with graphs too, Hopper only (compiles are slow)
            humanoid = dict(obs_dim=SIZES["Humanoid"][0], act_dim=SIZES["Humanoid"][1])
            configs.append(("scaleac_state Humanoid (348, 17) T_theta=20, --compile",
                            (tuned, "scaleac", dict(humanoid, policy_update_interval=20, extra={"compile": True})),
                            (default, "plain", dict(humanoid, num_critics=10, policy_update_interval=20))))
            configs.append(("scaleac_state Hopper T_theta=20, --cudagraphs --compile",
                            (tuned, "scaleac", dict(hopper, policy_update_interval=20,
                                                    extra={"cudagraphs": True, "compile": True})),
                            (default, "plain", plain_hopper)))

    pixel_windows, pixel_updates = (2, 1) if opts.quick else (3, 3 if DEVICE.type == "cpu" else 30)  # ~1 s an update on 2 CPU cores
    pixel_name = "scaleac_pixel N=10 (batch 256, T_theta=1)"
    configs.append((pixel_name, (tuned, "pixel", {}), (default, "plain_pixel", {}), False, pixel_windows, pixel_updates))
    if DEVICE.type == "cpu":  # the code's share of the pixel ratio: both sides under the scripts' settings
        configs.append(("scaleac_pixel N=10, both sides with keep_freed_cpu_memory and updates_on_the_heap (one process)",
                        (tuned, "pixel", {}), (tuned, "plain_pixel", {"on_heap": True}), True, pixel_windows,
                        pixel_updates))
    configs.sort(key=lambda config: "--compile" in config[0])  # compiling takes minutes: those rows last
    if opts.only:
        configs = [c for c in configs if any(text == c[0] if opts.exact else text in c[0] for text in opts.only)]

    rows, pixel = [], None
    specs = {c[0]: (c[1][1], c[1][2]) for c in configs}  # each row's kind and sizes, for --rates-out
    start = time.time()
    for name, ours, plain, *rest in configs:
        same_process, (row_windows, row_updates) = bool(rest and rest[0]), rest[1:] or (windows, window_updates)
        rows.append(bench(name, ours, plain, row_windows, row_updates, bound, opts.threads, same_process))
        progress(rows[-1], start)
        pixel = rows[-1] if name == pixel_name else pixel
        if opts.rates_out:  # after every row: a run cut off keeps the rows it measured
            write_rates(opts.rates_out, rows, specs, opts.threads)
    if opts.only and "throughput" not in opts.only:
        print_table(rows, bound, opts.threads)
        print(f"\n(total {time.time() - start:.0f}s)")
        return
    raw, loop, whole, learning = run_throughput(opts.threads)
    print(f"  done: run throughput ({time.time() - start:.0f}s)", file=sys.stderr)

    print_table(rows, bound, opts.threads)
    print(f"\nsac_rr.py Hopper-v5, replay ratio 1 (env steps/s): raw env.step {raw:.0f}; the training loop with no "
          f"updates {loop:.0f} ({100 * loop / raw:.0f}% of raw); a whole run (1000 random + {learning} learning steps) {whole:.0f}")
    if pixel is not None:  # sizes, from the measured rows' agents
        print(f"scaleac_pixel.py replay: {pixel['info']['bytes_per_slot']} bytes per stored transition (one 3x84x84 uint8 "
              f"frame = {3 * 84 * 84} bytes, + action, reward, flags; an episode of T steps takes T + 1 slots)")
        print("\n| checkpoint (default flags) | agent part (bytes) | replay buffer (bytes per transition) |\n|---|---|---|")
        for name, (fixed, per_transition) in checkpoint_fixed_bytes().items():
            print(f"| {name} | {fixed:,} | {per_transition} |")
        print(f"| scaleac_pixel (4 action dims) | {pixel['info']['agent_bytes']:,} | {pixel['info']['bytes_per_slot']} |")
    print(f"\n(total {time.time() - start:.0f}s)")


if __name__ == "__main__":
    main()
