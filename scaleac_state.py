# ScaleAC for state vectors (Algorithm 1 of the paper): REDQ + Shrink & Perturb + random amplitude scaling.
# Paper: "ScaleAC: Scale Actor-Critic by Replay Ratio": Algorithm 1 (`# Line k` marks its lines),
# REDQ's target and losses (Eq. (9)-(11)), Shrink & Perturb (Eq. (6)-(7)), random amplitude scaling (Eq. (8)),
# dormant neurons (Definition 1, Eq. (5)). Docs: docs/scaleac_state.md (Algorithm 1 line by line).
#   ScaleAC:          python scaleac_state.py --env-id Humanoid-v5 --replay-ratio 64   (--method scaleac, the default)
#   REDQ:             python scaleac_state.py --method redq --env-id Hopper-v5   (--replay-ratio 20
#                         --policy-update-interval 20 --no-shrink-perturb --no-amplitude-scaling)
#   ScaleAC w/o S&P:  python scaleac_state.py --method scaleac-no-sp --env-id dog-run   (--no-shrink-perturb)
#   ScaleAC w/o RAS:  python scaleac_state.py --method scaleac-no-ras --env-id dog-run   (--no-amplitude-scaling)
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
from collections.abc import Iterable
from contextlib import suppress
from dataclasses import asdict, dataclass, field, fields, make_dataclass, replace
from typing import Annotated, Literal, Optional, Union, get_args, get_origin, get_type_hints

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import tyro
from tqdm import tqdm

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # SAC / REDQ clamp of the policy's log sigma
SR_SAC_LOG_STD_RANGE = (-10.0, 2.0)  # SR-SAC's log sigma range, reached through a tanh
ORTHOGONAL_GAIN = math.sqrt(2.0)  # SR-SAC's (jaxrl's) default_init scale
TANH_EPS = 1e-6  # keeps log(1 - tanh^2) finite at the action bounds
LAYER_NORM_EPS = 1e-6  # --critic-norm layer: flax's LayerNorm default, which RLPD's critics use
EVAL_SEED_OFFSET = 10_000  # the evaluation env's seed: seed + this
MEASURE_SEED_OFFSET = 20_000  # the measurements' own generator's seed: seed + this


@dataclass
class Args:
    """ScaleAC (Algorithm 1) on REDQ, its ablations and REDQ itself (docs/scaleac_state.md).
    `python scaleac_state.py evaluate --help`: a saved model's returns."""

    # Algorithm 1
    method: Literal["scaleac", "redq", "scaleac-no-sp", "scaleac-no-ras"] = "scaleac"
    """the paper's method: it decides each setting below left unset (None; the README's table, docs/scaleac_state.md)"""
    env_id: str = "Hopper-v5"
    """a Gymnasium MuJoCo id (Hopper-v5, Humanoid-v5, ...) or a DeepMind Control task as domain-task (dog-run)"""
    total_timesteps: Optional[int] = None
    """env steps (None: the task's, as REDQ and the paper ran it: Hopper 125k, HalfCheetah 400k, MuJoCo 300k, DMC
    walker-* 200k (Appendix D), DMC 1M)"""
    replay_ratio: Optional[int] = None
    """N_RR: critic updates per env step (Line 5; None: ScaleAC 64, 256 on DMC humanoid-*; REDQ 20; an integer,
    fractions: scaleac_pixel.py)"""
    policy_update_interval: Optional[int] = None
    """T_theta: actor update every T_theta critic updates and at each env step's last (Line 14; None: 20, 1 on DMC)"""
    num_critics: int = 10
    """N: critics in the ensemble"""
    num_min_critics: int = 2
    """M: distinct target critics drawn per minibatch for the in-target minimum (Eq. (9))"""
    amplitude_scaling: Optional[bool] = None
    """random amplitude scaling of s and s' in every sampled minibatch (Line 7; None: on, off for REDQ and w/o RAS)"""
    ras_low: float = 0.8
    """z_a: lower bound of the amplitude z ~ U(z_a, z_b)"""
    ras_high: float = 1.2
    """z_b: upper bound of the amplitude z ~ U(z_a, z_b)"""
    shrink_perturb: Optional[bool] = None
    """periodic Shrink & Perturb towards the stored initial parameters (Lines 18-19; None: on, off for REDQ, w/o S&P)"""
    shrink_perturb_interval: int = 2000
    """T_R: env steps between two Shrink & Perturb events (fires when t mod T_R = 0)"""
    shrink_perturb_alpha: float = 0.8
    """alpha: share of the current parameters kept (0 = full reset to theta_0, 1 = no change)"""
    shrink_perturb_networks: Literal["auto", "critic", "actor", "critic+actor"] = "auto"
    """networks that Shrink & Perturb touches (auto = Appendix C: critic on MuJoCo, critic+actor on DMC)"""
    shrink_perturb_targets: Literal["shrink", "keep"] = "shrink"
    """target critics at an S&P event: the same interpolation towards phi_0 (alpha = 0: SR-SAC's reset), or untouched"""
    shrink_perturb_optimizer: Literal["keep", "reset"] = "keep"
    """Adam moments of the networks S&P touches: kept (as BBF does) or zeroed"""
    # REDQ (Section 2.2, Appendix C; REDQ's official code)
    buffer_size: int = 1_000_000
    """replay buffer capacity (transitions)"""
    batch_size: int = 256
    """minibatch size |B| of each gradient update"""
    learning_starts: Optional[int] = None
    """env steps of uniform random actions before the first update (None: 5000 on MuJoCo, 10000 on DMC)"""
    gamma: float = 0.99
    """discount factor"""
    rho: float = 0.995
    """Polyak factor of the target critics (Line 12): target <- rho * target + (1 - rho) * online"""
    q_lr: float = 3e-4
    """Adam learning rate of the critics"""
    policy_lr: float = 3e-4
    """Adam learning rate of the actor"""
    alpha_lr: float = 3e-4
    """Adam learning rate of the temperature beta"""
    hidden_dim: int = 256
    """width of the two hidden layers of actor and critics"""
    critic_norm: Literal["none", "layer"] = "none"
    """the critics' hidden layers: none (the paper's), or layer: Linear -> LayerNorm -> ReLU, RLPD's critics"""
    autotune: bool = True
    """automatic entropy tuning of the temperature beta"""
    init_temperature: float = 1.0
    """initial temperature beta (kept fixed with --no-autotune)"""
    target_entropy: Optional[float] = None
    """entropy target (None = suite default: REDQ's MBPO values on MuJoCo, else -|A|; SR-SAC's -|A|/2 on DMC)"""
    network_style: Literal["auto", "redq", "sr-sac"] = "auto"
    """initialisation and log-sigma range of actor and critics (docs/scaleac_state.md): REDQ's; SR-SAC's;
    auto: REDQ's on MuJoCo, SR-SAC's on DMC"""

    # Evaluation, dormant neurons and logging
    eval_interval: int = 5000
    """env steps between evaluations (0 = off)"""
    eval_episodes: int = 10
    """episodes per evaluation, with the policy's mean action"""
    dormant_interval: int = 5000
    """env steps between dormant-neuron measurements (0 = off)"""
    dormant_tau: float = 0.01
    """a neuron is tau-dormant when its normalised score (Eq. (5)) is <= tau"""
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
    """override the environment's time limit (None = its own: 1000 steps for MuJoCo and DMC)"""
    checkpoint_interval: int = 10_000
    """env steps between checkpoints, at the first episode end past each multiple (0: only at a stop and the end)"""
    resume: Optional[str] = None
    """continue the run of this checkpoint (a checkpoint file or its run directory)"""
    save_model: bool = False
    """save the actor and critics alone: at the end to `runs/{run_name}/{exp_name}.model`, and at each evaluation that
    beats the best so far (eval/episodic_return) to `runs/{run_name}/best.model`"""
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
# The settings a run uses: the method's, the task's and the suite's, in one place (resolve)
# ---------------------------------------------------------------------------------------------
# The paper's methods this script runs (--method NAME), each with the settings it decides (the README's table)
METHODS = {"scaleac": dict(replay_ratio=64, shrink_perturb=True, amplitude_scaling=True),
           "redq": dict(replay_ratio=20, policy_update_interval=20, shrink_perturb=False, amplitude_scaling=False),
           "scaleac-no-sp": dict(replay_ratio=64, shrink_perturb=False, amplitude_scaling=True),  # the ablations
           "scaleac-no-ras": dict(replay_ratio=64, shrink_perturb=True, amplitude_scaling=False)}
