"""A fused group of agents computes what the same agents compute separately (same seeds)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from avtd_dist.agent import NUM_CRITICS, SACGroup
from avtd_dist.config import ExperimentConfig, SACConfig
from avtd_dist.learner import Learner
from avtd_dist.replay import ReplayBuffer
from avtd_dist.specs import parse_agent_spec
from avtd_dist.types import Batch

OBS, ACT, B = 5, 2, 16
CONFIG = SACConfig(hidden_dims=(32, 32), batch_size=B)
# Every regularizer, mixed so that members of one kind are not contiguous (LN, none, LN, …).
MIXED = ["ln+wd0.01", "wd0.01", "droq0.03", "sn", "ln", "fn", "do0.1", "none", "sn+fn+ln", "droq0.2+wd0.001"]
TOL = 1e-5


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def group(names: list[str], seeds: list[int]) -> SACGroup:
    return SACGroup([parse_agent_spec(n) for n in names], OBS, ACT, CONFIG, seeds)


def batches(k: int, n: int, seed: int = 0) -> list[Batch]:
    g = torch.Generator().manual_seed(seed)
    return [Batch(torch.randn(k, B, OBS, generator=g), torch.rand(k, B, ACT, generator=g) * 2 - 1,
                  torch.randn(k, B, generator=g), torch.randn(k, B, OBS, generator=g),
                  (torch.rand(k, B, generator=g) < 0.2).float()) for _ in range(n)]


def member_params(g: SACGroup, m: int) -> dict[str, torch.Tensor]:
    """Agent m's parameters and buffers, sliced out of the stacked tensors."""
    out = {}
    for prefix, net, per in (("actor", g.actor, 1), ("critic", g.critic, NUM_CRITICS),
                             ("target", g.target_critic, NUM_CRITICS)):
        for name, t in [*net.named_parameters(), *net.named_buffers()]:
            if ("ln_" in name or "sn_" in name) and not _uses(g, m, name):
                continue  # LN/SN state of a member that does not use it is inert.
            if t.is_floating_point() and t.dim() and t.shape[0] == net.members:
                out[f"{prefix}.{name}"] = t.detach()[m * per : (m + 1) * per]
    out["log_alpha"] = g.log_alpha.detach()[m : m + 1]
    return out


def _uses(g: SACGroup, m: int, name: str) -> bool:
    spec = g.specs[m]
    return spec.layer_norm if "ln_" in name else spec.spectral_norm


def assert_same_agent(fused: SACGroup, m: int, alone: SACGroup) -> None:
    a, b = member_params(fused, m), member_params(alone, 0)
    assert set(a) == set(b), (set(a) ^ set(b))
    for name in a:
        diff = (a[name] - b[name]).abs().max().item()
        assert diff <= TOL, f"agent {fused.names[m]}: {name} differs by {diff}"


def test_fused_group_matches_separate_agents_with_every_regularizer_and_a_reset() -> None:
    k = len(MIXED)
    fused = group(MIXED, list(range(10, 10 + k)))
    alone = [group([n], [10 + i]) for i, n in enumerate(MIXED)]
    start = {n: p.clone() for n, p in member_params(fused, 0).items()}
    for t, b in enumerate(batches(k, 8)):
        actor = t % 3 != 1  # Mix critic-only and full updates.
        fused.update(b, actor)
        for i, a in enumerate(alone):
            a.update(Batch(*(x[i : i + 1] for x in b)), actor)
        if t == 4:  # Reset one member mid-run: its optimizer steps now differ from the others'.
            fused.reset_member(3)
            alone[3].reset_member(0)
    for i, a in enumerate(alone):
        assert_same_agent(fused, i, a)
    # The comparison is not vacuous: training moved the weights.
    moved = member_params(fused, 0)
    assert any((moved[n] - start[n]).abs().max() > 1e-4 for n in start)
    # Diagnostics agree too (dropout off and on; the a′ noise comes from per-agent streams).
    probe = batches(1, 1, seed=99)[0]
    shared = Batch(*(x[0] for x in probe))
    for dropout in (False, True):
        td = fused.td_error(shared, dropout)
        for i, a in enumerate(alone):
            assert td[i].item() == pytest.approx(a.td_error(shared, dropout)[0].item(), rel=1e-4, abs=1e-6)


def test_agents_without_dropout_draw_no_masks_in_a_group_with_dropout() -> None:
    # If an LN agent's generator were consumed by (no-op) dropout masks in the group, its a′ noise
    # would differ from the LN agent run alone.
    fused, alone = group(["ln", "droq0.5"], [1, 2]), group(["ln"], [1])
    for b in batches(2, 3):
        fused.update(b, True)
        alone.update(Batch(*(x[:1] for x in b)), True)
    assert fused.generators[0].get_state().equal(alone.generators[0].get_state())
    assert_same_agent(fused, 0, alone)


