# Visual ScaleAC (Algorithm 2 of the paper): DrQ-v2 + REDQ in-target minimisation + Shrink & Perturb.
# Paper: "ScaleAC: Scale Actor-Critic by Replay Ratio": Algorithm 2 (`# Line k` marks its lines), the
# target and losses of Eq. (13)-(15), Shrink & Perturb (Eq. (6)-(7)) on encoder, actor and critic, random
# shift, dormant neurons (Definition 1, Eq. (5)). Docs: docs/scaleac_pixel.md (Algorithm 2 line by line).
#   visual ScaleAC: python scaleac_pixel.py --env-id hopper-hop --replay-ratio 8   (--method visual-scaleac)
#   DrQ-v2:         python scaleac_pixel.py --method drqv2 --env-id hopper-hop   (--num-critics 2 --replay-ratio 0.5
#                       --actor-q min --no-shrink-perturb)
#   Adaptive RR:    python scaleac_pixel.py --method adaptive-rr --env-id hopper-hop   (the same and --adaptive-rr)
# The algorithm reads top to bottom; what the paper does not describe (environment wrappers, input
# checks, checkpoints, speed plumbing) follows the banner at the end of the file.
import ast
import ctypes
import difflib
import importlib.metadata
import importlib.util
import inspect
import json
import math
import os
import platform
import random
import signal
import subprocess
import sys
import textwrap
import time
import uuid
from collections import deque
from collections.abc import Iterable
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields, make_dataclass, replace
from typing import Annotated, Literal, Optional, Union, get_args, get_origin, get_type_hints

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from tqdm import tqdm

FRAME_SIZE = 84  # DrQ-v2 renders 84x84 RGB
EVAL_SEED_OFFSET = 10_000  # the evaluation env's seed: seed + this
MEASURE_SEED_OFFSET = 20_000  # the measurements' own generator's seed: seed + this
# DrQ-v2's difficulty classes (cfgs/task/{easy,medium,hard}.yaml): humanoid is hard, these are easy, the rest medium
DRQV2_EASY_TASKS = {"cartpole-balance", "cartpole-balance_sparse", "cartpole-swingup", "ball_in_cup-catch",
                    "finger-spin", "hopper-stand", "pendulum-swingup", "walker-stand", "walker-walk"}
# each class's exploration-noise schedule linear(1.0, 0.1, duration), duration in agent steps
STD_SCHEDULE_STEPS = {"easy": 100_000, "medium": 500_000, "hard": 2_000_000}
# each class's run length, DrQ-v2's num_train_frames: in frames (agent steps = frames / action repeat)
TRAIN_FRAMES = {"easy": 1_100_000, "medium": 3_100_000, "hard": 30_100_000}
# DrQ-v2's per-task overrides (cfgs/task/<task>.yaml); humanoid's lr and feature_dim are set by domain below
DRQV2_TASK_OVERRIDES = {
    "walker-stand": {"n_step": 1, "batch_size": 512},
    "walker-walk": {"n_step": 1, "batch_size": 512},
    "walker-run": {"n_step": 1, "batch_size": 512},
    "quadruped-run": {"buffer_size": 100_000},
}


@dataclass
class Args:
    """Visual ScaleAC (Algorithm 2) on DrQ-v2, DrQ-v2 itself and Adaptive RR (docs/scaleac_pixel.md).
    `python scaleac_pixel.py evaluate --help`: a saved agent's returns."""

    # Algorithm 2 (what ScaleAC adds to DrQ-v2)
    method: Literal["visual-scaleac", "drqv2", "adaptive-rr"] = "visual-scaleac"
    """the paper's method: it decides each setting below left unset (None; the README's table, docs/scaleac_pixel.md)"""
    env_id: str = "hopper-hop"
    """a DeepMind Control task as domain-task (hopper-hop, walker-stand, reacher-hard, ...)"""
    total_timesteps: Optional[int] = None
    """agent steps, frames / action repeat (None: DrQ-v2's frames for the task: easy 1.1M, medium 3.1M, hard 30.1M)"""
    replay_ratio: Optional[float] = None
    """N_RR: updates per agent step; fractions allowed (0.5 = one update every 2 steps; None: 8, DrQ-v2's 0.5)"""
    policy_update_interval: int = 1
    """T_theta: actor update on every T_theta-th update and the last of each step (Appendix C: 1)"""
    num_critics: Optional[int] = None
    """N: critic heads in the ensemble (None: 10, DrQ-v2's 2)"""
    num_min_critics: int = 2
    """M: distinct target critics drawn per minibatch for the in-target minimum (Eq. (13))"""
    actor_q: Optional[Literal["mean", "min"]] = None
    """the critic heads in the actor's objective: their mean (Eq. (15), ScaleAC) or their min (DrQ-v2's twin Q)"""
    augmentation: bool = True
    """random shift (+-4 whole pixels, DrQ-v2's) of obs and next obs in every minibatch (Line 7)"""
    shrink_perturb: Optional[bool] = None
    """periodic Shrink & Perturb of encoder, actor and critic towards their initial parameters (Lines 18-19; None:
    on, off for DrQ-v2 and Adaptive RR)"""
    shrink_perturb_interval: int = 2000
    """T_R: agent steps between two Shrink & Perturb events (fires when t mod T_R = 0)"""
    shrink_perturb_alpha: float = 0.8
    """alpha: share of the current parameters kept (0 = full reset, 1 = no change)"""
    shrink_perturb_networks: str = "encoder+critic+actor"
    """networks that Shrink & Perturb touches (any of encoder, critic, actor joined by +; Appendix C: all three)"""
    shrink_perturb_targets: Literal["shrink", "keep"] = "shrink"
    """target critic at an S&P event: the same interpolation towards its initial value, or untouched"""
    shrink_perturb_optimizer: Literal["keep", "reset"] = "keep"
    """Adam moments of the networks S&P touches: kept or zeroed"""
    # DrQ-v2 (Yarats et al. 2022; its official code)
    action_repeat: int = 2
    """frames per agent step (the action is repeated, the rewards summed)"""
    frame_stack: int = 3
    """consecutive RGB frames stacked as the observation (9 channels)"""
    buffer_size: Optional[int] = None
    """replay capacity in transitions (None: DrQ-v2's 1e6, 1e5 on quadruped-run)"""
    batch_size: Optional[int] = None
    """minibatch size of each gradient update (None = DrQ-v2's: 256, 512 on walker-stand/walk/run)"""
    learning_starts: int = 2000
    """agent steps of uniform random actions (4000 seed frames) before the first update"""
    lr: Optional[float] = None
    """Adam learning rate of encoder, actor and critic (None = 1e-4, 8e-5 on humanoid)"""
    feature_dim: Optional[int] = None
    """width of the actor's and critic's trunk (None = 50, 100 on humanoid)"""
    hidden_dim: int = 1024
    """width of the two hidden layers of actor and critic heads"""
    gamma: float = 0.99
    """discount factor"""
    n_step: Optional[int] = None
    """n-step returns (None = DrQ-v2's: 3, 1 on walker-stand/walk/run)"""
    tau: float = 0.01
    """target critic update: target <- (1 - tau) * target + tau * online"""
    std_schedule_steps: Optional[int] = None
    """agent steps over which the exploration std falls from 1.0 to 0.1 (None: DrQ-v2's per task difficulty)"""
    std_clip: float = 0.3
    """clip of the policy noise in the target and the actor loss"""
    # Adaptive RR (Ma et al. 2024), a baseline
    adaptive_rr: Optional[bool] = None
    """Adaptive RR: start at --adaptive-rr-low, switch once to --adaptive-rr-high when the critic's FAU has settled"""
    adaptive_rr_low: float = 0.5
    """replay ratio before the switch"""
    adaptive_rr_high: float = 2.0
    """replay ratio after the switch"""
    adaptive_rr_check_episodes: int = 50
    """episodes between two checks of the critic's fraction of active units (FAU)"""
    adaptive_rr_fau_gap: float = 0.001
    """switch when the critic's mean FAU moved by at most this since the previous check"""

    # Evaluation, dormant neurons and logging
    eval_interval: int = 5000
    """agent steps between evaluations (10k frames; 0 = off)"""
    eval_episodes: int = 10
    """episodes per evaluation, with the noiseless action"""
    dormant_interval: int = 5000
    """agent steps between dormant-neuron measurements (0 = off)"""
    dormant_tau: float = 0.01
    """a neuron (a channel, for convolutions) is tau-dormant when its normalised score (Eq. (5)) is <= tau"""
    dormant_batch_size: int = 256
    """replay samples scored by the dormant metric (at least 256)"""
    log_interval: int = 100
    """env steps between two logs of losses and SPS"""
    exp_name: Optional[str] = None
    """the name of this experiment (part of the run name; the W&B group; None: the method's name)"""
    run_name: Optional[str] = None
    """the run directory's name under runs/ (None: {env_id}__{exp_name}__{seed}__{unix time}; not one in use)"""
    track: bool = False
    """log to Weights & Biases (needs the `track` extra)"""
    wandb_project_name: str = "scaleac-clean"
    """the Weights & Biases project"""
    wandb_entity: Optional[str] = None
    """the Weights & Biases entity (team)"""
    wandb_tags: Optional[str] = None
    """more W&B tags, comma-separated, beside exp_name, the env id and rrK (W&B's WANDB_TAGS=a,b adds too)"""
    capture_video: bool = False
    """record each evaluation's first episode as `videos/{run_name}/eval_{step}.mp4` (to W&B with --track)"""
    progress_bar: bool = True
    """show a progress bar (only when stdout is a terminal)"""

    # Run infrastructure
    seed: int = 1
    """seed of the experiment (Python, NumPy, torch and the environments)"""
    torch_deterministic: bool = True
    """deterministic kernels (cuDNN, cuBLAS, torch's): a CPU run repeats bit for bit, a GPU run as far as it can"""
    cuda: bool = True
    """use CUDA when it is available"""
    num_threads: int = 0
    """torch CPU threads (0 = torch's default)"""
    max_episode_steps: Optional[int] = None
    """override the task's time limit, in agent steps (None = its own: 1000 frames)"""
    checkpoint_interval: int = 10_000
    """agent steps between checkpoints, at the first episode end past each multiple (0: only at a stop and the end)"""
    resume: Optional[str] = None
    """continue the run of this checkpoint (a checkpoint file or its run directory)"""
    save_model: bool = False
    """save encoder, actor and critic alone: at the end to `runs/{run_name}/{exp_name}.model`, and at each
    evaluation that beats the best so far (eval/episodic_return) to `runs/{run_name}/best.model`"""
    drop_final_replay: bool = False
    """write the final checkpoint without its replay buffer (a pixel run's is ~20 GB): evaluate reads it,
    --resume cannot go on from it"""
    compile: bool = False
    """torch.compile the update step (works on CPU and GPU; the first updates pay the compile time)"""
    cudagraphs: bool = False
    """capture the whole update step as a CUDA graph: no host sync inside an update (needs CUDA)"""
    tf32: bool = False
    """TF32 matmuls and convolutions on CUDA (faster on Ampere and later, 10-bit mantissas); off: full FP32"""

    def __post_init__(self):  # Shimmy's and CleanRL's spelling of a DMC task: dm_control/hopper-hop-v0 is hopper-hop
        if str(self.env_id).startswith("dm_control/") and self.env_id.endswith("-v0"):
            self.env_id = self.env_id.removeprefix("dm_control/").removesuffix("-v0")


# ---------------------------------------------------------------------------------------------
# The settings a run uses: the method's and the task's (DrQ-v2's configuration), in one place (resolve)
# ---------------------------------------------------------------------------------------------
# The paper's methods this script runs (--method NAME), each with the settings it decides (the README's table)
METHODS = {"visual-scaleac": dict(num_critics=10, replay_ratio=8.0, shrink_perturb=True, actor_q="mean",
                                  adaptive_rr=False),
           "drqv2": dict(num_critics=2, replay_ratio=0.5, shrink_perturb=False, actor_q="min", adaptive_rr=False),
           "adaptive-rr": dict(num_critics=2, replay_ratio=0.5, shrink_perturb=False, actor_q="min", adaptive_rr=True)}


def training_device(args: Args) -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")


def difficulty(env_id: str) -> str:  # DrQ-v2's class of a task
    domain = env_id.split("-", 1)[0]
    return "hard" if domain == "humanoid" else ("easy" if env_id in DRQV2_EASY_TASKS else "medium")


def method_settings(method: str, env_id: str) -> dict:
    """What the --method decides (on any task here): its METHODS entry, and its name as --exp-name."""
    if method not in METHODS:  # from Python; the command line's tyro lists the choices
        raise ValueError(f"method must be one of {', '.join(METHODS)} (got {method!r})")
    return {**METHODS[method], "exp_name": method}