# Section 4.3: "For the humanoid-series tasks, we found that a replay ratio of 256 works best for ScaleAC"
# (64, its default, on the dog series); a DMC domain -> the methods it changes -> their settings there
DMC_DOMAIN_SETTINGS = {"humanoid": {method: dict(replay_ratio=256) for method in
                                    ("scaleac", "scaleac-no-sp", "scaleac-no-ras")}}
# REDQ's target entropies (from MBPO) for the MuJoCo tasks it tuned; -|A| elsewhere; SR-SAC's -|A|/2 on DMC
MBPO_TARGET_ENTROPY = {"Hopper": -1.0, "HalfCheetah": -3.0, "Walker2d": -3.0, "Ant": -4.0, "Humanoid": -2.0}
# run lengths in env steps: by MuJoCo task, REDQ's code (mbpo_epoches, epochs of 1,000 steps) for those it ran;
# by DMC domain, Appendix D's "0.2 million environment steps" for the walker series
MUJOCO_RUN_LENGTHS = {"Hopper": 125_000, "HalfCheetah": 400_000, "Walker2d": 300_000, "Ant": 300_000,
                      "Humanoid": 300_000}
DMC_RUN_LENGTHS = {"walker": 200_000}
MUJOCO_TIMESTEPS = 300_000  # our choice for a MuJoCo task REDQ did not run: its length for the harder ones
DMC_TIMESTEPS = 1_000_000  # SR-SAC's code (max_steps), which the paper ran DMC on (Appendix B)


def training_device(args: Args) -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")


def is_dmc(env_id: str) -> bool:  # once the input checks passed, an id is a Gymnasium one or a DMC task
    return env_id not in gym.registry


def method_settings(method: str, env_id: str) -> dict:
    """What the --method decides on this task: its METHODS entry, its DMC domain's, and its name as --exp-name."""
    if method not in METHODS:  # from Python; the command line's tyro lists the choices
        raise ValueError(f"method must be one of {', '.join(METHODS)} (got {method!r})")
    domain = env_id.split("-")[0] if is_dmc(env_id) else None
    return {**METHODS[method], **DMC_DOMAIN_SETTINGS.get(domain, {}).get(method, {}), "exp_name": method}


def resolve(args: Args, act_dim: Optional[int] = None) -> Args:
    """The Args a run uses. A setting left None (or auto) takes the --method's (method_settings), else the
    suite's of Appendix C, else that of the codebase the paper ran the suite on (MuJoCo: REDQ's, DMC: SR-SAC's;
    Appendix B); the entropy target needs |A| (`act_dim`, known once the env is made). train() and the agent
    call it, so the command line, a Python caller and any harness run the same experiment for the same Args."""
    dmc = is_dmc(args.env_id)
    domain, task = args.env_id.split("-")[0], args.env_id.split("-v")[0]  # dog-run: dog; Hopper-v5: Hopper
    length = DMC_RUN_LENGTHS.get(domain, DMC_TIMESTEPS) if dmc else MUJOCO_RUN_LENGTHS.get(task, MUJOCO_TIMESTEPS)
    suite = dict(total_timesteps=length,
                 learning_starts=10_000 if dmc else 5000, policy_update_interval=1 if dmc else 20,
                 shrink_perturb_networks="critic+actor" if dmc else "critic",  # Appendix C
                 network_style="sr-sac" if dmc else "redq")
    if act_dim is not None:
        suite["target_entropy"] = -act_dim / 2.0 if dmc else MBPO_TARGET_ENTROPY.get(task, -float(act_dim))
    settings = {**suite, **method_settings(args.method, args.env_id)}  # the method's win over the suite's
    return replace(args, **{name: value for name, value in settings.items() if getattr(args, name) in (None, "auto")})


# ---------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------
def init_layer_(layer: nn.Linear, style: str, gain: float = ORTHOGONAL_GAIN) -> nn.Linear:
    # REDQ's weights_init_: Xavier-uniform weights; SR-SAC's (jaxrl's) default_init: orthogonal
    # weights of gain sqrt(2) (its log-sigma head: gain 1); zero biases in both
    if style == "sr-sac":
        nn.init.orthogonal_(layer.weight, gain)
    else:
        nn.init.xavier_uniform_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


class EnsembleLinear(nn.Module):
    """N independent linear layers stored as one stacked weight [N, in, out]: one batched matmul
    replaces N small ones (the speed-up at small layer sizes is the saved kernel launches)."""

    def __init__(self, num_members: int, in_features: int, out_features: int, style: str = "redq"):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_members, in_features, out_features))
        self.bias = nn.Parameter(torch.zeros(num_members, 1, out_features))
        if style == "sr-sac":  # orthogonal per member, gain sqrt(2), as SR-SAC
            for member in self.weight.data:
                nn.init.orthogonal_(member, ORTHOGONAL_GAIN)
        else:
            bound = math.sqrt(6.0 / (in_features + out_features))  # Xavier-uniform per member, as REDQ
            nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, x: torch.Tensor, members: Optional[torch.Tensor] = None) -> torch.Tensor:
        # x: [N, B, in]; `members` picks a subset of the ensemble (the M target critics)
        weight, bias = self.weight, self.bias
        if members is not None:
            weight, bias = weight[members], bias[members]
        return torch.baddbmm(bias, x, weight)