def test_dropout_masks_differ_between_agents_and_updates() -> None:
    critic = group(["do0.5", "do0.5"], [1, 1]).critic  # Same init seed for both agents.
    obs, act = torch.ones(critic.members, 64, OBS), torch.ones(critic.members, 64, ACT)
    gens = [torch.Generator().manual_seed(1), torch.Generator().manual_seed(2)]
    n1 = critic.draw_noise(64, gens, torch.device("cpu"))
    n2 = critic.draw_noise(64, gens, torch.device("cpu"))
    q1, q2 = critic(obs, act, n1), critic(obs, act, n2)
    assert not torch.equal(q1[0], q1[2])  # Different agents' generators → different masks.
    assert not torch.equal(q1, q2)  # The streams advance between calls.
    assert torch.equal(critic(obs, act, n1), q1)  # The same noise: the same function.
    # The hooks see uniforms on [0, 1) in steps of 2⁻¹⁶: at rate 0.5 about half the units drop.
    uniforms = n1[0][0]
    assert uniforms is not None
    assert uniforms.min() >= 0 and uniforms.max() < 1
    frac = (uniforms < 0.5).float().mean().item()
    assert 0.45 < frac < 0.55, frac


@pytest.mark.parametrize("per_learner", [1, 2, 5])
def test_any_grouping_of_learners_trains_the_same_agents(per_learner: int) -> None:
    cfg = ExperimentConfig(env="Pendulum-v1", agents=("ln+wd0.01", "ln", "wd0.01", "droq0.03", "droq0.01"),
                           sac=CONFIG, seed=3)
    rng = np.random.default_rng(0)
    n = 300
    buf = ReplayBuffer(OBS, ACT, n)
    buf.add_many({"obs": rng.standard_normal((n, OBS), np.float32),
                  "action": rng.uniform(-1, 1, (n, ACT)).astype(np.float32),
                  "reward": rng.standard_normal(n, np.float32), "next_obs": rng.standard_normal((n, OBS), np.float32),
                  "terminated": (rng.random(n) < 0.1).astype(np.float32), "truncated": np.zeros(n, np.float32),
                  "episode": np.zeros(n, np.int64)})
    one = Learner(cfg, range(5), OBS, ACT)
    split = [Learner(cfg, range(i, min(5, i + per_learner)), OBS, ACT) for i in range(0, 5, per_learner)]
    one.update(buf, 6)
    for lr in split:
        lr.update(buf, 6)
    for lr in split:
        for m, index in enumerate(lr.indices):
            assert_same_agent(one.group, index, _single(lr.group, m))


def _single(g: SACGroup, m: int) -> SACGroup:
    """A view of member m of a group as a one-agent group (for the comparison helper)."""
    view = group([g.names[m]], [0])
    state = {name: t for name, t in member_params(g, m).items()}
    for name, t in member_params(view, 0).items():
        t.copy_(state[name])
    return view


def test_bf16_matmuls_stay_close_to_float32_and_change_the_update(bf16_matmuls: bool) -> None:
    # `matmul_precision: medium`: the same seeds and batches, one copy at bfloat16 products.
    names = ["ln+wd0.01", "droq0.03", "sn", "fn"]
    exact, low = group(names, list(range(4))), group(names, list(range(4)))
    start = torch.cat([p.detach().reshape(-1) for p in exact.critic_params])
    for b in batches(len(names), 30):
        exact.update(b, True)
        torch.set_float32_matmul_precision("medium")
        low.update(b, True)
        torch.set_float32_matmul_precision("highest")
    ref = torch.cat([p.detach().reshape(-1) for p in exact.critic_params])
    got = torch.cat([p.detach().reshape(-1) for p in low.critic_params])
    moved, apart = (ref - start).norm().item(), (got - ref).norm().item()
    # bfloat16 keeps 8 mantissa bits: the copies part by a few percent of what training moved them.
    assert apart <= 0.1 * moved, (apart, moved)
    if bf16_matmuls:
        assert apart > 1e-4 * moved  # The products really ran at the lower precision.
    else:
        # float32 products either way, but `medium` may route some shapes to another float32 kernel that
        # rounds differently (an AVX-512 BF16 host: a [8, 32, 16] × [8, 16, 7] bmm, 2e-6 apart), which
        # parts the copies by 6e-7 of what training moved them.
        assert apart <= 1e-5 * moved, (apart, moved)