def resolve(args: Args) -> Args:
    """The Args a run uses. A setting left None takes the --method's (method_settings), else DrQ-v2's for the
    task (its cfgs/task files, which the paper ran pixels with; Appendix B). train() and the agent call it, so
    the command line, a Python caller and any harness run the same experiment for the same Args."""
    humanoid, level = args.env_id.split("-", 1)[0] == "humanoid", difficulty(args.env_id)
    task = {**dict(n_step=3, batch_size=256, buffer_size=1_000_000, std_schedule_steps=STD_SCHEDULE_STEPS[level],
                   total_timesteps=TRAIN_FRAMES[level] // args.action_repeat, lr=8e-5 if humanoid else 1e-4,
                   feature_dim=100 if humanoid else 50), **DRQV2_TASK_OVERRIDES.get(args.env_id, {})}
    settings = {**task, **method_settings(args.method, args.env_id)}  # the method's win over the task's
    return replace(args, **{name: value for name, value in settings.items() if getattr(args, name) is None})


# ---------------------------------------------------------------------------------------------
# Networks (DrQ-v2's, with N critic heads)
# ---------------------------------------------------------------------------------------------
def orthogonal_init_(module: nn.Module) -> None:
    # DrQ-v2's weight_init: orthogonal weights (gain sqrt(2) for convolutions), zero biases
    if isinstance(module, nn.Linear):
        nn.init.orthogonal_(module.weight)
        nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Conv2d):
        nn.init.orthogonal_(module.weight, nn.init.calculate_gain("relu"))
        nn.init.zeros_(module.bias)


class Encoder(nn.Module):
    """obs / 255 - 0.5, then four 3x3 convolutions of 32 channels, strides 2, 1, 1, 1, ReLU."""

    def __init__(self, in_channels: int, size: int = FRAME_SIZE):
        super().__init__()
        self.convs = nn.ModuleList([nn.Conv2d(in_channels, 32, 3, stride=2)] +
                                   [nn.Conv2d(32, 32, 3, stride=1) for _ in range(3)])
        out = (size - 3) // 2 + 1 - 6  # 84 -> 41 -> 39 -> 37 -> 35
        self.repr_dim = 32 * out * out
        self.apply(orthogonal_init_)

    def hidden_activations(self, obs: torch.Tensor) -> list:
        h, out = obs / 255.0 - 0.5, []
        for conv in self.convs:
            h = F.relu(conv(h))
            out.append(h)
        return out

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.hidden_activations(obs)[-1].flatten(1)


class EnsembleLinear(nn.Module):
    """N independent linear layers stored as one stacked weight [N, in, out]: one batched matmul
    replaces N (the N critic heads cost one pass)."""

    def __init__(self, num_members: int, in_features: int, out_features: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_members, in_features, out_features))
        self.bias = nn.Parameter(torch.zeros(num_members, 1, out_features))
        for member in self.weight.data:  # orthogonal per member, as DrQ-v2's separate Linear layers
            nn.init.orthogonal_(member.T)

    def forward(self, x: torch.Tensor, members: Optional[torch.Tensor] = None) -> torch.Tensor:
        weight, bias = self.weight, self.bias
        if members is not None:
            weight, bias = weight[members], bias[members]
        return torch.baddbmm(bias, x, weight)


