"""Issue 46: plasticity measures beside the dormant ratio (feature rank and norm, weight and gradient
norms, the distance from theta_0), each against an independent float64 NumPy computation on known
inputs, and --critic-norm layer (RLPD's LayerNorm critics) with Shrink & Perturb on its parameters."""
import dataclasses

import numpy as np
import pytest
import torch

import sac_rr
import scaleac_state as sa
from conftest import fill_state_buffer, read_scalars, trained

MODULES = {"sac_rr": sac_rr, "scaleac_state": sa}


def features_of_rank(k: int, batch: int = 256, width: int = 128, scale: float = 3.0, seed: int = 0) -> np.ndarray:
    """A [batch, width] matrix with k equal nonzero singular values (scale) and the rest 0."""
    rng = np.random.default_rng(seed)
    left, _ = np.linalg.qr(rng.standard_normal((batch, k)))
    right, _ = np.linalg.qr(rng.standard_normal((width, k)))
    return scale * left @ right.T


def numpy_ranks(features: np.ndarray, delta: float = 0.01) -> tuple:
    sigma = np.linalg.svd(features, compute_uv=False)
    share = sigma / sigma.sum()
    srank = int(np.searchsorted(np.cumsum(share), 1 - delta) + 1)  # the first k whose partial sum reaches 1 - delta
    nonzero = share[share > 0]
    return srank, float(np.exp(-(nonzero * np.log(nonzero)).sum()))


@pytest.mark.parametrize("module", list(MODULES.values()), ids=list(MODULES))
@pytest.mark.parametrize("k", [1, 7, 40, 99])
def test_srank_and_effective_rank_of_k_equal_singular_values_are_k(module, k):
    srank, effective = module.feature_ranks(torch.tensor(features_of_rank(k), dtype=torch.float32))
    assert int(srank) == k and float(effective) == pytest.approx(k, rel=1e-4)


@pytest.mark.parametrize("module", list(MODULES.values()), ids=list(MODULES))
def test_ranks_match_numpy_per_member_and_a_silent_layer_has_rank_0(module):
    rng = np.random.default_rng(1)
    members = np.stack([np.maximum(rng.standard_normal((64, 32)) @ np.diag(rng.exponential(1.0, 32)), 0)
                        for _ in range(3)])  # ReLU features with a spread of singular values
    srank, effective = module.feature_ranks(torch.tensor(members))
    for i in range(3):
        expected = numpy_ranks(members[i])
        assert (int(srank[i]), float(effective[i])) == (expected[0], pytest.approx(expected[1], rel=1e-9))
    assert [float(v) for v in module.feature_ranks(torch.zeros(16, 8))] == [0.0, 0.0]


@pytest.mark.parametrize("module", list(MODULES.values()), ids=list(MODULES))
def test_parameter_measures_match_numpy_per_member(module):
    torch.manual_seed(0)
    params = [torch.randn(3, 4, 5), torch.randn(3, 1, 5)]
    initial = [torch.randn(3, 4, 5), torch.randn(3, 1, 5)]
    for p in params:
        p.grad = torch.randn_like(p)
    out = module.parameter_measures(params, initial, members=True)
    rows = lambda ts: np.concatenate([t.numpy().reshape(3, -1) for t in ts], axis=1)  # noqa: E731
    weight = np.linalg.norm(rows(params), axis=1)
    distance = np.linalg.norm(rows(params) - rows(initial), axis=1)
    grad = np.linalg.norm(rows([p.grad for p in params]), axis=1)
    assert float(out["weight_norm"]) == pytest.approx(weight.mean(), rel=1e-6)
    assert float(out["distance_to_init"]) == pytest.approx(distance.mean(), rel=1e-6)
    assert float(out["relative_distance_to_init"]) == pytest.approx(
        (distance / np.linalg.norm(rows(initial), axis=1)).mean(), rel=1e-6)
    assert float(out["grad_norm"]) == pytest.approx(grad.mean(), rel=1e-6)
    assert float(out["grad_to_weight_norm"]) == pytest.approx((grad / weight).mean(), rel=1e-6)
    whole = module.parameter_measures(params, initial, members=False)  # one network: every entry at once
    assert float(whole["weight_norm"]) == pytest.approx(np.linalg.norm(rows(params)), rel=1e-6)
    for p in params:
        p.grad = None
    assert "grad_norm" not in module.parameter_measures(params, initial, members=True)  # before any update