class EnsembleLayerNorm(nn.Module):
    """LayerNorm over the features of each of N members, with a learnable scale and bias per member, as
    RLPD's critics (flax's nn.LayerNorm: scale 1, bias 0, eps 1e-6)."""

    def __init__(self, num_members: int, features: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(num_members, 1, features))
        self.bias = nn.Parameter(torch.zeros(num_members, 1, features))

    def forward(self, x: torch.Tensor, members: Optional[torch.Tensor] = None) -> torch.Tensor:
        weight, bias = (self.weight, self.bias) if members is None else (self.weight[members], self.bias[members])
        return torch.addcmul(bias, F.layer_norm(x, x.shape[-1:], eps=LAYER_NORM_EPS), weight)


class EnsembleCritic(nn.Module):
    """N soft Q-functions Q_i(s, a), each an MLP of two ReLU layers of --hidden-dim units, in one pass; with
    norm="layer" (--critic-norm) each hidden layer is Linear -> LayerNorm -> ReLU (RLPD's critics)."""

    def __init__(self, num_critics: int, obs_dim: int, act_dim: int, hidden_dim: int, style: str = "redq",
                 norm: str = "none"):
        super().__init__()
        self.num_critics = num_critics
        self.fc1 = EnsembleLinear(num_critics, obs_dim + act_dim, hidden_dim, style)
        self.fc2 = EnsembleLinear(num_critics, hidden_dim, hidden_dim, style)
        self.fc3 = EnsembleLinear(num_critics, hidden_dim, 1, style)
        if norm == "layer":  # made after the linear layers: their initialisation draws stay the plain critic's
            self.norm1 = EnsembleLayerNorm(num_critics, hidden_dim)
            self.norm2 = EnsembleLayerNorm(num_critics, hidden_dim)
        self.norm = norm

    def hidden_activations(self, obs, action, members=None) -> list:
        n = self.num_critics if members is None else len(members)
        x = torch.cat([obs, action], dim=-1)
        x = x.expand(n, *x.shape) if x.dim() == 2 else x  # same batch for every critic: a view, no copy
        # in place on the matmul (or LayerNorm) output, which its backward does not need: one [N, B, H] buffer fewer
        h1 = self.fc1(x, members)
        h1 = F.relu_(self.norm1(h1, members) if self.norm == "layer" else h1)
        h2 = self.fc2(h1, members)
        h2 = F.relu_(self.norm2(h2, members) if self.norm == "layer" else h2)
        return [h1, h2]

    def forward(self, obs, action, members=None) -> torch.Tensor:
        """Q values [N, B] (or [M, B] for a subset of members)."""
        h2 = self.hidden_activations(obs, action, members)[-1]
        return self.fc3(h2, members).squeeze(-1)


class Actor(nn.Module):
    """Tanh-Gaussian policy pi_theta(a|s): two ReLU layers of --hidden-dim units, mean and log-sigma heads."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int, action_low, action_high, style: str = "redq"):
        super().__init__()
        self.fc1 = init_layer_(nn.Linear(obs_dim, hidden_dim), style)
        self.fc2 = init_layer_(nn.Linear(hidden_dim, hidden_dim), style)
        self.fc_mean = init_layer_(nn.Linear(hidden_dim, act_dim), style)
        self.fc_log_std = init_layer_(nn.Linear(hidden_dim, act_dim), style, gain=1.0)
        self.style = style  # how log sigma is bounded, and what a model file records
        low, high = torch.as_tensor(action_low, dtype=torch.float32), torch.as_tensor(action_high, dtype=torch.float32)
        self.register_buffer("action_scale", (high - low) / 2.0)
        self.register_buffer("action_bias", (high + low) / 2.0)

    def hidden_activations(self, obs) -> list:
        h1 = F.relu(self.fc1(obs))
        h2 = F.relu(self.fc2(h1))
        return [h1, h2]

    def forward(self, obs):
        h = self.hidden_activations(obs)[-1]
        log_std = self.fc_log_std(h)
        if self.style == "sr-sac":  # SR-SAC: squashed into [-10, 2] by a tanh
            low, high = SR_SAC_LOG_STD_RANGE
            log_std = low + 0.5 * (high - low) * (1.0 + torch.tanh(log_std))
        else:  # REDQ: clamped into [-20, 2]
            log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        return self.fc_mean(h), log_std

    def sample(self, obs, noise: Optional[torch.Tensor] = None):
        """a~ = tanh(mu + sigma * eps) (reparameterised) and log pi(a~|s), in the [-1, 1] action space."""
        mean, log_std = self(obs)
        std = log_std.exp()
        if noise is None:
            noise = torch.randn_like(mean)
        pre_tanh = mean + std * noise
        action = torch.tanh(pre_tanh)
        # Gaussian log-density of pre_tanh, then the tanh change of variables
        log_prob = (-0.5 * noise.pow(2) - log_std - 0.5 * math.log(2.0 * math.pi)).sum(-1)
        log_prob = log_prob - torch.log(1.0 - action.pow(2) + TANH_EPS).sum(-1)
        return action, log_prob

    def to_env(self, action: torch.Tensor) -> torch.Tensor:
        """Map a [-1, 1] action to the environment's bounds."""
        return action * self.action_scale + self.action_bias

    @torch.no_grad()
    def act(self, obs, deterministic: bool = False) -> np.ndarray:
        obs = torch.as_tensor(obs, dtype=torch.float32, device=self.action_scale.device).unsqueeze(0)
        action = torch.tanh(self(obs)[0]) if deterministic else self.sample(obs)[0]
        return self.to_env(action)[0].cpu().numpy()


# ---------------------------------------------------------------------------------------------
# Replay buffer: preallocated tensors on the training device, so sampling is one gather per field
# ---------------------------------------------------------------------------------------------
RANDOM_BITS = 62  # uniform_indices: 62 random bits reduced modulo the size
BUFFER_FIELDS = ("obs", "next_obs", "actions", "rewards", "terminations")


def uniform_indices(batch_size: int, size: torch.Tensor, generator: Optional[torch.Generator] = None) -> torch.Tensor:
    """Uniform integers in [0, size), `size` a device tensor: no host sync, so it runs inside a CUDA
    graph while the buffer grows. 62 random bits modulo size favour no index by more than
    size / 2^62 (2e-12 at 10^7 transitions); float32 `rand() * size` favours some by ~6% at 10^6."""
    device = size.device if generator is None else generator.device  # a CPU generator: portable state
    bits = torch.randint(0, 2**RANDOM_BITS, (batch_size,), device=device, generator=generator)
    return bits.to(size.device) % size