def trunk(repr_dim: int, feature_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(repr_dim, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())


class Critic(nn.Module):
    """A trunk Linear -> LayerNorm -> Tanh, then N Q heads (2 hidden layers of 1024, ReLU)."""

    def __init__(self, repr_dim, act_dim, feature_dim, hidden_dim, num_critics):
        super().__init__()
        self.num_critics = num_critics
        self.trunk = trunk(repr_dim, feature_dim)
        self.fc1 = EnsembleLinear(num_critics, feature_dim + act_dim, hidden_dim)
        self.fc2 = EnsembleLinear(num_critics, hidden_dim, hidden_dim)
        self.fc3 = EnsembleLinear(num_critics, hidden_dim, 1)
        self.trunk.apply(orthogonal_init_)

    def hidden_activations(self, h, action, members=None) -> list:
        features = self.trunk(h)
        n = self.num_critics if members is None else len(members)
        x = torch.cat([features, action], dim=-1).expand(n, -1, -1)  # same input for every head: a view
        # in place on the matmul output (its backward does not need it): one [N, B, H] buffer fewer
        h1 = F.relu_(self.fc1(x, members))
        h2 = F.relu_(self.fc2(h1, members))
        return [features, h1, h2]

    def forward(self, h, action, members=None) -> torch.Tensor:
        """Q values [N, B] (or [M, B] for a subset of heads)."""
        return self.fc3(self.hidden_activations(h, action, members)[-1], members).squeeze(-1)


class Actor(nn.Module):
    """Deterministic policy mu_theta(s) = tanh(MLP(trunk(h))); acting adds Gaussian noise, unclipped
    (DrQ-v2 clips the noise of the target policy and of the actor update only)."""

    def __init__(self, repr_dim, act_dim, feature_dim, hidden_dim):
        super().__init__()
        self.trunk = trunk(repr_dim, feature_dim)
        self.fc1 = nn.Linear(feature_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, hidden_dim)
        self.fc_mu = nn.Linear(hidden_dim, act_dim)
        self.apply(orthogonal_init_)

    def hidden_activations(self, h) -> list:
        features = self.trunk(h)
        h1 = F.relu(self.fc1(features))
        h2 = F.relu(self.fc2(h1))
        return [features, h1, h2]

    def forward(self, h) -> torch.Tensor:
        return torch.tanh(self.fc_mu(self.hidden_activations(h)[-1]))


def sample_action(mu: torch.Tensor, std: float, clip: Optional[float], noise=None) -> torch.Tensor:
    """DrQ-v2's truncated normal: mu + clip(std * eps, -c, c), kept inside (-1, 1); the clamp
    passes gradients straight through, as DrQ-v2's does."""
    eps = std * (torch.randn_like(mu) if noise is None else noise)
    if clip is not None:
        eps = eps.clamp(-clip, clip)
    action = mu + eps
    bound = 1.0 - 1e-6
    return action - action.detach() + action.detach().clamp(-bound, bound)


def std_schedule(step: int, duration: int, initial: float = 1.0, final: float = 0.1) -> float:
    """DrQ-v2's linear(1.0, 0.1, duration) exploration std, in agent steps."""
    mix = min(max(step / duration, 0.0), 1.0)
    return (1.0 - mix) * initial + mix * final


# ---------------------------------------------------------------------------------------------
# Random shift (Section 3.4; DrQ-v2): "bilinear interpolation" at whole-pixel offsets
# ---------------------------------------------------------------------------------------------
def random_shift(images: torch.Tensor, pad: int = 4, shifts: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Replicate-pad by `pad`, then resample an 84x84 window at an integer offset in [0, 2 pad]
    per sample and axis with grid_sample's bilinear mode (align_corners=False), as DrQ-v2's code: the
    offsets are whole pixels, so every sample lands on a pixel centre and nothing is interpolated.
    `shifts` [B, 2] (x, y) fixes the offsets (tests)."""
    n, _, h, w = images.shape
    padded = F.pad(images, (pad, pad, pad, pad), mode="replicate")
    # sampling grid of the unshifted window, in the padded image's normalised coordinates
    eps = 1.0 / (h + 2 * pad)
    coords = torch.linspace(-1.0 + eps, 1.0 - eps, h + 2 * pad, device=images.device, dtype=images.dtype)[:h]
    base = torch.stack(torch.meshgrid(coords, coords, indexing="xy"), dim=-1)  # [h, w, (x, y)]
    if shifts is None:
        shifts = torch.randint(0, 2 * pad + 1, (n, 2), device=images.device)
    grid = base.unsqueeze(0) + shifts.to(images.dtype).view(n, 1, 1, 2) * (2.0 / (h + 2 * pad))
    return F.grid_sample(padded, grid, padding_mode="zeros", align_corners=False)


# ---------------------------------------------------------------------------------------------
# Replay: each frame stored once; stacks and n-step returns rebuilt at sample time
# ---------------------------------------------------------------------------------------------
RANDOM_BITS = 62  # uniform_indices: 62 random bits reduced modulo the size
CPU_INITIAL_SLOTS = 16_384  # the frame buffer's first storage on CPU; it doubles as it fills
BUFFER_FIELDS = ("frames", "actions", "rewards", "terminations", "episode_ends", "valid", "positions")


def uniform_indices(batch_size: int, size: torch.Tensor, generator: Optional[torch.Generator] = None) -> torch.Tensor:
    """Uniform integers in [0, size), `size` a device tensor: no host sync, so it runs inside a CUDA
    graph while the buffer grows. 62 random bits modulo size favour no index by more than
    size / 2^62 (2e-12 at 10^7 transitions); float32 `rand() * size` favours some by ~6% at 10^6."""
    device = size.device if generator is None else generator.device  # a CPU generator: portable state
    bits = torch.randint(0, 2**RANDOM_BITS, (batch_size,), device=device, generator=generator)
    return bits.to(size.device) % size


class FrameReplayBuffer:
    """A ring of slots, one per frame. Slot s holds frame f_t of an episode, its position t in
    the episode and, once the next frame has arrived, the action a_t, reward r_t, whether that
    step terminated and whether it was the episode's last. An episode of T steps takes T + 1
    slots. A sample at slot s stacks frames t-k+1..t (repeating the episode's first frame, as at
    an episode start) and sums up to n rewards, stopping at the episode's end or at the newest
    frame. On CPU storage starts small and doubles as it fills, up to `capacity` slots (untouched
    pages cost nothing there); on CUDA all of it is allocated at once (growing would hold old and
    new storage together and record the CUDA graphs again)."""

    def __init__(self, capacity: int, frame_shape, act_dim: int, frame_stack: int, n_step: int, gamma: float,
                 device, initial_capacity: Optional[int] = None):
        self.max_capacity, self.frame_shape, self.act_dim = capacity, tuple(frame_shape), act_dim
        self.frame_stack, self.n_step, self.gamma, self.device = frame_stack, n_step, gamma, device
        self.ptr, self.size, self.version = 0, 0, 0  # version changes when storage is reallocated
        self.last_position = 0  # the newest frame's position in its episode, kept on the host
        self.size_tensor = torch.zeros((), dtype=torch.int64, device=device)
        if initial_capacity is None:
            initial_capacity = capacity if torch.device(device).type == "cuda" else CPU_INITIAL_SLOTS
        self._allocate(min(capacity, initial_capacity))

    def _allocate(self, capacity: int) -> None:
        old = getattr(self, "frames", None)
        new = {
            "frames": torch.empty((capacity, *self.frame_shape), dtype=torch.uint8, device=self.device),
            "actions": torch.zeros((capacity, self.act_dim), dtype=torch.float32, device=self.device),
            "rewards": torch.zeros((capacity,), dtype=torch.float32, device=self.device),
            "terminations": torch.zeros((capacity,), dtype=torch.bool, device=self.device),
            "episode_ends": torch.zeros((capacity,), dtype=torch.bool, device=self.device),
            "valid": torch.zeros((capacity,), dtype=torch.bool, device=self.device),  # slot has a next frame
            "positions": torch.zeros((capacity,), dtype=torch.int32, device=self.device),
        }
        if old is not None:  # growth happens before the ring ever wraps: copy the filled prefix
            for key, tensor in new.items():
                tensor[: self.size] = getattr(self, key)[: self.size]
            self.version += 1
        for key, tensor in new.items():
            setattr(self, key, tensor)
        self.capacity = capacity

    def bytes_per_slot(self) -> int:
        return sum(getattr(self, k)[0].numel() * getattr(self, k).element_size() for k in BUFFER_FIELDS)

    def _write_frame(self, frame, position: int) -> None:
        if self.ptr == self.capacity and self.capacity < self.max_capacity:
            self._allocate(min(2 * self.capacity, self.max_capacity))
        self.ptr %= self.capacity
        s = self.ptr
        self.frames[s] = torch.as_tensor(frame)
        self.positions[s], self.last_position = position, position
        self.valid[s] = False
        self.episode_ends[s] = False
        # older slots just after s stacked frames back into s: they are no longer whole
        for k in range(1, self.frame_stack):
            self.valid[(s + k) % self.capacity] = False
        self.ptr += 1
        self.size = min(self.size + 1, self.capacity)
        self.size_tensor.fill_(self.size)

    def add_first(self, frame) -> None:
        """The first frame of an episode."""
        self._write_frame(frame, 0)

    def add(self, action, reward: float, terminated: bool, truncated: bool, next_frame) -> None:
        """The step from the newest frame: its action, reward and ends, then the next frame."""
        c = (self.ptr - 1) % self.capacity
        self.actions[c] = torch.as_tensor(action, dtype=torch.float32)
        self.rewards[c] = float(reward)
        self.terminations[c] = bool(terminated)
        self.episode_ends[c] = bool(terminated or truncated)
        self.valid[c] = True
        self._write_frame(next_frame, self.last_position + 1)

    def has_samples(self) -> bool:
        """Whether any slot can be sampled yet (a host read: asked at measurements only)."""
        return bool(self.valid.any())

    def stack(self, slots: torch.Tensor) -> torch.Tensor:
        """[B, 3k, H, W] uint8: frames t-k+1..t of each slot's episode, the first frame repeated."""
        back = torch.arange(self.frame_stack - 1, -1, -1, device=self.device)  # k-1, ..., 0
        offsets = torch.minimum(back.unsqueeze(0), self.positions[slots].unsqueeze(1))
        frames = self.frames[(slots.unsqueeze(1) - offsets) % self.capacity]  # [B, k, 3, H, W]
        return frames.flatten(1, 2)

    def nstep(self, slots: torch.Tensor):
        """sum_{j<k} gamma^j r_{t+j}, the bootstrap discount (gamma^k, or 0 after a termination)
        and the slot of s_{t+k}, with k <= n steps that stay inside the episode and the data."""
        ret = torch.zeros(slots.shape, dtype=torch.float32, device=self.device)
        discount = torch.ones_like(ret)
        next_slots = slots.clone()
        alive = torch.ones(slots.shape, dtype=torch.bool, device=self.device)
        for j in range(self.n_step):
            s = (slots + j) % self.capacity
            ret = ret + torch.where(alive, discount * self.rewards[s], 0.0)
            discount = torch.where(alive, discount * self.gamma * (~self.terminations[s]).float(), discount)
            next_slots = torch.where(alive, (s + 1) % self.capacity, next_slots)
            alive = alive & ~self.episode_ends[s] & self.valid[(s + 1) % self.capacity]
        return ret, discount, next_slots

    def sample_slots(self, batch_size: int, generator: Optional[torch.Generator] = None) -> torch.Tensor:
        """Uniform over the slots that start a transition, with no host sync: 3B uniform draws,
        keeping the first B valid ones in draw order (graph safe; valid slots are the vast majority)."""
        candidates = uniform_indices(3 * batch_size, self.size_tensor, generator)
        invalid = (~self.valid[candidates]).to(torch.uint8)
        order = torch.argsort(invalid, stable=True)[:batch_size]
        return candidates[order]

    def sample(self, batch_size: int, generator: Optional[torch.Generator] = None) -> dict:
        slots = self.sample_slots(batch_size, generator)
        ret, discount, next_slots = self.nstep(slots)
        return {"obs": self.stack(slots), "actions": self.actions[slots], "rewards": ret, "discounts": discount,
                "next_obs": self.stack(next_slots)}

    def state_dict(self) -> dict:
        """The filled part only, copied straight to the host (a checkpoint)."""
        return {"ptr": self.ptr, "size": self.size, "capacity": self.capacity,
                **{k: getattr(self, k)[: self.size].to("cpu", copy=True) for k in BUFFER_FIELDS}}

    def load_state_dict(self, state: dict) -> None:
        size, ptr, data = state["size"], state["ptr"], {k: state[k] for k in BUFFER_FIELDS}
        wrapped = size == state["capacity"] and ptr % state["capacity"] != 0
        if wrapped and state["capacity"] != self.max_capacity:  # may grow now: lay the ring out oldest first
            order = torch.cat([torch.arange(ptr, size), torch.arange(0, ptr)])[-self.max_capacity:]
            data = {k: v[order] for k, v in data.items()}
            size = ptr = len(order)
        self.size = 0  # nothing to copy into new storage: the checkpoint's rows follow
        capacity = max(min(size, self.max_capacity) if wrapped else state["capacity"], self.capacity)
        if capacity != self.capacity:  # on CUDA the storage is whole from the start
            self._allocate(capacity)
        for k in BUFFER_FIELDS:
            getattr(self, k)[:size] = data[k]
        self.ptr, self.size = ptr, size
        self.size_tensor.fill_(self.size)


# ---------------------------------------------------------------------------------------------
# Dormant neurons, Definition 1 / Eq. (5)
# ---------------------------------------------------------------------------------------------
def dormant_scores(activation: torch.Tensor) -> torch.Tensor:
    """Eq. (5): d_j = E|rho_j(x)| / (1/N_l sum_k E|rho_k(x)|), per neuron of one layer.

    `activation` is [B, H] for one layer, [N, B, H] for an ensemble (each member is its own
    layer), or [B, C, H, W] for a convolution (a channel is a neuron; batch and positions
    are averaged). Returns the scores with the neuron axis last ([H], [N, H] or [C]).
    """
    if activation.dim() == 4:  # convolution: average over batch and spatial positions
        mean_abs = activation.abs().mean(dim=(0, 2, 3))
    else:
        mean_abs = activation.abs().mean(dim=-2)
    layer_mean = mean_abs.mean(dim=-1, keepdim=True)
    # a layer whose every neuron is silent has score 0 everywhere: all dormant
    return torch.where(layer_mean > 0, mean_abs / layer_mean.clamp_min(torch.finfo(mean_abs.dtype).tiny), 0.0)


def dormant_ratios(activations: list, tau: float):
    """Fraction of tau-dormant neurons (score <= tau) over all given layers, and per layer."""
    dormant, total, per_layer = 0, 0, []
    for activation in activations:
        is_dormant = dormant_scores(activation) <= tau
        dormant += int(is_dormant.sum())
        total += is_dormant.numel()
        per_layer.append(is_dormant.float().mean().item())
    return dormant / total, per_layer


# ---------------------------------------------------------------------------------------------
# Plasticity beyond the dormant ratio: feature rank and norm, weight and gradient norms, distance from theta_0
# ---------------------------------------------------------------------------------------------
SRANK_DELTA = 0.01  # srank keeps the top singular values that sum to 1 - delta of all (Kumar et al. 2021)


def feature_ranks(features: torch.Tensor) -> tuple:
    """srank (Kumar et al. 2021): the smallest k whose top-k singular values (unsquared) sum to at least
    1 - delta of their total; effective rank (Roy & Vetterli 2007): exp(-sum_i p_i log p_i), p = sigma / sum
    sigma. `features` is [B, H] or [N, B, H] (one value per member); both are at most min(B, H), and 0 for a
    layer of zeros. In float64, so that equal singular values stay equal."""
    sigma = torch.linalg.svdvals(features.double())
    total = sigma.sum(-1, keepdim=True)
    share = sigma / total.clamp_min(torch.finfo(torch.float64).tiny)
    srank = ((share.cumsum(-1) < 1 - SRANK_DELTA).sum(-1) + 1).double()
    effective = torch.exp(-(share * share.clamp_min(torch.finfo(torch.float64).tiny).log()).sum(-1))
    silent = total.squeeze(-1) == 0
    return torch.where(silent, 0.0, srank), torch.where(silent, 0.0, effective)


def parameter_measures(params: list, initial: list, members: bool) -> dict:
    """One network's ||theta||, the gradient norm of its last update and their ratio, and ||theta - theta_0||,
    total and relative to ||theta_0||; with `members`, per ensemble member (the stacked [N, ...] parameters)
    and averaged over the ensemble."""
    def norm(tensors):  # the L2 norm over all tensors, per member: [N], or [1]
        rows = [t.double().flatten(1) if members else t.double().reshape(1, -1) for t in tensors]
        return sum(row.pow(2).sum(1) for row in rows).sqrt()

    weight, distance = norm(params), norm([p - p0 for p, p0 in zip(params, initial)])
    out = {"weight_norm": weight.mean(), "distance_to_init": distance.mean(),
           "relative_distance_to_init": (distance / norm(initial)).mean()}
    grads = [p.grad for p in params if p.grad is not None]
    if len(grads) == len(params):  # none before the first update
        grad = norm(grads)
        out.update(grad_norm=grad.mean(), grad_to_weight_norm=(grad / weight).mean())
    return out


# ---------------------------------------------------------------------------------------------
# The pieces of Algorithm 2
# ---------------------------------------------------------------------------------------------
def sample_target_indices(num_critics: int, num_min_critics: int, device) -> torch.Tensor:
    """Line 8: a set M of M distinct indices from {1, ..., N} (the order of N uniform draws: a
    uniformly random subset, and unlike randperm it can run inside a CUDA graph)."""
    return torch.rand(num_critics, device=device).argsort()[:num_min_critics]


@torch.no_grad()
def shrink_perturb_(params: list, initial_params: list, alpha: float) -> None:
    """Eq. (6)-(7): theta <- alpha * theta + (1 - alpha) * theta_0, in place on every tensor.
    (lerp is exact at its ends: alpha = 1 keeps theta, alpha = 0 restores theta_0 bit for bit.)"""
    torch._foreach_lerp_(params, initial_params, 1.0 - alpha)


@torch.no_grad()
def zero_optimizer_state_(optimizer: torch.optim.Optimizer) -> None:
    """Adam's moments and step counts back to zero, the state of a fresh Adam."""
    for state in optimizer.state.values():
        for value in state.values():
            if torch.is_tensor(value):
                value.zero_()


class VisualScaleAC:
    """DrQ-v2's encoder, actor, critic (N heads) and target critic, plus the stored initial
    parameters that Shrink & Perturb returns towards."""

    def __init__(self, obs_shape, act_dim: int, args: Args, device):
        args = resolve(args)  # the method's settings, should the caller not have resolved them
        self.args, self.device = args, device
        self.encoder = Encoder(obs_shape[0], obs_shape[1]).to(device)
        self.actor = Actor(self.encoder.repr_dim, act_dim, args.feature_dim, args.hidden_dim).to(device)
        # Line 1: critics phi_i and targets phi_bar_i <- phi_i (no target encoder, as DrQ-v2)
        self.critic = Critic(self.encoder.repr_dim, act_dim, args.feature_dim, args.hidden_dim,
                             args.num_critics).to(device)
        self.critic_target = Critic(self.encoder.repr_dim, act_dim, args.feature_dim, args.hidden_dim,
                                    args.num_critics).to(device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        # fused runs one kernel per step and --cudagraphs needs capturable; the same Adam either way
        adam = dict(lr=args.lr, fused=True, capturable=args.cudagraphs)
        self.encoder_optimizer = torch.optim.Adam(self.encoder.parameters(), **adam)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), **adam)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), **adam)
        self.initial_params = {name: [p.detach().clone() for p in module.parameters()]
                               for name, module in self.networks().items()}
        # the step whose exploration std the updates use, as a device tensor (graph safe)
        self.std = torch.ones((), device=device)
        self.fau_sum = torch.zeros((), device=device)  # Adaptive RR: critic FAU summed over updates
        self.fau_count = 0

    def networks(self) -> dict:
        return {"encoder": self.encoder, "critic": self.critic, "actor": self.actor}

    def optimizers(self) -> dict:  # by the network each one trains
        return {"encoder": self.encoder_optimizer, "critic": self.critic_optimizer, "actor": self.actor_optimizer}

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Line 3: a = mu(s) + Gaussian noise of the scheduled std (unclipped, as DrQ-v2 acts); mu(s)
        itself when `deterministic` (evaluation)."""
        mu = self.actor(self.encoder(torch.as_tensor(obs, device=self.device).unsqueeze(0).float()))
        return (mu if deterministic else sample_action(mu, self.std, None))[0].cpu().numpy()

    def critic_target_value(self, next_h, data, members, noise=None) -> torch.Tensor:
        """Eq. (13), Line 9: y = R_n + gamma^k (min_{i in M} Qbar_i(s', mu(s') + clipped noise)),
        with DrQ-v2's n-step return R_n and discount (0 after a termination)."""
        with torch.no_grad():
            next_action = sample_action(self.actor(next_h), self.std, self.args.std_clip, noise)
            next_q = self.critic_target(next_h, next_action, members).min(dim=0).values
            return data["rewards"] + data["discounts"] * next_q

    def update_critic(self, h, next_h, data, members=None, noise=None) -> dict:
        """Lines 8-11: every head regresses onto the same y (Eq. (14)); encoder trained by this loss."""
        if members is None:
            members = sample_target_indices(self.args.num_critics, self.args.num_min_critics, self.device)  # Line 8
        target = self.critic_target_value(next_h, data, members, noise)  # Line 9
        activations = self.critic.hidden_activations(h, data["actions"])
        q_values = self.critic.fc3(activations[-1]).squeeze(-1)  # [N, B]
        qf_loss = (q_values - target).pow(2).mean(dim=1).sum()
        self.encoder_optimizer.zero_grad(set_to_none=True)
        self.critic_optimizer.zero_grad(set_to_none=True)
        qf_loss.backward()
        self.critic_optimizer.step()  # Lines 10-11
        self.encoder_optimizer.step()
        if self.args.adaptive_rr:  # Adaptive RR's FAU: share of positive units in the Q heads' hidden layers
            active = sum((a.detach() > 0).sum() for a in activations[1:])
            self.fau_sum += active / sum(a.numel() for a in activations[1:])
        q_values = q_values.detach()
        spread = q_values.std(dim=0).mean() if self.args.num_critics > 1 else torch.zeros((), device=self.device)
        return {"losses/qf_loss": qf_loss.detach() / self.args.num_critics,  # the heads' mean MSE
                "losses/q_values": q_values.mean(), "losses/q_ensemble_std": spread}

    @torch.no_grad()
    def update_target(self) -> None:
        """Line 12: phi_bar <- (1 - tau) phi_bar + tau phi, one fused op."""
        torch._foreach_lerp_(list(self.critic_target.parameters()), list(self.critic.parameters()), self.args.tau)

    def update_actor(self, h, noise=None) -> dict:
        """Line 15, Eq. (15): ascend mean_i Q_phi_i(s, mu_theta(s)); the actor sees detached features."""
        self.critic.requires_grad_(False)  # no critic weight gradients in the actor's backward pass
        action = sample_action(self.actor(h.detach()), self.std, self.args.std_clip, noise)
        q_values = self.critic(h.detach(), action)  # [N, B]
        q = q_values.mean(dim=0) if self.args.actor_q == "mean" else q_values.min(dim=0).values  # DrQ-v2: min
        actor_loss = -q.mean()
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()
        self.critic.requires_grad_(True)
        return {"losses/actor_loss": actor_loss.detach()}

    def update(self, rb: "FrameReplayBuffer", with_actor: bool) -> dict:
        """One gradient update: Lines 6-12, and Line 15 when `with_actor` (Line 14 decides).
        Returns its losses under their TensorBoard tags."""
        data = rb.sample(self.args.batch_size)  # Line 6: stacks and n-step returns rebuilt here
        obs, next_obs = data["obs"].float(), data["next_obs"].float()
        if self.args.augmentation:  # Line 7: independent random shifts of obs and next obs
            obs, next_obs = random_shift(obs), random_shift(next_obs)
        h = self.encoder(obs)
        with torch.no_grad():
            next_h = self.encoder(next_obs)
        stats = self.update_critic(h, next_h, data)  # Lines 8-11
        self.update_target()  # Line 12
        if with_actor:
            stats.update(self.update_actor(h))  # Line 15, Eq. (15)
        return stats

    def shrink_perturb(self) -> None:
        """Line 19: Eq. (6)-(7) on the chosen networks (Appendix A: the encoder as the critic)."""
        keep = self.args.shrink_perturb_alpha  # the paper's alpha
        for name in self.args.shrink_perturb_networks.split("+"):
            shrink_perturb_(list(self.networks()[name].parameters()), self.initial_params[name], keep)
            if name == "critic" and self.args.shrink_perturb_targets == "shrink":
                shrink_perturb_(list(self.critic_target.parameters()), self.initial_params["critic"], keep)
            if self.args.shrink_perturb_optimizer == "reset":
                zero_optimizer_state_(self.optimizers()[name])

    @torch.no_grad()
    def dormant(self, data: dict, tau: float) -> dict:
        """Dormant fractions of encoder (a channel is a neuron), critic (heads pooled) and actor."""
        obs = data["obs"].float()
        encoder_acts = self.encoder.hidden_activations(obs)
        h = encoder_acts[-1].flatten(1)
        out = {}
        critic_acts, actor_acts = self.critic.hidden_activations(h, data["actions"]), self.actor.hidden_activations(h)
        for name, activations in [("encoder", encoder_acts), ("critic", critic_acts), ("actor", actor_acts)]:
            # the trunks' LayerNorm-Tanh output is one [B, F] layer; the heads' are [N, B, H]
            total, per_layer = dormant_ratios(activations, tau)
            out[f"dormant/{name}"] = total
            out.update({f"dormant/{name}_layer{i + 1}": v for i, v in enumerate(per_layer)})
        return out

    @torch.no_grad()
    def plasticity(self, data: dict) -> dict:
        """On the dormant ratio's samples: the penultimate features' srank, effective rank and batch-mean L2
        norm (the critic's per head, averaged; a 1024-wide head seen on --dormant-batch-size 256 samples has
        rank at most 256: the sample's bound, not the layer's), and each network's weight norm, its last
        update's gradient norm, their ratio and its distance from the run's original theta_0 (the critic's
        shared trunk and heads as one network)."""
        h, out = self.encoder(data["obs"].float()), {}
        for name, features in [("critic", self.critic.hidden_activations(h, data["actions"])[-1]),
                               ("actor", self.actor.hidden_activations(h)[-1])]:
            srank, effective = feature_ranks(features)
            out.update({f"plasticity/{name}_srank": srank.mean(), f"plasticity/{name}_effective_rank": effective.mean(),
                        f"plasticity/{name}_feature_norm": features.norm(dim=-1).mean()})
        for name, network in self.networks().items():
            measures = parameter_measures(list(network.parameters()), self.initial_params[name], members=False)
            out.update({f"plasticity/{name}_{key}": value for key, value in measures.items()})
        return out

    def measures(self, data: dict, tau: float) -> dict:
        """Every measurement logged at --dormant-interval and around an event: dormant/* and plasticity/*."""
        return {**self.dormant(data, tau), **self.plasticity(data)}

    def state_dict(self) -> dict:
        """All a resume needs of the agent: networks, optimizers, theta_0 and Adaptive RR's FAU sums."""
        return {**{name: m.state_dict() for name, m in self.networks().items()},
                "critic_target": self.critic_target.state_dict(),
                **{f"{name}_optimizer": opt.state_dict() for name, opt in self.optimizers().items()},
                "initial_params": self.initial_params, "fau_sum": self.fau_sum.clone(), "fau_count": self.fau_count}

    @torch.no_grad()
    def load_state_dict(self, state: dict) -> None:
        for name, module in self.networks().items():
            module.load_state_dict(state[name])
        self.critic_target.load_state_dict(state["critic_target"])
        for name, optimizer in self.optimizers().items():
            optimizer.load_state_dict(state[f"{name}_optimizer"])
        for name, tensors in self.initial_params.items():
            torch._foreach_copy_(tensors, state["initial_params"][name])
        self.fau_sum.copy_(state["fau_sum"])
        self.fau_count = state["fau_count"]