def trained_agent(module, **overrides):
    obs_dim, act_dim = 5, 2
    args = module.resolve(module.Args(env_id="Hopper-v5", hidden_dim=32, batch_size=32, **overrides), act_dim)
    make = module.ScaleAC if module is sa else module.SAC
    torch.manual_seed(0)
    agent = make(obs_dim, act_dim, -np.ones(act_dim), np.ones(act_dim), args, torch.device("cpu"))
    rb = fill_state_buffer(module.ReplayBuffer(300, obs_dim, act_dim, torch.device("cpu")), 300, obs_dim, act_dim)
    for i in range(40):
        agent.update(rb, with_actor=i % 2 == 1)
    return agent, rb


@pytest.mark.parametrize("norm", ["none", "layer"])
def test_shrink_perturb_scales_the_distance_to_theta_0_by_alpha(norm):
    """Eq. (6)-(7) in the measure: right after S&P each network it touches is alpha times as far from theta_0
    as just before (to 1e-6), the actor (untouched on MuJoCo) as far as before."""
    agent, rb = trained_agent(sa, num_critics=3, critic_norm=norm)
    data = rb.sample(256, torch.Generator().manual_seed(0))
    before = agent.plasticity(data)
    agent.shrink_perturb()
    after = agent.plasticity(data)
    alpha = agent.args.shrink_perturb_alpha
    assert float(after["plasticity/critic_distance_to_init"]) == pytest.approx(
        alpha * float(before["plasticity/critic_distance_to_init"]), rel=1e-6)
    assert float(after["plasticity/actor_distance_to_init"]) == float(before["plasticity/actor_distance_to_init"])
    assert {"plasticity/critic_srank", "plasticity/actor_effective_rank", "plasticity/critic_feature_norm",
            "plasticity/critic_grad_norm", "plasticity/actor_grad_to_weight_norm"} <= set(after)


def test_an_sr_sac_reset_returns_the_distance_to_0():
    agent, rb = trained_agent(sac_rr)
    data = rb.sample(256, torch.Generator().manual_seed(0))
    assert float(agent.plasticity(data)["plasticity/critic_distance_to_init"]) > 0
    agent.reset()  # back to the run's original theta_0, which the distance is measured from
    after = agent.plasticity(data)
    assert float(after["plasticity/critic_distance_to_init"]) == 0 == float(after["plasticity/actor_distance_to_init"])


@pytest.mark.parametrize("module", list(MODULES.values()), ids=list(MODULES))
def test_layer_norm_critics_normalise_each_member_and_sp_moves_their_parameters(module):
    """--critic-norm layer: per member, a hidden layer's output before its scale and bias has mean 0 and
    variance 1 over features, the scale and bias are each member's own, and S&P (ScaleAC) interpolates them
    towards their theta_0 by Eq. (6)-(7); a reset (SR-SAC) restores them."""
    agent, rb = trained_agent(module, critic_norm="layer", **({"num_critics": 3} if module is sa else {}))
    critic = agent.qf
    data = rb.sample(64, torch.Generator().manual_seed(0))
    x = torch.cat([data["obs"], data["actions"]], -1).expand(critic.num_critics, -1, -1)
    for layer, norm in [(critic.fc1, critic.norm1)]:
        pre = layer(x)
        standard = (pre - pre.mean(-1, keepdim=True)) / torch.sqrt(pre.var(-1, unbiased=False, keepdim=True) + 1e-6)
        torch.testing.assert_close(norm(pre), standard * norm.weight + norm.bias)
        assert standard.mean(-1).abs().max() < 1e-5 and (standard.var(-1, unbiased=False) - 1).abs().max() < 1e-3
    assert critic.norm1.weight.shape == (critic.num_critics, 1, agent.args.hidden_dim)
    assert not torch.equal(critic.norm1.weight[0], critic.norm1.weight[1])  # trained apart: each member's own
    h1 = torch.relu(critic.norm1(critic.fc1(x)))
    torch.testing.assert_close(critic.hidden_activations(data["obs"], data["actions"])[0], h1)
    initial = dict(zip([n for n, _ in critic.named_parameters()], agent.initial_params["qf"]))
    before = {n: p.detach().clone() for n, p in critic.named_parameters()}
    if module is sa:
        agent.shrink_perturb()
        for name in ("norm1.weight", "norm1.bias", "norm2.weight", "norm2.bias"):
            alpha = agent.args.shrink_perturb_alpha
            torch.testing.assert_close(dict(critic.named_parameters())[name],
                                       alpha * before[name] + (1 - alpha) * initial[name])
    else:
        agent.reset()
        assert torch.equal(critic.norm1.weight, torch.ones_like(critic.norm1.weight))