class ReplayBuffer:
    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device):
        self.capacity, self.device = capacity, device
        # torch.empty does not touch the pages: memory is committed only as transitions arrive
        self.obs = torch.empty((capacity, obs_dim), dtype=torch.float32, device=device)
        self.next_obs = torch.empty((capacity, obs_dim), dtype=torch.float32, device=device)
        self.actions = torch.empty((capacity, act_dim), dtype=torch.float32, device=device)
        self.rewards = torch.empty((capacity,), dtype=torch.float32, device=device)
        self.terminations = torch.empty((capacity,), dtype=torch.float32, device=device)
        self.ptr, self.size = 0, 0
        # the fill level as a device tensor, so that sampling inside a CUDA graph sees it grow
        self.size_tensor = torch.zeros((), dtype=torch.int64, device=device)

    def add(self, obs, action, reward: float, next_obs, terminated: bool) -> None:
        """Store (s, a, r, s', terminated). Actions are stored in [-1, 1]. A truncation is stored
        with terminated = 0, so the target still bootstraps from s'."""
        i = self.ptr
        self.obs[i] = torch.as_tensor(obs, dtype=torch.float32)
        self.next_obs[i] = torch.as_tensor(next_obs, dtype=torch.float32)
        self.actions[i] = torch.as_tensor(action, dtype=torch.float32)
        self.rewards[i] = float(reward)
        self.terminations[i] = float(terminated)
        self.ptr = (self.ptr + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        self.size_tensor.fill_(self.size)

    def sample(self, batch_size: int, generator: Optional[torch.Generator] = None) -> dict:
        """A minibatch of transitions drawn uniformly (with replacement) from the filled part."""
        return self.gather(uniform_indices(batch_size, self.size_tensor, generator))

    def gather(self, idx: torch.Tensor) -> dict:
        return {k: getattr(self, k)[idx] for k in BUFFER_FIELDS}

    def state_dict(self) -> dict:
        """The filled part only, copied straight to the host (a checkpoint)."""
        return {"ptr": self.ptr, "size": self.size, "capacity": self.capacity,
                **{k: getattr(self, k)[: self.size].to("cpu", copy=True) for k in BUFFER_FIELDS}}

    def load_state_dict(self, state: dict) -> None:
        """The checkpoint's rows, where they were. A longer run has a larger capacity (never one smaller
        than the rows: the resume checks); a ring wraps only at --buffer-size, which a resume keeps."""
        for k in BUFFER_FIELDS:
            getattr(self, k)[: state["size"]] = state[k]
        self.size = state["size"]
        self.ptr = state["ptr"] if state["capacity"] == self.capacity else self.size % self.capacity
        self.size_tensor.fill_(self.size)


# ---------------------------------------------------------------------------------------------
# Dormant neurons, Definition 1 / Eq. (5)
# ---------------------------------------------------------------------------------------------
def dormant_scores(activation: torch.Tensor) -> torch.Tensor:
    """Eq. (5): d_j = E|rho_j(x)| / (1/N_l sum_k E|rho_k(x)|), per neuron of one layer.

    `activation` is [B, H] for one layer or [N, B, H] for an ensemble (each member is its own
    layer). Returns the scores with the neuron axis last ([H] or [N, H]).
    """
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
# The pieces of Algorithm 1
# ---------------------------------------------------------------------------------------------
def random_amplitude_scaling(data: dict, low: float, high: float) -> dict:
    """Eq. (8), Line 7: s <- s * z, s' <- s' * z with one z ~ U(z_a, z_b) per transition,
    the same z for s and s'; actions, rewards and terminations untouched."""
    z = torch.empty(data["obs"].shape[0], 1, device=data["obs"].device).uniform_(low, high)
    return {**data, "obs": data["obs"] * z, "next_obs": data["next_obs"] * z}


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


# ---------------------------------------------------------------------------------------------
# ScaleAC: REDQ's losses and updates, and Shrink & Perturb
# ---------------------------------------------------------------------------------------------
class ScaleAC:
    """REDQ's actor, N critics, N target critics and temperature, plus the stored initial
    parameters theta_0 (actor) and phi_0 (critics) that Shrink & Perturb returns towards."""

    STATEFUL = ("actor", "qf", "qf_target", "q_optimizer", "actor_optimizer", "alpha_optimizer")  # state_dict's

    def __init__(self, obs_dim, act_dim, action_low, action_high, args: Args, device):
        args = resolve(args, act_dim)  # the method's settings, should the caller not have resolved them
        self.args, self.device, style = args, device, args.network_style
        self.actor = Actor(obs_dim, act_dim, args.hidden_dim, action_low, action_high, style).to(device)
        # Line 1: N critics phi_i and targets phi_bar_i <- phi_i
        critic = dict(num_critics=args.num_critics, obs_dim=obs_dim, act_dim=act_dim, hidden_dim=args.hidden_dim,
                      style=style, norm=args.critic_norm)
        self.qf = EnsembleCritic(**critic).to(device)
        self.qf_target = EnsembleCritic(**critic).to(device)
        self.qf_target.load_state_dict(self.qf.state_dict())
        self.qf_target.requires_grad_(False)
        self.log_alpha = torch.full((), math.log(args.init_temperature), device=device, requires_grad=args.autotune)
        # one Adam over the stacked critic weights: Adam is elementwise, so this equals N Adams. Fused runs
        # one kernel per step instead of a dozen passes over the weights, and --cudagraphs needs capturable;
        # neither changes what Adam computes.
        adam = dict(fused=True, capturable=args.cudagraphs)
        self.q_optimizer = torch.optim.Adam(self.qf.parameters(), lr=args.q_lr, **adam)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=args.policy_lr, **adam)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=args.alpha_lr, **adam)
        # theta_0 and phi_0 of Eq. (6)-(7): the parameters as built, kept for the whole run
        self.initial_params = {name: [p.detach().clone() for p in getattr(self, name).parameters()]
                               for name in ("actor", "qf")}

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.detach().exp()

    def critic_target(self, data: dict, members: torch.Tensor, noise=None) -> torch.Tensor:
        """Eq. (9), Line 9: y = r + gamma (1 - terminated) (min_{i in M} Qbar_i(s', a~') - beta log pi(a~'|s'))."""
        with torch.no_grad():
            next_action, next_log_prob = self.actor.sample(data["next_obs"], noise)
            # only the M drawn target critics are evaluated, not all N
            next_q = self.qf_target(data["next_obs"], next_action, members).min(dim=0).values
            soft_value = next_q - self.alpha * next_log_prob
            return data["rewards"] + self.args.gamma * (1.0 - data["terminations"]) * soft_value

    def update_critic(self, data: dict, members=None, noise=None) -> dict:
        """Lines 8-11: every critic regresses onto the same y (Eq. (10)), all N in one backward pass."""
        if members is None:
            members = sample_target_indices(self.args.num_critics, self.args.num_min_critics, self.device)  # Line 8
        target = self.critic_target(data, members, noise)  # Line 9
        q_values = self.qf(data["obs"], data["actions"])  # [N, B]
        # Eq. (10) per critic, summed over critics: each phi_i gets exactly its own gradient
        qf_loss = (q_values - target).pow(2).mean(dim=1).sum()
        self.q_optimizer.zero_grad(set_to_none=True)
        qf_loss.backward()
        self.q_optimizer.step()  # Lines 10-11
        q_values = q_values.detach()
        return {"losses/qf_loss": qf_loss.detach() / self.args.num_critics,  # the critics' mean MSE
                "losses/q_values": q_values.mean(), "losses/q_ensemble_std": q_values.std(dim=0).mean()}

    @torch.no_grad()
    def update_target(self) -> None:
        """Line 12: phi_bar_i <- rho phi_bar_i + (1 - rho) phi_i, one fused op over the stacked weights."""
        torch._foreach_lerp_(list(self.qf_target.parameters()), list(self.qf.parameters()), 1.0 - self.args.rho)

    def update_actor(self, data: dict, noise=None) -> dict:
        """Line 15, Eq. (11): ascend mean_i Q_phi_i(s, a~) - beta log pi(a~|s); then the temperature."""
        self.qf.requires_grad_(False)  # critics frozen: their weight gradients are never computed here
        action, log_prob = self.actor.sample(data["obs"], noise)
        mean_q = self.qf(data["obs"], action).mean(dim=0)
        actor_loss = (self.alpha * log_prob - mean_q).mean()
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()
        self.qf.requires_grad_(True)
        stats = {"losses/actor_loss": actor_loss.detach(), "losses/entropy": -log_prob.detach().mean()}
        if self.args.autotune:
            alpha_loss = -(self.log_alpha * (log_prob.detach() + self.args.target_entropy)).mean()
            self.alpha_optimizer.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_optimizer.step()
            stats["losses/alpha_loss"] = alpha_loss.detach()
        return stats

    def update(self, rb: "ReplayBuffer", with_actor: bool) -> dict:
        """One gradient update: Lines 6-12, and Line 15 when `with_actor` (Line 14 decides).
        Returns its losses under their TensorBoard tags."""
        data = rb.sample(self.args.batch_size)  # Line 6
        if self.args.amplitude_scaling:
            data = random_amplitude_scaling(data, self.args.ras_low, self.args.ras_high)  # Line 7, Eq. (8)
        stats = self.update_critic(data)  # Lines 8-11
        self.update_target()  # Line 12
        if with_actor:
            stats.update(self.update_actor(data))  # Line 15, Eq. (11)
        return {**stats, "losses/alpha": self.alpha}

    def shrink_perturb(self) -> None:
        """Line 19: Eq. (6) on the actor and/or Eq. (7) on the critics, towards theta_0 / phi_0."""
        keep = self.args.shrink_perturb_alpha  # the paper's alpha (self.alpha is the temperature)
        networks = self.args.shrink_perturb_networks.split("+")
        if "critic" in networks:
            shrink_perturb_(list(self.qf.parameters()), self.initial_params["qf"], keep)
            if self.args.shrink_perturb_targets == "shrink":  # phi_bar_0 = phi_0 (Line 1)
                shrink_perturb_(list(self.qf_target.parameters()), self.initial_params["qf"], keep)
        if "actor" in networks:
            shrink_perturb_(list(self.actor.parameters()), self.initial_params["actor"], keep)
        if self.args.shrink_perturb_optimizer == "reset":
            for network, optimizer in [("critic", self.q_optimizer), ("actor", self.actor_optimizer)]:
                if network in networks:
                    zero_optimizer_state_(optimizer)

    @torch.no_grad()
    def dormant(self, data: dict, tau: float) -> dict:
        """Dormant fractions of the critics (all N pooled) and the actor, and per hidden layer."""
        critic, critic_layers = dormant_ratios(self.qf.hidden_activations(data["obs"], data["actions"]), tau)
        actor, actor_layers = dormant_ratios(self.actor.hidden_activations(data["obs"]), tau)
        out = {"dormant/critic": critic, "dormant/actor": actor}
        out.update({f"dormant/critic_layer{i + 1}": v for i, v in enumerate(critic_layers)})
        out.update({f"dormant/actor_layer{i + 1}": v for i, v in enumerate(actor_layers)})
        return out

    @torch.no_grad()
    def plasticity(self, data: dict) -> dict:
        """On the dormant ratio's samples: the penultimate features' srank, effective rank and batch-mean L2
        norm, each network's weight norm, its last update's gradient norm, their ratio and its distance from
        the run's original theta_0 / phi_0 (the critics' per member, averaged over the ensemble)."""
        out = {}
        for name, features, network, members in [
                ("critic", self.qf.hidden_activations(data["obs"], data["actions"])[-1], "qf", True),
                ("actor", self.actor.hidden_activations(data["obs"])[-1], "actor", False)]:
            srank, effective = feature_ranks(features)
            out.update({f"plasticity/{name}_srank": srank.mean(), f"plasticity/{name}_effective_rank": effective.mean(),
                        f"plasticity/{name}_feature_norm": features.norm(dim=-1).mean()})
            measures = parameter_measures(list(getattr(self, network).parameters()), self.initial_params[network],
                                          members)
            out.update({f"plasticity/{name}_{key}": value for key, value in measures.items()})
        return out

    def measures(self, data: dict, tau: float) -> dict:
        """Every measurement logged at --dormant-interval and around an event: dormant/* and plasticity/*."""
        return {**self.dormant(data, tau), **self.plasticity(data)}

    def state_dict(self) -> dict:
        """All a resume needs of the agent: networks, optimizers, the temperature and theta_0 / phi_0."""
        return {**{name: getattr(self, name).state_dict() for name in self.STATEFUL},
                "log_alpha": self.log_alpha.detach().clone(), "initial_params": self.initial_params}

    @torch.no_grad()
    def load_state_dict(self, state: dict) -> None:
        for name in self.STATEFUL:
            getattr(self, name).load_state_dict(state[name])
        self.log_alpha.copy_(state["log_alpha"])
        for name, tensors in self.initial_params.items():
            torch._foreach_copy_(tensors, state["initial_params"][name])