# ---------------------------------------------------------------------------------------------
# The replay ratio of each step: fractional ratios and Adaptive RR
# ---------------------------------------------------------------------------------------------
class UpdateSchedule:
    """How many updates each agent step makes. A fractional replay ratio accumulates: 0.5 gives
    one update every second step. Adaptive RR (Ma et al. 2024) switches once from the low to
    the high ratio: every `check_episodes` episodes it compares the critic's mean FAU over the
    episode that ends at the check with the previous check's value (at the first check: the FAU
    of the first update) and switches when they differ by at most `fau_gap`."""

    def __init__(self, args: Args):
        self.args = args = resolve(args)  # the method's settings, should the caller not have resolved them
        self.replay_ratio = args.adaptive_rr_low if args.adaptive_rr else args.replay_ratio
        self.credit = 0.0
        self.last_fau: Optional[float] = None
        self.switched_at: Optional[int] = None

    def updates_this_step(self) -> int:
        self.credit += self.replay_ratio
        n = int(self.credit + 1e-9)  # 1e-9: 0.1 + 0.2 + ... sums must not lose an update to rounding
        self.credit -= n
        return n

    def count_updates(self, agent: VisualScaleAC, n_updates: int) -> None:
        """After a step's updates: their number for the FAU mean; the first update's FAU is what the
        first check compares with."""
        if self.args.adaptive_rr:
            agent.fau_count += n_updates
            if self.last_fau is None and agent.fau_count > 0:
                self.last_fau = agent.fau_sum.item() / agent.fau_count

    def on_episode_end(self, episode: int, agent: VisualScaleAC, global_step: int) -> bool:
        """Adaptive RR's check at an episode end; True when it switches the ratio now."""
        if not self.args.adaptive_rr or self.switched_at is not None:
            return False
        check = self.args.adaptive_rr_check_episodes
        if episode % check == 0 and agent.fau_count > 0 and self.last_fau is not None:
            fau = agent.fau_sum.item() / agent.fau_count  # mean over the episode before the check
            if abs(fau - self.last_fau) <= self.args.adaptive_rr_fau_gap:
                self.replay_ratio, self.switched_at = self.args.adaptive_rr_high, global_step
            self.last_fau = fau
        if episode % check == 0 or (episode + 1) % check == 0:  # the next window starts now
            agent.fau_sum.zero_()
            agent.fau_count = 0
        return self.switched_at == global_step

    def state_dict(self) -> dict:
        return {k: v for k, v in vars(self).items() if k != "args"}

    def load_state_dict(self, state: dict) -> None:
        vars(self).update(state)


# ---------------------------------------------------------------------------------------------
# The observation: DrQ-v2's stack of the last k frames
# ---------------------------------------------------------------------------------------------
class FrameStack:
    """The last `k` frames as one [3k, 84, 84] observation; at an episode's start the first frame
    fills the stack (DrQ-v2's frame stacking)."""

    def __init__(self, k: int):
        self.frames = deque(maxlen=k)

    def reset(self, frame: np.ndarray) -> np.ndarray:
        self.frames.extend([frame] * (self.frames.maxlen - 1))
        return self.step(frame)

    def step(self, frame: np.ndarray) -> np.ndarray:
        self.frames.append(frame)
        return np.concatenate(list(self.frames), axis=0)


# ---------------------------------------------------------------------------------------------
# Training: Algorithm 2
# ---------------------------------------------------------------------------------------------
@dataclass
class Progress:
    """The loop's counters: what a checkpoint keeps beside the agent, the buffer, the schedule and the generators."""
    global_step: int = 0
    critic_updates: int = 0
    actor_updates: int = 0
    episode: int = 0
    shrink_perturb_steps: list = field(default_factory=list)
    last_eval: float = math.nan