def test_critic_norm_none_is_the_plain_critic_and_layer_adds_only_the_norms():
    torch.manual_seed(0)
    plain = sa.EnsembleCritic(3, 5, 2, 16)
    torch.manual_seed(0)
    normed = sa.EnsembleCritic(3, 5, 2, 16, norm="layer")
    assert [n for n, _ in plain.named_parameters()] == ["fc1.weight", "fc1.bias", "fc2.weight", "fc2.bias",
                                                        "fc3.weight", "fc3.bias"]
    for (name, p), q in zip(plain.named_parameters(), list(normed.parameters())[:6]):
        assert torch.equal(p, q), name  # the same initialisation draws
    assert sorted(set(dict(normed.named_parameters())) - set(dict(plain.named_parameters()))) == [
        "norm1.bias", "norm1.weight", "norm2.bias", "norm2.weight"]


@pytest.mark.parametrize("module", list(MODULES.values()), ids=list(MODULES))
def test_measuring_every_step_logs_the_same_training_scalars(module, tmp_path):
    """The measures use the dormant ratio's own generator and no randomness of their own: a run measured at
    every env step logs every training scalar (losses, returns, evaluations) as a run never measured, bit for
    bit, and logs the plasticity tags."""
    values = dict(env_id="Hopper-v5", total_timesteps=230, learning_starts=200, batch_size=16, hidden_dim=16,
                  replay_ratio=2, eval_interval=115, eval_episodes=1, progress_bar=False, log_interval=5,
                  max_episode_steps=30, **({"num_critics": 3, "shrink_perturb_interval": 210} if module is sa else
                                           {"reset_interval": 10, "reset_check_interval": 210}))
    measured = read_scalars(trained(module, module.Args(**values, dormant_interval=1), str(tmp_path / "a"))["run_dir"])
    quiet = read_scalars(trained(module, module.Args(**values, dormant_interval=0), str(tmp_path / "b"))["run_dir"])
    training = [tag for tag in quiet if tag.startswith(("losses/", "charts/episodic", "eval/"))]
    assert len(training) >= 5
    for tag in training:
        assert measured[tag] == quiet[tag], tag
    assert len(measured["plasticity/critic_srank"]) >= 200 and "plasticity/critic_srank" not in quiet
    event = "shrink_perturb" if module is sa else "reset"
    assert f"plasticity/critic_distance_to_init_after_{event}" in measured


def test_the_pixel_agent_measures_its_networks_and_sp_scales_their_distance(rendering):
    """The pixel script's measures: ranks of the heads' and the actor's penultimate features (bounded by the
    sample, 256 here of 32-wide heads: by the width), each network's norms and distance; after S&P on encoder,
    critic and actor each is alpha times as far from theta_0 as before."""
    import scaleac_pixel as px
    from conftest import fill_pixel_buffer

    torch.manual_seed(0)
    args = px.resolve(px.Args(env_id="cartpole-swingup", num_critics=3, hidden_dim=32, feature_dim=16, batch_size=8))
    agent = px.VisualScaleAC((9, 32, 32), 2, args, torch.device("cpu"))
    rb = fill_pixel_buffer(px.FrameReplayBuffer(200, (3, 32, 32), 2, 3, args.n_step, args.gamma, "cpu"), act_dim=2)
    for _ in range(4):
        agent.update(rb, with_actor=True)
    data = rb.sample(64, torch.Generator().manual_seed(0))
    before = agent.plasticity(data)
    assert 1 <= float(before["plasticity/critic_srank"]) <= 32 and float(before["plasticity/critic_grad_norm"]) > 0
    agent.shrink_perturb()
    after = agent.plasticity(data)
    for name in ("encoder", "critic", "actor"):
        assert float(after[f"plasticity/{name}_distance_to_init"]) == pytest.approx(
            0.8 * float(before[f"plasticity/{name}_distance_to_init"]), rel=1e-6), name


# -- the small study (benchmark/critic_norm_small.py, on the frozen-buffer demo) ---------------------
def demo_modules():
    import os
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmark"))
    import critic_norm_small
    import shrink_perturb_small

    return shrink_perturb_small, critic_norm_small