# ---------------------------------------------------------------------------------------------
# Training: Algorithm 1
# ---------------------------------------------------------------------------------------------
@dataclass
class Progress:
    """The loop's counters: what a checkpoint keeps beside the agent, the buffer and the generators."""
    global_step: int = 0
    critic_updates: int = 0
    actor_updates: int = 0
    shrink_perturb_steps: list = field(default_factory=list)
    last_eval: float = math.nan


def train(args: Args, run_dir: Optional[str] = None) -> int:
    """Runs (or resumes) one training run (Algorithm 1). Returns 0 at its end, or the signal that
    stopped it (SIGTERM, SIGINT, SIGUSR2) once this step's checkpoint is written."""
    with Run(args, run_dir) as run:  # appendix: input checks, resume, run directory, seeds, environments, logs
        env, eval_env = run.envs
        obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
        args = resolve(args, act_dim)  # the settings of the method, the task and the suite (above)
        device = training_device(args)
        agent = ScaleAC(obs_dim, act_dim, env.action_space.low, env.action_space.high, args, device)  # Line 1
        rb = ReplayBuffer(min(args.buffer_size, args.total_timesteps), obs_dim, act_dim, device)
        action_scale, action_bias = agent.actor.action_scale.cpu().numpy(), agent.actor.action_bias.cpu().numpy()
        # the measurements draw their samples from their own generator, so measuring never changes the run
        measure_rng = torch.Generator().manual_seed(args.seed + MEASURE_SEED_OFFSET)
        progress = run.restore(Progress(), agent=agent, buffer=rb, measure_rng=measure_rng)  # on --resume
        update = make_update_step(agent, rb, args)  # agent.update, compiled or graphed with --compile / --cudagraphs

        needs_reset = True
        for global_step in range(progress.global_step + 1, args.total_timesteps + 1):  # Line 2: t = global_step
            progress.global_step = global_step
            if needs_reset:  # the env resets at the start of a step, so a checkpoint never holds a half-done one
                obs, _ = env.reset(seed=args.seed if global_step == 1 else None)
                episodic_return, episodic_length, needs_reset = 0.0, 0, False
            # Line 3: a_t ~ pi_theta(.|s_t) (uniform random during warm-up)
            action = env.action_space.sample() if global_step <= args.learning_starts else agent.actor.act(obs)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            episodic_return, episodic_length = episodic_return + float(reward), episodic_length + 1
            # Line 4: D <- D u {(s_t, a_t, r_t, s_t+1)}; s' is the real next state even at a time-limit end
            rb.add(obs, (action - action_bias) / action_scale, reward, next_obs, terminated)
            obs, needs_reset = next_obs, terminated or truncated
            if needs_reset:
                run.log({"charts/episodic_return": episodic_return, "charts/episodic_length": episodic_length},
                        global_step)

            if global_step > args.learning_starts:
                for n_rr in range(1, args.replay_ratio + 1):  # Line 5
                    with_actor = n_rr % args.policy_update_interval == 0 or n_rr == args.replay_ratio  # Line 14
                    stats = update(with_actor)  # Lines 6-12, and Line 15 with the actor
                    progress.actor_updates += int(with_actor)
                progress.critic_updates += args.replay_ratio
                run.after_updates(stats)  # appendix: a non-finite loss stops the run; losses every --log-interval

            # the measurements see the agent as trained up to step t, before an S&P that falls on it
            if args.dormant_interval and global_step % args.dormant_interval == 0:
                data = rb.sample(args.dormant_batch_size, measure_rng)
                run.log(agent.measures(data, args.dormant_tau), global_step)
            if args.eval_interval and global_step % args.eval_interval == 0:
                frames = [] if args.capture_video else None  # the first episode's, for --capture-video
                seed = args.seed + EVAL_SEED_OFFSET + global_step  # each evaluation's own episodes
                returns = evaluate(agent.actor, eval_env, args.eval_episodes, seed, frames)
                progress.last_eval = float(np.mean(returns))
                run.log({"eval/episodic_return": progress.last_eval,
                         "eval/episodic_return_std": float(np.std(returns))}, global_step, video=frames)

            if args.shrink_perturb and global_step % args.shrink_perturb_interval == 0:  # Line 18: t mod T_R = 0
                # the dormant ratio just before and after, on the same samples: the drop S&P causes
                data = rb.sample(args.dormant_batch_size, measure_rng) if args.dormant_interval else None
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