def train(args: Args, run_dir: Optional[str] = None) -> int:
    """Runs (or resumes) one run of Algorithm 2. Returns 0 at its end, or the signal that stopped it
    (SIGTERM, SIGINT, SIGUSR2) once this step's checkpoint is written."""
    with Run(args, run_dir) as run:  # appendix: input checks, resume, run directory, seeds, environments, logs
        env, eval_env = run.envs
        args = resolve(args)  # the settings of the method and the task (above)
        device = training_device(args)
        act_dim, obs_shape = env.action_space.shape[0], (3 * args.frame_stack, FRAME_SIZE, FRAME_SIZE)
        agent = VisualScaleAC(obs_shape, act_dim, args, device)  # Line 1
        rb = FrameReplayBuffer(min(args.buffer_size, 2 * args.total_timesteps + 2), (3, FRAME_SIZE, FRAME_SIZE),
                               act_dim, args.frame_stack, args.n_step, args.gamma, device)  # T steps: T + 1 frames
        schedule = UpdateSchedule(args)
        # the measurements draw their samples from their own generator, so measuring never changes the run
        measure_rng = torch.Generator().manual_seed(args.seed + MEASURE_SEED_OFFSET)
        progress = run.restore(Progress(), agent=agent, buffer=rb, schedule=schedule, measure_rng=measure_rng)
        update = make_update_step(agent, rb, args)  # agent.update, compiled or graphed with --compile / --cudagraphs

        needs_reset, stack, stats = True, FrameStack(args.frame_stack), {}
        for global_step in range(progress.global_step + 1, args.total_timesteps + 1):  # Line 2: t (agent steps)
            progress.global_step = global_step
            if needs_reset:  # the env resets at the start of a step, so a checkpoint never holds a half-done one
                frame, _ = env.reset(seed=args.seed if global_step == 1 else None)
                obs = stack.reset(frame)
                rb.add_first(frame)
                episodic_return, episodic_length, needs_reset = 0.0, 0, False
            agent.std.fill_(std_schedule(global_step, args.std_schedule_steps))
            # Line 3: a_t = mu(s_t) + noise of the scheduled std (uniform random during the seed frames)
            action = env.action_space.sample() if global_step <= args.learning_starts else agent.act(obs)
            frame, reward, terminated, truncated, _ = env.step(action)
            episodic_return, episodic_length = episodic_return + reward, episodic_length + 1
            rb.add(action, reward, terminated, truncated, frame)  # Line 4: the new frame, stored once
            obs, needs_reset = stack.step(frame), terminated or truncated
            if needs_reset:
                progress.episode += 1
                run.log({"charts/episodic_return": episodic_return, "charts/episodic_length": episodic_length},
                        global_step)
                run.log({"charts/episodic_return_by_frame": episodic_return}, global_step * args.action_repeat)
                if schedule.on_episode_end(progress.episode, agent, global_step):  # Adaptive RR switched now
                    run.log({"charts/adaptive_rr_switch_step": global_step,
                             "charts/adaptive_rr_switch_frame": global_step * args.action_repeat}, global_step)

            if global_step > args.learning_starts:
                n_updates = schedule.updates_this_step()  # N_RR this step: a fraction accumulates over steps
                for n_rr in range(1, n_updates + 1):  # Line 5
                    with_actor = n_rr % args.policy_update_interval == 0 or n_rr == n_updates  # Line 14
                    stats = update(with_actor)  # Lines 6-12, and Line 15 with the actor
                    progress.actor_updates += int(with_actor)
                progress.critic_updates += n_updates
                schedule.count_updates(agent, n_updates)
                run.after_updates(stats, {"charts/replay_ratio": schedule.replay_ratio,
                                          "charts/exploration_std": agent.std})  # appendix: the non-finite guard, logs

            # the measurements see the agent as trained up to step t, before an S&P that falls on it
            if args.dormant_interval and global_step % args.dormant_interval == 0 and rb.has_samples():
                data = rb.sample(args.dormant_batch_size, measure_rng)
                run.log(agent.measures(data, args.dormant_tau), global_step)
            if args.eval_interval and global_step % args.eval_interval == 0:
                frames = [] if args.capture_video else None  # the first episode's, for --capture-video
                returns = evaluate(agent, eval_env, args, args.seed + EVAL_SEED_OFFSET + global_step, frames)
                progress.last_eval = float(np.mean(returns))
                run.log({"eval/episodic_return": progress.last_eval,
                         "eval/episodic_return_std": float(np.std(returns))}, global_step, video=frames)
                run.log({"eval/episodic_return_by_frame": progress.last_eval}, global_step * args.action_repeat)

            if args.shrink_perturb and global_step % args.shrink_perturb_interval == 0:  # Line 18: t mod T_R = 0
                # the dormant ratio just before and after, on the same samples: the drop S&P causes
                data = rb.sample(args.dormant_batch_size, measure_rng) if args.dormant_interval and rb.has_samples() \
                    else None
                before = agent.measures(data, args.dormant_tau) if data else {}
                agent.shrink_perturb()  # Line 19: Eq. (6)-(7)
                after = agent.measures(data, args.dormant_tau) if data else {}
                progress.shrink_perturb_steps.append(global_step)
                run.log({**{f"{k}_before_shrink_perturb": v for k, v in before.items()},
                         **{f"{k}_after_shrink_perturb": v for k, v in after.items()},
                         "charts/shrink_perturb_events": len(progress.shrink_perturb_steps)}, global_step)

            if stopped_by := run.end_step(episode_done=needs_reset):  # appendix: the bar; a checkpoint when due
                return stopped_by  # a stop signal came: this step is done and kept
    return 0  # leaving the `with` block wrote the final checkpoint (and --save-model's file)


def evaluate(agent: VisualScaleAC, env: "PixelDMCEnv", args: Args, seed: int, frames: Optional[list] = None) -> list:
    """Returns of `eval_episodes` episodes with the noiseless action mu(s) (the first one's frames into `frames`)."""
    returns = []
    for episode in range(args.eval_episodes):
        stack = FrameStack(args.frame_stack)
        frame, _ = env.reset(seed=seed + episode)
        obs, done, episodic_return = stack.reset(frame), False, 0.0
        while not done:
            frame, reward, terminated, truncated, _ = env.step(agent.act(obs, deterministic=True))
            if frames is not None and episode == 0:
                frames.append(frame.transpose(1, 2, 0))
            obs, episodic_return, done = stack.step(frame), episodic_return + reward, terminated or truncated
        returns.append(episodic_return)
    return returns


# =============================================================================================
# Appendix: what the paper does not describe. Environment wrappers, input checks, checkpoint and
# resume, logging, speed (compile, CUDA graphs, CPU allocator), non-finite guards, model files.
# The definitions the scripts share are the same text in each (tests/test_shared_blocks.py).
# =============================================================================================
SCRIPT = "scaleac_pixel"  # checkpoints, model files and config.json name the script that wrote them
RENDER_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri (EGL, the default) or libosmesa6 with MUJOCO_GL=osmesa"


# -- Environment: DMC as 84x84 RGB frames with action repeat (the caller stacks them) ---------
class PixelDMCEnv(gym.Env):
    """A DeepMind Control task seen through its camera. Each step repeats the action
    `action_repeat` times (rewards summed, stopping at the episode's end) and returns one uint8
    frame [3, 84, 84]. Actions in [-1, 1], rescaled to the task's bounds. A time-limit end
    (discount 1) is a truncation; an end with discount 0 is a termination."""


    def __init__(self, domain: str, task: str, seed: int, action_repeat: int, camera_id: int,
                 max_episode_steps: Optional[int] = None, size: int = FRAME_SIZE):
        from dm_control import suite  # dmc_task imported it, or refused a broken OpenGL
        task_kwargs = {"random": seed}
        self._env = suite.load(domain, task, task_kwargs=task_kwargs)
        if max_episode_steps is not None:  # the limit counts agent steps: action_repeat control steps each
            self._env = suite.load(domain, task, task_kwargs={
                **task_kwargs, "time_limit": max_episode_steps * action_repeat * self._env.control_timestep()})
        self.action_repeat, self.camera_id, self.size = action_repeat, camera_id, size
        self.render_mode = "rgb_array"  # one frame per agent step: a video plays at the task's own speed
        self.metadata = {"render_modes": ["rgb_array"],
                         "render_fps": 1 / (action_repeat * self._env.control_timestep())}
        self.observation_space = gym.spaces.Box(0, 255, (3, size, size), np.uint8)
        act = self._env.action_spec()
        self._act_low, self._act_high = act.minimum.astype(np.float64), act.maximum.astype(np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, act.shape, np.float32)

    def render(self) -> np.ndarray:
        return self._env.physics.render(height=self.size, width=self.size, camera_id=self.camera_id)

    def _frame(self) -> np.ndarray:
        return np.ascontiguousarray(self.render().transpose(2, 0, 1))  # HWC -> CHW

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.task.random.seed(seed)
        self._env.reset()
        return self._frame(), {}

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        action = self._act_low + (action + 1.0) * 0.5 * (self._act_high - self._act_low)
        reward, terminated, truncated = 0.0, False, False
        for _ in range(self.action_repeat):
            time_step = self._env.step(action)
            reward += float(time_step.reward or 0.0)
            if time_step.last():
                terminated = time_step.discount == 0.0
                truncated = not terminated
                break
        return self._frame(), reward, terminated, truncated, {}


def make_env(args: Args, seed: int) -> PixelDMCEnv:
    """The env, with one test render: no working OpenGL is one clear error, not MuJoCo's crash."""
    domain, task = dmc_task(args.env_id)
    camera_id = 2 if domain == "quadruped" else 0  # DrQ-v2's camera: quadruped's is camera 2
    try:
        env = PixelDMCEnv(domain, task, seed, args.action_repeat, camera_id, args.max_episode_steps)
        env.reset(seed=seed)
    except Exception as error:  # ImportError / RuntimeError / GL errors, depending on the backend
        raise RenderingError(error) from None
    env.action_space.seed(seed)
    return env


def configure_rendering(capture_video: bool) -> None:
    """Frames are always rendered here: EGL unless MUJOCO_GL is set (before dm_control's import)."""
    os.environ.setdefault("MUJOCO_GL", "egl")


# -- Input checks: one line naming the flag, before any rendering starts -----------------------
class RenderingError(RuntimeError):
    def __init__(self, error: Exception):  # no working OpenGL: one line naming the backend and the packages
        first_line = (str(error).strip().splitlines() or [""])[0]
        super().__init__(f"headless rendering failed with MUJOCO_GL={os.environ.get('MUJOCO_GL')} "
                         f"({type(error).__name__}: {first_line}); install {RENDER_PACKAGES}")


def dmc_task(env_id: str) -> Optional[tuple]:
    """(domain, task) when env_id names a DeepMind Control Suite task, else None."""
    if "-" not in env_id:
        return None
    domain, task = env_id.split("-", 1)
    return (domain, task) if (domain, task) in dmc_tasks() else None


def dmc_tasks() -> tuple:
    """Every DeepMind Control Suite task, as (domain, task)."""
    try:  # dm_control loads the OpenGL backend on import, so a broken one fails here
        from dm_control import suite
    except (ImportError, RuntimeError, AttributeError, OSError) as error:
        raise RenderingError(error) from None
    return suite.ALL_TASKS


# names other codebases use for what this script names otherwise: refused with the flag to use
OTHER_SPELLINGS = {"--alpha": "DrQ-v2 has no temperature; the paper's alpha, Shrink & Perturb's share kept, is "
                              "--shrink-perturb-alpha",
                   "--rho": "the target step keeps DrQ-v2's name, --tau: target <- (1 - tau) * target + tau * "
                            "online (the paper's rho 0.99 is --tau 0.01)"}


# every method of the paper by the script that runs it (the three METHODS tables): another script's is refused naming it
SCRIPT_OF_METHOD = {**dict.fromkeys(("sac", "sac-critic-rr", "sr-sac"), "sac_rr.py"),
                    **dict.fromkeys(("scaleac", "redq", "scaleac-no-sp", "scaleac-no-ras"), "scaleac_state.py"),
                    **dict.fromkeys(("visual-scaleac", "drqv2", "adaptive-rr"), "scaleac_pixel.py")}


def parse_args(argv: list) -> Args:
    """tyro reads the flags (its message names one it cannot read; ours, another codebase's spelling). The
    defaults are the --method's on the --env-id's task (method_settings), with --resume the checkpoint's, so
    that --help shows them and a flag typed now overrides one (on resume check_resume_flags judges it)."""
    for at, typed in enumerate(argv):
        name, _, value = typed.partition("=")
        if name in OTHER_SPELLINGS:
            raise FlagError(f"{name}: not a flag here; {OTHER_SPELLINGS[name]}")
        value = value or (argv[at + 1] if at + 1 < len(argv) else "")
        if name == "--method" and SCRIPT_OF_METHOD.get(value, f"{SCRIPT}.py") != f"{SCRIPT}.py":
            mine = [method for method, script in SCRIPT_OF_METHOD.items() if script == f"{SCRIPT}.py"]
            raise FlagError(f"--method {value}: a method of {SCRIPT_OF_METHOD[value]} (python "
                            f"{SCRIPT_OF_METHOD[value]} --method {value}); {SCRIPT}.py runs {', '.join(mine)}")
    typed = read_flags([a for a in argv if a not in ("-h", "--help")], method_defaults(Args()))  # --help: below
    if typed.resume:
        defaults = method_defaults(Args(**checkpoint_flags(load_checkpoint(typed.resume, SCRIPT, "cpu"))))
    else:
        defaults = method_defaults(Args(method=typed.method, env_id=typed.env_id))
    return read_flags(argv, defaults)


def method_defaults(args: Args) -> Args:
    """The --method's settings on its task (method_settings) for each field left None: the command line's defaults."""
    settings = method_settings(args.method, args.env_id)
    return replace(args, **{name: value for name, value in settings.items() if getattr(args, name) is None})


RUN_SETTINGS_FROM = "eval_interval"  # Args' fields from this one on are the run's (--help's second group)
HELP_GROUPS = {"algorithm": "the paper's settings (Appendix C; None: resolved for the --method and --env-id)",
               "run": "the run's settings: evaluation, logs, checkpoints, speed"}


def read_flags(argv: list, defaults: Args) -> Args:
    """tyro reads Args with `defaults` as theirs, the fields in HELP_GROUPS' two groups (their flags keep
    their names), a default that is not None typed without None (so a bool keeps its --no- form)."""
    hints, docs, groups = get_type_hints(Args), field_docs(Args), {group: [] for group in HELP_GROUPS}
    group = "algorithm"
    for name in (f.name for f in fields(Args)):
        group = "run" if name == RUN_SETTINGS_FROM else group
        kind, value = hints[name], getattr(defaults, name)
        if value is not None and type(None) in get_args(kind):
            kind = Union[tuple(k for k in get_args(kind) if k is not type(None))]
        groups[group].append((name, Annotated[kind, tyro.conf.arg(help=docs.get(name))], field(default=value)))
    parts = {group: make_dataclass(group, members) for group, members in groups.items()}
    cli = make_dataclass("Args", [(group, Annotated[part, tyro.conf.arg(help=HELP_GROUPS[group])],
                                   field(default_factory=part)) for group, part in parts.items()])
    parsed = tyro.cli(cli, args=argv, prog=f"{SCRIPT}.py", description=Args.__doc__,
                      config=(tyro.conf.OmitArgPrefixes,))
    return Args(**{name: value for part in vars(parsed).values() for name, value in vars(part).items()})