def test_the_studys_td_error_is_the_critic_loss_training_computes_on_the_same_data():
    """demo.td_error: the critics' mean squared error against Eq. (9)'s target with all N target critics and a
    fixed noise, which is what update_critic's losses/qf_loss reads before its step with those members and
    that noise; and a second reading of an unchanged agent gives the same value (the noise is fixed)."""
    demo, _ = demo_modules()
    agent, rb = trained_agent(sa, num_critics=2, num_min_critics=2)
    data = rb.sample(64, torch.Generator().manual_seed(3))
    td = demo.td_error(agent, data)
    assert td == demo.td_error(agent, data)
    noise = torch.randn(data["actions"].shape, generator=torch.Generator().manual_seed(demo.TD_NOISE_SEED))
    stats = agent.update_critic(data, members=torch.arange(2), noise=noise)
    assert float(stats["losses/qf_loss"]) == pytest.approx(td, rel=1e-5)
    assert demo.td_error(agent, data) != td  # the step moved the critics


def test_held_out_transitions_come_from_episodes_the_replay_never_holds(tmp_path):
    demo, _ = demo_modules()
    env = sa.make_env("InvertedPendulum-v5", 0)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    args = sa.resolve(sa.Args(env_id="InvertedPendulum-v5", hidden_dim=16, num_critics=2), act_dim)
    agent = sa.ScaleAC(obs_dim, act_dim, env.action_space.low, env.action_space.high, args, torch.device("cpu"))
    torch.manual_seed(5)  # the actions are sampled from the policy with torch's generator, as in training
    held_out = demo.held_out_transitions(agent, seed=1)
    assert held_out["obs"].shape == (demo.HELD_OUT_STEPS, obs_dim) and held_out["actions"].abs().max() <= 1
    torch.manual_seed(5)
    again = demo.held_out_transitions(agent, seed=1)  # its own env seed: a seeded run draws the same ones
    torch.testing.assert_close(held_out["next_obs"], again["next_obs"])
    going_on = held_out["terminations"][:-1] == 0  # within an episode s_{t+1} is the last step's s'
    torch.testing.assert_close(held_out["obs"][1:][going_on], held_out["next_obs"][:-1][going_on], rtol=0, atol=0)
    assert held_out["terminations"].sum() > 0  # an untrained policy drops the pole: several episodes


def test_the_small_study_runs_every_cell_resumes_and_reports_each_measure(tmp_path):
    """A tiny run of the whole study: one JSON line per (replay ratio, critic norm, seed), a second command
    skips them, the tables hold each cell of the 2 x 2 at each ratio, and Eq. (7) shows in the results: right
    after the event the critics' distance to phi_0 is alpha times the one before, and without it unchanged."""
    import json
    import os
    import subprocess
    import sys

    _, study = demo_modules()
    results = tmp_path / "study.jsonl"
    command = [sys.executable, os.path.join(os.path.dirname(study.__file__), "critic_norm_small.py"), "--steps", "1020",
               "--replay-ratios", "2", "1", "--after-updates", "2", "--every", "2", "--seeds", "1",
               "--workers", "2", "--results", str(results)]
    first = subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert first.returncode == 0, first.stderr[-2000:]
    lines = [json.loads(line) for line in results.read_text().splitlines()]
    assert sorted(r["key"] for r in lines) == sorted(f"steps1020-rr{rr}-{norm}-seed1" for rr in (2, 1)
                                                     for norm in ("none", "layer"))
    second = subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert second.returncode == 0 and len(results.read_text().splitlines()) == 4 and "done" not in second.stderr
    assert second.stdout == first.stdout
    for key, name, _ in study.REPORTED:
        table = first.stdout.split(name + ":", 1)[1].split("\n\n", 1)[0]
        assert all(f"| {rr} | {label} | {event} |" in table for rr in (2, 1) for label in ("plain", "LayerNorm")
                   for event in ("S&P", "no event")), key
    for r in lines:
        sp, none = r["alphas"][str(study.SHRINK_PERTURB_ALPHA)], r["alphas"]["1.0"]
        assert sp["right after"]["critic_distance_to_init"] == pytest.approx(
            study.SHRINK_PERTURB_ALPHA * sp["before"]["critic_distance_to_init"], rel=1e-6)
        assert none["right after"] == none["before"]
        assert {"held_out_td_error", "train_td_error", "critic_grad_to_weight_norm", "actor_srank"} <= set(sp["2"])