def evaluate(actor: Actor, env, num_episodes: int, seed: int, frames: Optional[list] = None) -> list:
    """Returns of `num_episodes` episodes with the policy's mean action (the first one's frames into `frames`)."""
    returns = []
    for episode in range(num_episodes):
        obs, _ = env.reset(seed=seed + episode)
        done, episodic_return = False, 0.0
        while not done:
            if frames is not None and episode == 0:
                frames.append(env.render())
            obs, reward, terminated, truncated, _ = env.step(actor.act(obs, deterministic=True))
            episodic_return += float(reward)
            done = terminated or truncated
        returns.append(episodic_return)
    return returns


# =============================================================================================
# Appendix: what the paper does not describe. Environment wrappers, input checks, checkpoint and
# resume, logging, speed (compile, CUDA graphs, CPU allocator), non-finite guards, model files.
# The definitions the scripts share are the same text in each (tests/test_shared_blocks.py).
# =============================================================================================
SCRIPT = "scaleac_state"  # checkpoints, model files and config.json name the script that wrote them


# -- Environments ------------------------------------------------------------------------------
class DMCEnv(gym.Env):
    """A DeepMind Control task as a Gymnasium env: the observation dict flattened in its spec's order,
    actions in [-1, 1] rescaled to the task's bounds; a time-limit end (discount 1) is a truncation,
    an end with discount 0 a termination."""

    def __init__(self, domain: str, task: str, seed: int):
        from dm_control import suite
        self._env = suite.load(domain, task, task_kwargs={"random": seed})
        self._camera_id = 2 if domain == "quadruped" else 0
        spec = self._env.observation_spec()
        self._obs_keys = list(spec)
        obs_dim = sum(int(np.prod(s.shape)) for s in spec.values())
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        act = self._env.action_spec()
        self._act_low, self._act_high = act.minimum.astype(np.float64), act.maximum.astype(np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, act.shape, np.float32)
        self.metadata = {"render_modes": ["rgb_array"], "render_fps": 1 / self._env.control_timestep()}  # videos

    def time_step_to_gym(self, time_step):
        """(obs, reward, terminated, truncated) of a dm_env TimeStep."""
        terminated = bool(time_step.last() and time_step.discount == 0.0)
        obs = np.concatenate([np.asarray(time_step.observation[k], dtype=np.float32).ravel() for k in self._obs_keys])
        return obs, float(time_step.reward or 0.0), terminated, bool(time_step.last() and not terminated)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.task.random.seed(seed)
        return self.time_step_to_gym(self._env.reset())[0], {}

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        action = self._act_low + (action + 1.0) * 0.5 * (self._act_high - self._act_low)
        return *self.time_step_to_gym(self._env.step(action)), {}

    def render(self):  # 480 x 480 evaluation videos
        return self._env.physics.render(height=480, width=480, camera_id=self._camera_id)


def configure_rendering(capture_video: bool) -> None:
    """EGL when frames are needed, no GL context otherwise; before dm_control's import; the user's MUJOCO_GL wins."""
    os.environ.setdefault("MUJOCO_GL", "egl" if capture_video else "disable")


def make_env(env_id: str, seed: int, capture_video: bool = False, max_episode_steps: Optional[int] = None):
    """One environment (no vector env: a single env has no autoreset step to keep out of the buffer)."""
    render_mode = "rgb_array" if capture_video else None
    task = dmc_task(env_id)
    if task is None:
        env = gym.make(env_id, render_mode=render_mode, max_episode_steps=max_episode_steps)
    else:
        env = DMCEnv(*task, seed=seed)
        env = gym.wrappers.TimeLimit(env, max_episode_steps) if max_episode_steps else env
    require(isinstance(env.action_space, gym.spaces.Box), "--env-id", "a task with a continuous (Box) action space",
            env_id)
    env.action_space.seed(seed)
    return env


# -- Input checks: one line naming the flag, before any environment or network is built --------
def dmc_tasks() -> tuple:
    """Every DeepMind Control Suite task, as (domain, task); none where dm_control cannot load (no OpenGL)."""
    try:  # dm_control loads the OpenGL backend on import
        from dm_control import suite
    except (ImportError, RuntimeError, AttributeError, OSError):
        return ()
    return suite.ALL_TASKS