def field_docs(cls) -> dict:
    """{field: the docstring below it} of a dataclass in this file (what tyro shows for a field)."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    return {node.target.id: doc.value.value for node, doc in zip(body, body[1:]) if isinstance(node, ast.AnnAssign)
            and isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant)}


def checkpoint_flags(checkpoint: dict) -> dict:
    """The flags a checkpoint's run was given, as this version's Args takes them; where one left unset (None or
    auto) would now resolve to another value than the run's (its `settings`: a default changed since), the
    run's value, so that a resume goes on as the run ran. A checkpoint from before the settings were kept
    (2026-12-25) resolves them anew; one from before --method was a setting of its own ran the default method,
    all of its settings given."""
    stored = {name: value for name, value in checkpoint["args"].items() if name in {f.name for f in fields(Args)}}
    stored["method"] = stored.get("method") or Args().method
    today, settings = vars(resolve(Args(**stored))), checkpoint.get("settings", {})
    return {**stored, **{name: settings[name] for name, value in stored.items() if value in (None, "auto")
                         and name in settings and today[name] not in (None, "auto", settings[name])}}


FLAG_RULES = [  # what each numeric flag must be
    ("an integer >= 1", lambda v: v >= 1, ["frame_stack", "action_repeat", "shrink_perturb_interval",
                                           "policy_update_interval", "n_step", "adaptive_rr_check_episodes",
                                           "total_timesteps", "batch_size", "feature_dim", "hidden_dim",
                                           "eval_episodes", "log_interval", "max_episode_steps"]),
    ("an integer >= 0", lambda v: v >= 0, ["learning_starts", "eval_interval", "dormant_interval",
                                           "checkpoint_interval", "num_threads"]),
    ("an integer >= 2", lambda v: v >= 2, ["buffer_size"]),
    ("> 0", lambda v: v > 0, ["replay_ratio", "adaptive_rr_low", "adaptive_rr_high", "lr"]),
    ("in [0, 1]", lambda v: 0 <= v <= 1, ["gamma", "tau", "shrink_perturb_alpha"]),
    ("in [0, 1)", lambda v: 0 <= v < 1, ["dormant_tau"]),
    ("an integer >= 256", lambda v: v >= 256, ["dormant_batch_size"]),
]


def check_flag_rules(args, rules: list) -> None:
    """Each rule: what its flags must be, the test, the flags; the choice flags too (tyro checks them on
    the command line, not in `Args(...)` from Python). None passes only where the field is Optional (a
    default resolved later), so `Args(replay_ratio=None)` is refused here, not deep in the run."""
    hints = get_type_hints(type(args))
    literals = {name: kind for name, hint in hints.items() for kind in (hint, *get_args(hint))
                if get_origin(kind) is Literal}  # Optional[Literal[...]] too
    choices = [(f"one of {', '.join(get_args(kind))}", lambda v, c=get_args(kind): v in c, [name])
               for name, kind in literals.items()]
    given = [(f"a value of type {getattr(kind, '__name__', kind)}", lambda v: True, [name])
             for name, kind in hints.items()]
    for allowed, ok, names in choices + rules + given:
        for name in names:
            value, optional = getattr(args, name), type(None) in get_args(hints[name])
            require(ok(value) if value is not None else optional, f"--{name.replace('_', '-')}", allowed, value)


def wandb_installed() -> bool:
    """wandb importable, and not a ./wandb/ folder of W&B's run files, which Python finds as a namespace package."""
    spec = importlib.util.find_spec("wandb")
    return spec is not None and not (spec.origin is None and spec.submodule_search_locations)


def extra_wandb_tags(typed: Optional[str]) -> list:
    """--wandb-tags and W&B's own WANDB_TAGS (which wandb.init(tags=...) would override), each a,b: [a, b]."""
    tags = [tag.strip() for given in (typed, os.environ.get("WANDB_TAGS")) if given for tag in given.split(",")]
    return list(dict.fromkeys(tag for tag in tags if tag))


class FlagError(ValueError):
    """A bad flag value: the message names the flag and what it takes."""


def require(ok: bool, flag: str, allowed: str, value, known: Iterable = ()) -> None:
    """A FlagError naming the flag and what it takes, and the closest of the `known` values to the one given."""
    if not ok:
        close = difflib.get_close_matches(str(value), list(known), n=1)
        raise FlagError(f"{flag} must be {allowed} (got {value!r})" + (f"; did you mean {close[0]}?" if close else ""))


def validate_args(args: Args) -> Args:
    """A FlagError naming the flag for any bad input; returns the Args with the task defaults resolved."""
    check_flag_rules(args, FLAG_RULES)
    name = args.run_name
    require(name is None or (name not in ("", ".", "..") and "/" not in name and os.sep not in name), "--run-name",
            "a directory name without '/'", name)
    require(not args.cudagraphs or (args.cuda and torch.cuda.is_available()), "--cudagraphs",
            "used with a CUDA device (--cuda and torch.cuda.is_available())", args.cudagraphs)
    require(not args.track or wandb_installed(), "--track", "used with wandb installed (in this checkout: "
            "pip install -e '.[track]'; else pip install wandb)", args.track)
    require(dmc_task(args.env_id) is not None, "--env-id", "a DeepMind Control task as domain-task, such as "
            "hopper-hop, walker-stand, reacher-hard, cheetah-run, quadruped-walk (pixels need DMC)", args.env_id,
            known=map("-".join, dmc_tasks()))
    networks = set(args.shrink_perturb_networks.split("+"))
    require(bool(networks) and networks <= {"encoder", "critic", "actor"}, "--shrink-perturb-networks",
            "encoder, critic and/or actor joined by + (e.g. encoder+critic+actor)", args.shrink_perturb_networks)
    resolved = resolve(args)  # what the flags mean together, every setting resolved
    require(1 <= args.num_min_critics <= resolved.num_critics, "--num-min-critics",
            f"an integer in [1, --num-critics = {resolved.num_critics}]", args.num_min_critics)
    require(args.learning_starts < resolved.total_timesteps, "--learning-starts", f"smaller than --total-timesteps "
            f"({resolved.total_timesteps}), or no update is ever made", args.learning_starts)
    capacity = min(resolved.buffer_size, resolved.total_timesteps)
    require(resolved.batch_size <= capacity, "--batch-size",
            f"at most the replay capacity, min(--buffer-size, --total-timesteps) = {capacity}", resolved.batch_size)
    return resolved


# -- The run: all that train() uses of the harness ---------------------------------------------
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGUSR2)  # pre-emption, Ctrl-C, Slurm's time-limit warning
PRINT_INTERVAL_S = 5.0  # without a progress bar: at most one episode line every this many seconds
CHECKPOINT_NAME = "checkpoint.pt"
BEST_MODEL_NAME = "best.model"  # --save-model: the agent of the best evaluation so far
CHECKPOINT_FORMAT = 2  # the state_dict() layout (docs/changelog.md); checkpoints before it have no number


class Run:
    """One training run's harness, all of it that train() uses: `envs` (training, evaluation), `restore`, `log`,
    `after_updates` and `end_step` (train() resolves its settings itself; `args` is the same resolution, for the
    checks and the logs here). Made before
    the agent, it checks the flags (on --resume against the checkpoint's), picks the run directory, seeds,
    makes the environments and opens the logs. In its `with` block SIGTERM, SIGINT and SIGUSR2 ask the
    loop to stop; leaving the block at the run's end writes the final checkpoint."""

    def __init__(self, args: Args, run_dir: Optional[str] = None):
        self.checkpoint = load_checkpoint(args.resume, SCRIPT, "cpu") if args.resume else None
        configure_rendering(args.capture_video)  # before the checks import dm_control
        resolved = validate_args(args)
        if self.checkpoint:  # a shorter run than the checkpoint's would drop transitions (its replay is smaller)
            check_resume_flags(resolved, self.checkpoint, self.checkpoint.get("settings") or old_settings(
                self.checkpoint, vars(resolve(Args(**checkpoint_flags(self.checkpoint))))))
            run_dir = os.path.dirname(self.checkpoint["path"])
            if "buffer" not in self.checkpoint:
                raise CheckpointError(f"--resume {run_dir}: its final checkpoint was written without the replay buffer "
                                      f"(--drop-final-replay), so the run cannot go on; `python {SCRIPT}.py evaluate "
                                      f"{run_dir}` still evaluates it")
            step = self.checkpoint["run"]["global_step"]
            require(resolved.total_timesteps >= step, "--total-timesteps", f"at least the checkpoint's global_step "
                    f"({step})", resolved.total_timesteps)
        self.dir = run_dir or new_run_dir(resolved)
        self.path = os.path.join(self.dir, CHECKPOINT_NAME)
        check_run_dir(self.dir, self.path, resuming=self.checkpoint is not None)
        if args.num_threads:
            torch.set_num_threads(args.num_threads)
        seed_everything(args.seed, args.torch_deterministic)
        self.device = training_device(args)
        # one precision for every layer: torch's defaults are TF32 convolutions but FP32 matmuls
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = args.tf32
        if self.device.type == "cpu":
            keep_freed_cpu_memory()
        self.envs = (make_env(args, args.seed), make_env(args, args.seed + EVAL_SEED_OFFSET))
        self.flags, self.args = args, resolved  # the flags as given (config.json) and the settings train() resolves
        self.last_save = self.checkpoint["run"]["global_step"] if self.checkpoint else None
        self.best_eval = self.checkpoint.get("best_eval", -math.inf) if self.checkpoint else -math.inf  # best.model's
        self.stop, self.sps_origin, self.last_episode_line = 0, None, -math.inf
        # the logs: TensorBoard (W&B with --track), config.json, and a bar on a terminal or else console lines
        from torch.utils.tensorboard import SummaryWriter
        defaults_used = {"difficulty": difficulty(self.args.env_id),
                    **{k: v for k, v in vars(self.args).items() if v != getattr(self.flags, k)}}
        # the W&B run: an id of its own from the run's first start, the checkpoint's on --resume, so another run
        # of the same name (a trial grid in another folder) never appends to it; grouped by method
        self.wandb_id = ((self.checkpoint.get("wandb_id") or os.path.basename(self.dir)) if self.checkpoint
                         else uuid.uuid4().hex[:12])  # a checkpoint from before the ids: its id was the run name
        if self.args.track:
            import wandb
            wandb.init(project=self.args.wandb_project_name, entity=self.args.wandb_entity, sync_tensorboard=True,
                       config={**vars(self.flags), **defaults_used}, name=os.path.basename(self.dir), id=self.wandb_id,
                       resume="allow" if self.checkpoint else "never", group=self.args.exp_name, save_code=True,
                       tags=[self.args.exp_name, self.args.env_id, f"rr{self.args.replay_ratio:g}",
                             *extra_wandb_tags(self.args.wandb_tags)])
            wandb.define_metric("videos/*", step_metric="global_step")  # a video at the env step it shows
        # on resume TensorBoard drops what the killed run logged after the checkpoint's step
        self.writer = SummaryWriter(self.dir, purge_step=None if self.last_save is None else self.last_save + 1)
        ran = {"wandb_id": self.wandb_id,
               "replay_capacity": min(self.args.buffer_size, 2 * self.args.total_timesteps + 2), **machine(self.device)}
        write_config(self.dir, self.flags, defaults_used, self.last_save, ran)
        if self.last_save is None:  # the hyperparameters with the suite defaults actually used
            table = {**vars(self.flags), **{f"resolved_{k}": v for k, v in defaults_used.items()}}
            self.writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" +
                                 "\n".join(f"|{key}|{value}|" for key, value in table.items()))
        self.bar = tqdm(initial=self.last_save or 0, total=self.args.total_timesteps, unit="step", dynamic_ncols=True,
                        file=sys.stdout, disable=None if self.args.progress_bar else True)  # None: on a terminal only
        self.lines, self.started = bool(self.bar.disable), time.time()
        # the frame-axis tags are logged at frame counts, past the run's step, so a resume's purge drops
        # them: the checkpoint keeps those past its step and they are logged again
        self.by_frame = self.checkpoint["by_frame"] if self.checkpoint else []
        for tag, frames, value in self.by_frame:
            self.writer.add_scalar(tag, value, frames)
        resumed = f" (resumed at global_step={self.last_save})" if self.last_save else ""
        self.say(f"run directory: {self.dir}{resumed}", True)

    def __enter__(self) -> "Run":
        self.previous_handlers = {sig: signal.signal(sig, self.note_stop) for sig in STOP_SIGNALS}
        return self

    def note_stop(self, signum: int, frame) -> None:  # the loop finishes its step, checkpoints and stops
        self.stop = signum

    def __exit__(self, error_type, error, traceback) -> None:
        try:
            if error_type is None and not self.stop:  # the end of a run is always kept
                self.save(replay=not self.args.drop_final_replay)
                if self.args.save_model:
                    model_path = os.path.join(self.dir, f"{self.args.exp_name}.model")
                    write_model_file(self.state["agent"], self.args, model_path)
                minutes, seconds = divmod(int(time.time() - self.started), 60)
                size = os.path.getsize(self.path)  # the replay is most of it: --drop-final-replay leaves it out
                kept = "without its replay" if self.args.drop_final_replay else "replay included"
                self.say(f"done: global_step={self.progress.global_step}, last eval/episodic_return="
                         f"{self.progress.last_eval:.1f}, wall time {minutes // 60}:{minutes % 60:02d}:{seconds:02d}, "
                         f"checkpoint {size / 2**20:,.1f} MiB ({kept})", with_bar=True)
            elif self.stop:
                print(f"stopped by signal {self.stop}; resume with --resume {self.dir}", file=sys.stderr)
        finally:
            for sig, handler in self.previous_handlers.items():
                signal.signal(sig, handler)
            self.bar.close()
            self.writer.close()
            for env in self.envs:
                env.close()

    def restore(self, progress, **state):
        """Registers the loop's counters and what a checkpoint holds (state_dict() objects, torch generators;
        `agent` for the non-finite guard); on --resume loads them and every generator. Returns the counters."""
        self.progress, self.state = progress, state
        if not self.checkpoint:
            return progress
        checkpoint, rng, env = self.checkpoint, self.checkpoint["rng"], self.envs[0]
        for name, value in state.items():
            if isinstance(value, torch.Generator):
                value.set_state(rng[name])
            else:
                value.load_state_dict(with_run_optimizer_flags(checkpoint[name], value.state_dict()))
        torch.set_rng_state(rng["torch"])
        if "cuda" in rng and self.device.type == "cuda":  # a CPU checkpoint on CUDA keeps the seeded generator
            torch.cuda.set_rng_state(rng["cuda"], self.device)
        env.unwrapped.np_random.bit_generator.state = rng["env"]
        env.action_space.np_random.bit_generator.state = rng["action_space"]
        if "dmc_task" in rng:
            env.unwrapped._env.task.random.set_state(tuple(rng["dmc_task"]))
        self.progress = type(progress)(**checkpoint["run"])
        return self.progress

    def log(self, values: dict, step: int, video: Optional[list] = None) -> None:
        """Scalars under their tags at `step` (the agent step; a `*_by_frame` tag's: its frame count); console
        lines for episodes (one per PRINT_INTERVAL_S) and evaluations; --capture-video's frames as
        videos/{run_name}/eval_{step}.mp4 (to W&B with --track); with --save-model, best.model at a best evaluation."""
        for tag, value in values.items():
            if tag.endswith("_by_frame"):  # logged at its frame count, past the run's agent step
                self.by_frame.append([tag, step, float(value)])
            self.writer.add_scalar(tag, float(value), step)
        if float(values.get("eval/episodic_return", -math.inf)) > self.best_eval:  # kept with or without the flag
            self.best_eval = float(values["eval/episodic_return"])
            if self.args.save_model:  # the agent as evaluated, the best so far
                write_model_file(self.state["agent"], self.args, os.path.join(self.dir, BEST_MODEL_NAME),
                                 {"global_step": step, "eval/episodic_return": self.best_eval})
        episode_line_due = self.lines and time.time() - self.last_episode_line >= PRINT_INTERVAL_S
        if "charts/episodic_return" in values and episode_line_due:
            self.last_episode_line = time.time()
            self.say(f"global_step={step}, episodic_return={values['charts/episodic_return']:.1f}")
        if "eval/episodic_return" in values:
            self.say(f"global_step={step}, eval/episodic_return={values['eval/episodic_return']:.1f}, "
                     f"eval_episodes={self.args.eval_episodes}, SPS={self.sps(step):g}", with_bar=True)
        if video:
            path = os.path.join("videos", os.path.basename(self.dir), f"eval_{step}.mp4")
            write_video(video, path, self.envs[1].metadata["render_fps"])
            if self.args.track:
                import wandb
                wandb.log({"videos/eval": wandb.Video(path, format="mp4"), "global_step": step})

    def after_updates(self, stats: dict, charts: dict) -> None:
        """After an agent step's updates (`stats`: the last update's, of an earlier step when this one made
        none). A non-finite loss stops the run (one host sync per step; a non-finite parameter makes every
        later loss so). The first learning step in this process starts the SPS clock, since the seed
        frames' random steps are much faster. Every --log-interval steps the losses are logged with SPS,
        the frame and update counts and `charts`."""
        progress, step = self.progress, self.progress.global_step
        self.sps_origin = self.sps_origin or (time.time(), step - 1)
        if stats and not bool(torch.stack([torch.isfinite(v).all() for v in stats.values()]).all()):
            bad = [tag for tag, value in stats.items() if not torch.isfinite(value).all()]
            kept = f"the last good checkpoint {self.path} is kept" if os.path.exists(self.path) else "no checkpoint yet"
            raise NonFiniteError(f"non-finite {', '.join(bad)} at agent step {step} (after {progress.critic_updates} "
                                 f"gradient updates); non-finite values in: "
                                 f"{', '.join(non_finite(self.state['agent'].state_dict())) or 'none'}; {kept}")
        if step % self.args.log_interval == 0:  # on CUDA with the GPU's peak memory: what a run needs of a GPU
            peak = {"charts/gpu_peak_memory_gib": torch.cuda.max_memory_allocated(self.device) / 2**30} \
                if self.device.type == "cuda" else {}
            counts = {"charts/frames": step * self.args.action_repeat, "charts/actor_updates": progress.actor_updates,
                      "charts/gradient_updates": progress.critic_updates}
            self.log({**stats, **peak, **charts, "charts/SPS": self.sps(step), **counts}, step)

    def end_step(self, episode_done: bool) -> int:
        """The end of an agent step. The bar moves on, and a checkpoint is written when a stop signal came or
        one is due: every --checkpoint-interval agent steps, at the first episode end past each multiple, so
        that no env state is pending. Returns the stop signal, or 0 to go on."""
        self.bar.update()
        step, interval = self.progress.global_step, self.args.checkpoint_interval
        due = bool(interval) and episode_done and step // interval > (self.last_save or 0) // interval
        if self.stop or due:
            self.save()
        return self.stop

    def save(self, replay: bool = True) -> None:
        """The checkpoint: all a resume needs from this step (less the replay buffer without `replay`: then it
        evaluates, not resumes), the logs flushed first; never a non-finite agent."""
        step, env = self.progress.global_step, self.envs[0]
        saved = {name: value.state_dict() for name, value in self.state.items()
                 if hasattr(value, "state_dict") and (replay or name != "buffer")}
        if bad := non_finite(saved["agent"]):
            raise NonFiniteError(f"non-finite values in: {', '.join(bad)} at agent step {step}; "
                                 f"the last good checkpoint {self.path} is kept")
        # torch's generators (CUDA's of the training device only), the training env's and its action space's;
        # the eval env is reseeded at each evaluation, and Python's and NumPy's global generators are never drawn
        rng = {"torch": torch.get_rng_state(), "env": env.unwrapped.np_random.bit_generator.state,
               "action_space": env.action_space.np_random.bit_generator.state,
               **{name: value.get_state() for name, value in self.state.items() if isinstance(value, torch.Generator)}}
        if self.device.type == "cuda":
            rng["cuda"] = torch.cuda.get_rng_state(self.device)
        if hasattr(env.unwrapped, "_env"):  # a DMC task has its own RandomState, kept as plain data (weights_only)
            rng["dmc_task"] = [v.tolist() if isinstance(v, np.ndarray) else v
                               for v in env.unwrapped._env.task.random.get_state()]
        self.writer.flush()
        self.by_frame[:] = [event for event in self.by_frame if event[1] > step]  # those a resume would purge
        save_checkpoint({"script": SCRIPT, "format": CHECKPOINT_FORMAT, "args": vars(self.flags), **saved,
                         "rng": rng, "by_frame": self.by_frame, "run": asdict(self.progress),
                         "wandb_id": self.wandb_id, "best_eval": self.best_eval,
                         "settings": vars(self.args)}, self.path)
        self.last_save = step
        self.say(f"global_step={step}, checkpoint written: {self.path}", with_bar=True)

    def sps(self, step: int) -> float:
        since_time, since_step = self.sps_origin or (self.started, 0)
        return float(f"{(step - since_step) / max(time.time() - since_time, 1e-9):.3g}")  # 3 digits: 0.42 or 1230

    def say(self, line: str, with_bar: bool = False) -> None:
        """A console line: always without a bar, above the bar only `with_bar` (episodes would flood it)."""
        if self.lines:
            print(line, flush=True)
        elif with_bar:
            self.bar.write(line, file=sys.stdout)


def new_run_dir(args: Args) -> str:
    """runs/{--run-name}, or CleanRL's runs/{env_id}__{exp_name}__{seed}__{unix time} (_2, ... in one second)."""
    base = os.path.join("runs", args.run_name or f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}")
    run_dir, suffix = base, 1
    while not args.run_name and os.path.exists(run_dir):
        suffix += 1
        run_dir = f"{base}_{suffix}"
    return run_dir


def check_run_dir(run_dir: str, path: str, resuming: bool) -> None:
    """A run's checkpoint is never overwritten, and an unwritable directory fails now, not at the first checkpoint."""
    if not resuming and os.path.exists(path):
        raise CheckpointError(f"--run-name {os.path.basename(run_dir)!r}: {run_dir} already holds a checkpoint; "
                              f"continue it with --resume {run_dir}, or choose another name")
    existing = os.path.abspath(run_dir)
    while not os.path.exists(existing):
        existing = os.path.dirname(existing)
    if not (os.path.isdir(existing) and os.access(existing, os.W_OK)):
        raise CheckpointError(f"run directory {run_dir!r} is not writable ({existing} is not a writable directory)")


def seed_everything(seed: int, torch_deterministic: bool) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    torch.backends.cudnn.deterministic = torch_deterministic
    if torch_deterministic:  # deterministic cuBLAS needs a fixed workspace (else it warns on every call)
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(torch_deterministic, warn_only=True)
    # else deterministic mode fills every new tensor, torch.empty too (replay storage, graph outputs)
    torch.utils.deterministic.fill_uninitialized_memory = False


def write_config(run_dir: str, args: Args, resolved: dict, resumed_at: Optional[int], ran: dict) -> None:
    """`config.json`: every flag, the defaults resolved from them, and where the run started (torch, the commit,
    `ran`: the machine, the replay capacity); each resume adds the settings it changed (old, new, as resolved)
    and its own."""
    path = os.path.join(run_dir, "config.json")
    config = {"script": SCRIPT, "flags": vars(args), "resolved": resolved, "torch": torch.__version__,
              "commit": git_commit(), **ran, "resumes": []}
    if resumed_at is not None and os.path.exists(path):
        with open(path) as f:
            before = json.load(f)
        was, now = ({**flags, **{k: v for k, v in settings.items() if k in flags}}  # a flag as it resolved
                    for flags, settings in ((before["flags"], before["resolved"]), (vars(args), resolved)))
        changed = {k: [was.get(k), v] for k, v in now.items() if was.get(k) != v}
        config["resumes"] = before["resumes"] + [{"global_step": resumed_at, "changed": changed,
                                                  "torch": config["torch"], "commit": config["commit"], **ran}]
        config.update({k: before[k] for k in ("torch", "commit", *ran) if k in before and k != "replay_capacity"})
    with open(f"{path}.tmp", "w") as f:
        json.dump(config, f, indent=1)
    os.replace(f"{path}.tmp", path)


def machine(device: torch.device) -> dict:
    """Where a run ran: the device used (--cuda without CUDA runs on the CPU), threads, versions beside torch's."""
    packages = {name: importlib.metadata.version(name) for name in ("numpy", "gymnasium", "mujoco", "dm_control")}
    return {"device": f"cuda ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else "cpu",
            "torch_threads": torch.get_num_threads(), "python": platform.python_version(), **packages}


def git_commit() -> Optional[str]:
    """The commit of the git checkout this script is in (`+uncommitted` when the script differs from it), or None."""
    here, name = os.path.split(os.path.abspath(__file__))
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--", name], cwd=here, capture_output=True, text=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return commit.stdout.strip() + ("+uncommitted" if dirty.stdout.strip() else "")