def dmc_task(env_id: str) -> Optional[tuple]:
    """(domain, task) when env_id names a DeepMind Control Suite task, else None."""
    if env_id in gym.registry or "-" not in env_id:
        return None
    domain, task = env_id.split("-", 1)
    return (domain, task) if (domain, task) in dmc_tasks() else None


def check_env_id(env_id: str) -> None:
    if env_id in gym.registry or dmc_task(env_id) is not None:
        return
    require(False, "--env-id", "a Gymnasium MuJoCo id such as Hopper-v5 or Humanoid-v5, or a DeepMind Control task "
            "as domain-task such as walker-walk", env_id, known=[*gym.registry, *map("-".join, dmc_tasks())])


# CleanRL's names for what this script names as the paper does: refused with the flag to use
OTHER_SPELLINGS = {"--alpha": "the SAC temperature is --init-temperature (fixed with --no-autotune: CleanRL's "
                              "--alpha 0.2 --no-autotune is --init-temperature 0.2 --no-autotune); the paper's "
                              "alpha, Shrink & Perturb's share kept, is --shrink-perturb-alpha",
                   "--tau": "the target step is the paper's rho (Line 12), target <- rho * target + (1 - rho) * "
                            "online (CleanRL's --tau 0.005 is --rho 0.995)"}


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
    ("an integer >= 1", lambda v: v >= 1, ["replay_ratio", "policy_update_interval",
                                           "shrink_perturb_interval", "total_timesteps", "batch_size", "buffer_size",
                                           "hidden_dim", "eval_episodes", "log_interval", "max_episode_steps"]),
    ("an integer >= 0", lambda v: v >= 0, ["learning_starts", "eval_interval", "dormant_interval",
                                           "checkpoint_interval", "num_threads"]),
    ("> 0", lambda v: v > 0, ["q_lr", "policy_lr", "alpha_lr", "init_temperature"]),
    ("in [0, 1]", lambda v: 0 <= v <= 1, ["gamma", "rho", "shrink_perturb_alpha"]),
    ("in [0, 1)", lambda v: 0 <= v < 1, ["dormant_tau"]),
    (">= 0", lambda v: v >= 0, ["ras_low"]),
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
    """A FlagError naming the flag for any bad input; returns the Args with the suite defaults resolved."""
    check_flag_rules(args, FLAG_RULES)
    name = args.run_name
    require(name is None or (name not in ("", ".", "..") and "/" not in name and os.sep not in name), "--run-name",
            "a directory name without '/'", name)
    require(not args.cudagraphs or (args.cuda and torch.cuda.is_available()), "--cudagraphs",
            "used with a CUDA device (--cuda and torch.cuda.is_available())", args.cudagraphs)
    require(not args.track or wandb_installed(), "--track", "used with wandb installed (in this checkout: "
            "pip install -e '.[track]'; else pip install wandb)", args.track)
    require(1 <= args.num_min_critics <= args.num_critics, "--num-min-critics",
            f"an integer in [1, --num-critics = {args.num_critics}]", args.num_min_critics)
    require(args.ras_low <= args.ras_high, "--ras-low", f"<= --ras-high = {args.ras_high}", args.ras_low)
    check_env_id(args.env_id)
    resolved = resolve(args)  # what the flags mean together, every setting but the entropy target resolved
    require(resolved.learning_starts < resolved.total_timesteps, "--learning-starts",
            f"smaller than --total-timesteps ({resolved.total_timesteps}), or no update is ever made",
            resolved.learning_starts)
    capacity = min(args.buffer_size, resolved.total_timesteps)
    require(args.batch_size <= capacity, "--batch-size",
            f"at most the replay capacity, min(--buffer-size, --total-timesteps) = {capacity}", args.batch_size)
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
        self.envs = (make_env(args.env_id, args.seed, max_episode_steps=args.max_episode_steps),
                     make_env(args.env_id, args.seed + EVAL_SEED_OFFSET, args.capture_video, args.max_episode_steps))
        # the settings train() resolves (for the logs, the checks, the bar), and the flags as given (config.json)
        act_dim = self.envs[0].action_space.shape[0]
        self.flags, self.args = args, resolve(args, act_dim)
        if self.checkpoint:  # the settings its run used (before they were kept: its flags resolved as today's)
            check_resume_flags(self.args, self.checkpoint, self.checkpoint.get("settings") or old_settings(
                self.checkpoint, vars(resolve(Args(**checkpoint_flags(self.checkpoint)), act_dim))))
        self.last_save = self.checkpoint["run"]["global_step"] if self.checkpoint else None
        self.best_eval = self.checkpoint.get("best_eval", -math.inf) if self.checkpoint else -math.inf  # best.model's
        self.stop, self.sps_origin, self.last_episode_line = 0, None, -math.inf
        # the logs: TensorBoard (W&B with --track), config.json, and a bar on a terminal or else console lines
        from torch.utils.tensorboard import SummaryWriter
        defaults_used = {"suite": "mujoco" if dmc_task(self.args.env_id) is None else "dmc",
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
        ran = {"wandb_id": self.wandb_id, "replay_capacity": min(self.args.buffer_size, self.args.total_timesteps),
               **machine(self.device)}
        write_config(self.dir, self.flags, defaults_used, self.last_save, ran)
        if self.last_save is None:  # the hyperparameters with the suite defaults actually used
            table = {**vars(self.flags), **{f"resolved_{k}": v for k, v in defaults_used.items()}}
            self.writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" +
                                 "\n".join(f"|{key}|{value}|" for key, value in table.items()))
        self.bar = tqdm(initial=self.last_save or 0, total=self.args.total_timesteps, unit="step", dynamic_ncols=True,
                        file=sys.stdout, disable=None if self.args.progress_bar else True)  # None: on a terminal only
        self.lines, self.started = bool(self.bar.disable), time.time()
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
        """Scalars under their tags at env step `step`; console lines for episodes (one per PRINT_INTERVAL_S)
        and evaluations; --capture-video's frames as videos/{run_name}/eval_{step}.mp4 (to W&B with --track);
        with --save-model, best.model at an evaluation that beats every one before."""
        for tag, value in values.items():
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

    def after_updates(self, stats: dict) -> None:
        """After an env step's updates: a non-finite loss stops the run (one host sync per env step), the
        first learning step starts the SPS clock (the warm-up's random steps are a thousand times faster),
        and every --log-interval env steps the losses are logged with SPS and the update counts."""
        progress, step = self.progress, self.progress.global_step
        self.sps_origin = self.sps_origin or (time.time(), step - 1)
        if not bool(torch.stack([torch.isfinite(v).all() for v in stats.values()]).all()):
            bad = [tag for tag, value in stats.items() if not torch.isfinite(value).all()]
            kept = f"the last good checkpoint {self.path} is kept" if os.path.exists(self.path) else "no checkpoint yet"
            raise NonFiniteError(f"non-finite {', '.join(bad)} at env step {step} (after {progress.critic_updates} "
                                 f"gradient updates); non-finite values in: "
                                 f"{', '.join(non_finite(self.state['agent'].state_dict())) or 'none'}; {kept}")
        if step % self.args.log_interval == 0:  # on CUDA with the GPU's peak memory: what a run needs of a GPU
            peak = {"charts/gpu_peak_memory_gib": torch.cuda.max_memory_allocated(self.device) / 2**30} \
                if self.device.type == "cuda" else {}
            self.log({**stats, **peak, "charts/SPS": self.sps(step), "charts/gradient_updates": progress.critic_updates,
                      "charts/actor_updates": progress.actor_updates}, step)

    def end_step(self, episode_done: bool) -> int:
        """The end of an env step: the bar moves on, and a checkpoint is written on a stop signal or when due
        (at the first episode end past each --checkpoint-interval multiple). Returns the signal, or 0."""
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
            raise NonFiniteError(f"non-finite values in: {', '.join(bad)} at env step {step}; "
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
        save_checkpoint({"script": SCRIPT, "format": CHECKPOINT_FORMAT, "args": vars(self.flags), **saved,
                         "rng": rng, "run": asdict(self.progress), "wandb_id": self.wandb_id,
                         "best_eval": self.best_eval, "settings": vars(self.args)}, self.path)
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
def make_update_step(agent, rb: ReplayBuffer, args: Args):
    """`update(with_actor)`: agent.update (Lines 6-15) on `rb`, each of its two forms one function of no
    arguments, so that it can be compiled or captured as a CUDA graph whole; plain without the flags."""
    steps = {}
    for with_actor in (False, True):
        def update_step(with_actor=with_actor) -> dict:
            return agent.update(rb, with_actor)

        update_step = torch.compile(update_step) if args.compile else update_step
        steps[with_actor] = CudaGraphed(update_step) if args.cudagraphs else update_step

    def update(with_actor: bool) -> dict:
        return steps[with_actor]()

    update.steps = steps  # each form's own function (the tests reach a CUDA graph's eager fn there)
    return update


class CudaGraphed:
    """`fn` eagerly for its first `warmup` calls (on a side stream, as capture requires), then recorded
    once as a CUDA graph and replayed: one launch per update, no host sync inside. The graph reads fixed
    tensors (replay storage, parameters, optimizer state) that later code changes in place only."""

    def __init__(self, fn, warmup: int = 3):
        self.fn, self.warmup, self.calls, self.graph, self.out = fn, warmup, 0, None, None

    def __call__(self) -> dict:
        self.calls += 1
        if self.calls <= self.warmup:
            stream = torch.cuda.Stream()
            stream.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(stream):
                out = self.fn()
            torch.cuda.current_stream().wait_stream(stream)
            return out
        if self.graph is None:
            self.graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(self.graph):
                self.out = self.fn()
        self.graph.replay()
        return self.out


def keep_freed_cpu_memory() -> None:
    """CPU speed, nothing computed changes: glibc hands freed blocks back to the OS above adaptive
    thresholds, so every update would page-fault its activations in afresh (docs/benchmarks.md);
    fixed thresholds keep blocks under 32 MB for reuse. Linux/glibc only."""
    m_trim_threshold, m_mmap_threshold = -1, -3  # mallopt's parameter numbers in <malloc.h>
    with suppress(OSError):  # not glibc: nothing to set
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(m_mmap_threshold, 32 * 2**20)  # the largest value glibc accepts
        libc.mallopt(m_trim_threshold, 2**30)


# -- Videos, model files (--save-model; docs/checkpoints.md loads one) and evaluating them -----
def write_video(frames: list, path: str, fps: float) -> None:
    """Frames (H x W x 3, uint8) as an mp4 playing at `fps`: the env's own rate (its `render_fps`)."""
    from moviepy import ImageSequenceClip
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    ImageSequenceClip(frames, fps=fps).write_videofile(path, logger=None)


def write_model_file(agent, args: Args, path: str, evaluation: Optional[dict] = None) -> None:
    """The actor and critics alone (no buffer, no optimizer), with the run's Args (every default resolved), its
    commit and versions, and for best.model the `evaluation` that chose it (its step and return): small, for
    `evaluate` (below), a video or your own code (docs/checkpoints.md)."""
    obs_dim, act_dim = agent.actor.fc1.in_features, agent.actor.fc_mean.out_features
    save_checkpoint({"script": SCRIPT, "format": CHECKPOINT_FORMAT, "args": vars(args), "commit": git_commit(),
                     "evaluation": evaluation, "torch": str(torch.__version__),
                     **machine(agent.actor.fc1.weight.device), "obs_dim": obs_dim,
                     "act_dim": act_dim, "hidden_dim": args.hidden_dim, "num_critics": agent.qf.num_critics,
                     "env_id": args.env_id, "network_style": agent.actor.style,
                     "actor": agent.actor.state_dict(), "qf": agent.qf.state_dict()}, path)


@dataclass
class EvaluateArgs:
    """A saved actor's returns: `python <script>.py evaluate PATH`, its mean action on its run's task."""
    path: tyro.conf.Positional[str]
    """a --save-model file ({exp_name}.model), a checkpoint.pt, or the run directory holding one"""
    episodes: int = 10
    """evaluation episodes"""
    seed: int = 0
    """the episodes' seeds: seed, seed + 1, ..."""
    capture_video: bool = False
    """also write the first episode to videos/evaluate/{run directory}__{file name}.mp4, at the env's rate"""


def evaluate_saved(opts: EvaluateArgs) -> list:
    """The actor rebuilt from the Args the file keeps (a checkpoint's flags resolved as its run's were), run
    for --episodes with its mean action; prints the returns as one JSON line and returns them."""
    require(opts.episodes >= 1, "--episodes", "an integer >= 1", opts.episodes)
    saved = load_checkpoint(opts.path, SCRIPT, "cpu", flag="PATH")  # a model file or a checkpoint: same checks
    args = resolve(Args(**checkpoint_flags(saved)))
    configure_rendering(opts.capture_video)
    env = make_env(args.env_id, opts.seed, opts.capture_video, args.max_episode_steps)
    low, high = env.action_space.low, env.action_space.high
    actor = Actor(env.observation_space.shape[0], len(low), args.hidden_dim, low, high, args.network_style)
    actor.load_state_dict(saved["agent"]["actor"] if "agent" in saved else saved["actor"])
    frames = [] if opts.capture_video else None
    returns = evaluate(actor, env, opts.episodes, opts.seed, frames)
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
        if sys.argv[1:2] == ["evaluate"]:  # a saved actor's returns (EvaluateArgs), not a training run
            evaluate_saved(tyro.cli(EvaluateArgs, args=sys.argv[2:], prog=f"{SCRIPT}.py evaluate"))
            sys.exit(0)
        stopped_by = train(parse_args(sys.argv[1:]))
    except (FlagError, CheckpointError, NonFiniteError) as error:  # ours: one line (others: a traceback)
        sys.exit(f"error: {error}")
    sys.exit(128 + stopped_by if stopped_by else 0)  # a stop signal: its checkpoint is written