# -- Checkpoints (written atomically, read without running code) and the non-finite guard ------
RESUMABLE_FLAGS = {"total_timesteps", "progress_bar", "track", "wandb_project_name", "wandb_entity", "wandb_tags",
                   "num_threads", "checkpoint_interval", "resume", "save_model", "drop_final_replay", "capture_video",
                   "cuda", "compile", "cudagraphs", "run_name", "exp_name", "tf32"}  # may change on resume; no other
RUN_OPTIMIZER_FLAGS = ("capturable", "fused", "foreach", "differentiable")  # this run's choice, not the checkpoint's


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be written, read or used: the message says why."""


class NonFiniteError(RuntimeError):
    """A non-finite loss or parameter: the run stops, the last good checkpoint stays."""


def with_run_optimizer_flags(stored: dict, current: dict) -> dict:
    """A stored state_dict with this run's optimizer flags (`current`'s): --cudagraphs needs capturable Adam."""
    out = dict(stored)
    for name, value in current.items():
        if isinstance(value, dict) and "param_groups" in value:
            groups = [{**old, **{k: own[k] for k in RUN_OPTIMIZER_FLAGS if k in own}}
                      for old, own in zip(stored[name]["param_groups"], value["param_groups"])]
            out[name] = {**stored[name], "param_groups": groups}
    return out


def non_finite(state: dict) -> list:
    """The entries of a state_dict that hold a non-finite float."""
    def finite(value) -> bool:
        if torch.is_tensor(value):
            return not value.is_floating_point() or bool(torch.isfinite(value).all())
        values = value.values() if isinstance(value, dict) else value if isinstance(value, (list, tuple)) else ()
        return all(finite(v) for v in values)
    return [name for name, value in state.items() if not finite(value)]


def save_checkpoint(state: dict, path: str) -> None:
    """Atomic: written beside the old one, flushed, renamed over it: a kill or full disk keeps the old one whole."""
    tmp = f"{path}.tmp"
    try:
        with open(tmp, "wb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as error:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise CheckpointError(f"could not write the checkpoint {path} ({error.strerror or error}); "
                              "the previous checkpoint, if any, is intact") from None


def load_checkpoint(path: str, script: str, device, flag: str = "--resume") -> dict:
    """torch.load(weights_only=True): tensors and plain data only, so a crafted file cannot run code.
    `path` is the file or the run directory holding it (`flag`: how the user gave it, for the messages)."""
    path = os.path.join(path, CHECKPOINT_NAME) if os.path.isdir(path) else path
    if not os.path.isfile(path):
        raise CheckpointError(f"{flag} {path!r}: no checkpoint there (a file, or a run directory holding "
                              f"{CHECKPOINT_NAME})")
    try:
        state = torch.load(path, map_location=device, weights_only=True, mmap=True)  # read as it is used
    except Exception as error:  # an unpickler refusal, a truncated file, ...
        why = (str(error).strip().splitlines() or [""])[0][:200]
        raise CheckpointError(f"{flag} {path!r}: not a loadable checkpoint (refused or damaged: {why})") from None
    found = state.get("script") if isinstance(state, dict) else type(state).__name__
    if found != script:
        raise CheckpointError(f"{flag} {path!r}: written by {found}.py, not {script}.py (give it to {found}.py)")
    if state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{flag} {path!r}: checkpoint format {state.get('format', 1)}, written by {script}.py "
                              f"before 2026-12-24; this version reads format {CHECKPOINT_FORMAT} (docs/changelog.md: "
                              "finish such a run with the version that wrote it; load such a model file with "
                              "docs/checkpoints.md's functions)")
    return {**state, "path": path}


def old_settings(checkpoint: dict, resolved: dict) -> dict:
    """The settings of a run from before checkpoints kept them: its flags resolved as today's, less those it
    left None or auto (what they resolved to then is not known: this run's value is taken)."""
    return {name: value for name, value in resolved.items() if checkpoint["args"].get(name, "") not in (None, "auto")}


def check_resume_flags(settings: Args, checkpoint: dict, stored: dict) -> None:
    """Refuses a setting (resolved) that differs from the one the checkpoint's run used (`stored`; a flag newer
    than the checkpoint, its default), naming each flag, unless it may change on resume: a flag left None and
    the value it resolved to are the same run. Run refuses a run shorter than the checkpoint's once its
    length is resolved (its smaller replay would drop transitions, and the final save keep the loss)."""
    differ = [f"--{k.replace('_', '-')} {v!r} (checkpoint: {stored[k]!r})" for k, v in sorted(vars(settings).items())
              if k not in RESUMABLE_FLAGS and k in stored and v != stored[k]]
    if differ:
        raise CheckpointError(f"--resume: the checkpoint is from another run configuration; these flags differ: "
                              f"{'; '.join(differ)}")


# -- Speed: one update as one function (--compile, --cudagraphs); the CPU allocator ------------
def make_update_step(agent, rb: FrameReplayBuffer, args: Args):
    """`update(with_actor)`: agent.update (Lines 6-15) on `rb`, each of its two forms one function of no
    arguments, so that it can be compiled or captured as a CUDA graph whole; plain without the flags. On
    the CPU each update's activations stay on the heap (updates_on_the_heap)."""
    steps = {}
    for with_actor in (False, True):
        def update_step(with_actor=with_actor) -> dict:
            return agent.update(rb, with_actor)

        update_step = torch.compile(update_step) if args.compile else update_step
        steps[with_actor] = CudaGraphed(update_step, key=lambda: rb.version) if args.cudagraphs else update_step

    def update(with_actor: bool) -> dict:
        with updates_on_the_heap(rb.device):
            return steps[with_actor]()

    update.steps = steps  # each form's own function (the tests reach a CUDA graph's eager fn there)
    return update


class CudaGraphed:
    """`fn` eagerly for its first `warmup` calls (on a side stream, as capture requires), then recorded
    once as a CUDA graph and replayed: one launch per update, no host sync inside. Every call is an
    update. The graph reads fixed tensors (replay storage, parameters, optimizer state) that later
    code changes in place only; when `key()` changes (the pixel replay grew) it warms up and records again."""

    def __init__(self, fn, warmup: int = 3, key=lambda: 0):
        self.fn, self.warmup, self.key = fn, warmup, key
        self.calls, self.graph, self.out, self.graph_key = 0, None, None, None

    def __call__(self) -> dict:
        if self.graph is not None and self.graph_key != self.key():
            self.graph, self.out, self.calls = None, None, 0
        self.calls += 1
        if self.calls <= self.warmup:
            stream = torch.cuda.Stream()
            stream.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(stream):
                out = self.fn()
            torch.cuda.current_stream().wait_stream(stream)
            return out
        if self.graph is None:
            self.graph, self.graph_key = torch.cuda.CUDAGraph(), self.key()
            with torch.cuda.graph(self.graph):
                self.out = self.fn()
        self.graph.replay()
        return self.out


M_TRIM_THRESHOLD, M_MMAP_THRESHOLD, M_MMAP_MAX = -1, -3, -4  # mallopt's parameter numbers in <malloc.h>
GLIBC_DEFAULT_MMAP_MAX = 65536
try:  # loaded once: updates_on_the_heap runs every env step
    GLIBC = ctypes.CDLL("libc.so.6")
except OSError:  # not glibc (not Linux): the allocator settings do nothing
    GLIBC = None


def keep_freed_cpu_memory() -> None:
    """CPU speed, nothing computed changes: glibc hands freed blocks back to the OS above adaptive
    thresholds, so every update would page-fault its activations in afresh (docs/benchmarks.md);
    fixed thresholds keep blocks under 32 MB for reuse (bigger ones: updates_on_the_heap). Linux/glibc only."""
    if GLIBC is not None:
        GLIBC.mallopt(M_MMAP_THRESHOLD, 32 * 2**20)  # the largest value glibc accepts
        GLIBC.mallopt(M_TRIM_THRESHOLD, 2**30)


@contextmanager
def updates_on_the_heap(device):
    """CPU speed: the encoder's activations at batch 256 (40-65 MB) exceed glibc's largest mmap
    threshold, so each update would map and fault them in afresh; while the updates run mmap is
    off and they stay on the heap (replay storage and checkpoint copies are mapped as before)."""
    libc = GLIBC if torch.device(device).type == "cpu" else None
    if libc is not None:
        libc.mallopt(M_MMAP_MAX, 0)
    try:
        yield
    finally:
        if libc is not None:
            libc.mallopt(M_MMAP_MAX, GLIBC_DEFAULT_MMAP_MAX)


# -- Videos, model files (--save-model; docs/checkpoints.md loads one) and evaluating them -----
def write_video(frames: list, path: str, fps: float) -> None:
    """Frames (H x W x 3, uint8) as an mp4 playing at `fps`: the env's own rate (its `render_fps`)."""
    from moviepy import ImageSequenceClip
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    ImageSequenceClip(frames, fps=fps).write_videofile(path, logger=None)


def write_model_file(agent, args: Args, path: str, evaluation: Optional[dict] = None) -> None:
    """The encoder, actor and critic alone (no buffer, no optimizer), with the run's Args (every default resolved),
    its commit and versions, and for best.model the `evaluation` that chose it (its step and return): small, for
    `evaluate` (below), a video or your own code."""
    obs_shape = (agent.encoder.convs[0].in_channels, FRAME_SIZE, FRAME_SIZE)
    save_checkpoint({"script": SCRIPT, "format": CHECKPOINT_FORMAT, "args": vars(args), "commit": git_commit(),
                     "evaluation": evaluation, "torch": str(torch.__version__), **machine(agent.device),
                     "obs_shape": list(obs_shape),
                     "act_dim": agent.actor.fc_mu.out_features,
                     **{name: module.state_dict() for name, module in agent.networks().items()}}, path)


@dataclass
class EvaluateArgs:
    """A saved agent's returns: `python scaleac_pixel.py evaluate PATH`, its mean action on its run's task."""
    path: tyro.conf.Positional[str]
    """a --save-model file ({exp_name}.model), a checkpoint.pt, or the run directory holding one"""
    episodes: int = 10
    """evaluation episodes"""
    seed: int = 0
    """the episodes' seeds: seed, seed + 1, ..."""
    capture_video: bool = False
    """also write the first episode's 84x84 frames to videos/evaluate/{run directory}__{file name}.mp4"""


def evaluate_saved(opts: EvaluateArgs) -> list:
    """The agent rebuilt from the Args the file keeps (a checkpoint's flags resolved as its run's were), run
    for --episodes with its mean action; prints the returns as one JSON line and returns them."""
    require(opts.episodes >= 1, "--episodes", "an integer >= 1", opts.episodes)
    saved = load_checkpoint(opts.path, SCRIPT, "cpu", flag="PATH")  # a model file or a checkpoint: same checks
    args = replace(resolve(Args(**checkpoint_flags(saved))), eval_episodes=opts.episodes)
    configure_rendering(opts.capture_video)  # before make_env imports dm_control
    env = make_env(args, opts.seed)
    agent = VisualScaleAC((3 * args.frame_stack, FRAME_SIZE, FRAME_SIZE), env.action_space.shape[0], args,
                          torch.device("cpu"))
    for name, network in agent.networks().items():
        network.load_state_dict((saved["agent"] if "agent" in saved else saved)[name])
    frames = [] if opts.capture_video else None
    returns = evaluate(agent, env, args, opts.seed, frames)
    print(json.dumps({"path": saved["path"], "env_id": args.env_id, "episodes": opts.episodes, "seed": opts.seed,
                      "mean_return": float(np.mean(returns)), "returns": returns}))
    if frames:
        run_dir, file_name = os.path.split(os.path.abspath(saved["path"]))  # e.g. videos/evaluate/{run}__saved.mp4
        video = os.path.join("videos", "evaluate", f"{os.path.basename(run_dir)}__{file_name.split('.')[0]}.mp4")
        write_video(frames, video, env.metadata["render_fps"])
        print(f"video: {video}")
    env.close()
    return returns


if __name__ == "__main__":
    try:
        if sys.argv[1:2] == ["evaluate"]:  # a saved agent's returns (EvaluateArgs), not a training run
            evaluate_saved(tyro.cli(EvaluateArgs, args=sys.argv[2:], prog=f"{SCRIPT}.py evaluate"))
            sys.exit(0)
        stopped_by = train(parse_args(sys.argv[1:]))
    except (FlagError, CheckpointError, NonFiniteError, RenderingError) as error:  # ours: one line, not a traceback
        sys.exit(f"error: {error}")
    sys.exit(128 + stopped_by if stopped_by else 0)  # a stop signal: its checkpoint is written
