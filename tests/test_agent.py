"""SACGroup: TD errors against a direct computation, dropout wiring, save/restore, resets, fusion."""

from __future__ import annotations

import copy
import io
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from avtd_dist import losses
from avtd_dist.agent import SACGroup
from avtd_dist.config import AVTDConfig, ExperimentConfig, SACConfig, ServiceConfig
from avtd_dist.learner import Learner
from avtd_dist.networks import EnsembleCritic
from avtd_dist.replay import ReplayBuffer
from avtd_dist.specs import parse_agent_spec
from avtd_dist.types import Batch

OBS_DIM, ACT_DIM = 3, 2


# The equivalence tests below run on every device here: the CPU, and CUDA where there is one (a GPU
# machine runs them with deploy/gpu-check.sh).
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(),
                                                                reason="needs a CUDA device"))]


def group_of(specs: list[str], seeds: list[int] | None = None, device: str = "cpu", **sac: object) -> SACGroup:
    cfg = SACConfig(hidden_dims=(16, 16), batch_size=8, **sac)  # type: ignore[arg-type]
    return SACGroup([parse_agent_spec(s) for s in specs], OBS_DIM, ACT_DIM, cfg,
                    seeds if seeds is not None else list(range(len(specs))), device)


def on(batch: Batch, device: str | torch.device) -> Batch:
    return Batch(*(t.to(device) for t in batch))


# ----------------------------------------------------------------- a forward pass written out by hand
def _ln(h: torch.Tensor) -> torch.Tensor:
    mu = h.mean(-1, keepdim=True)
    return (h - mu) / torch.sqrt(((h - mu) ** 2).mean(-1, keepdim=True) + 1e-5)


def hand_q(critic, c: int, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:  # noqa: ANN001
    """Critic member c at (obs, act) [B, ·] from its raw parameters (no dropout, LN if its spec has it)."""
    x = torch.cat([obs, act], -1)
    spec = critic.agents[c // critic.per]
    layer_norm = any(type(r).__name__ in ("LayerNorm", "DroQ") for r in spec)
    for i, layer in enumerate(critic.body.layers):
        h = x @ layer.weight[c] + layer.bias[c]
        if layer_norm:
            h = _ln(h) * critic.site_params[f"s{i}_ln_scale"][c] + critic.site_params[f"s{i}_ln_bias"][c]
        x = F.relu(h)
    return (x @ critic.out.weight[c] + critic.out.bias[c]).squeeze(-1)


def hand_actor(actor, m: int, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # noqa: ANN001
    x = obs
    for layer in actor.hidden:
        x = F.relu(x @ layer.weight[m] + layer.bias[m])
    mean, log_std = (x @ actor.head.weight[m] + actor.head.bias[m]).chunk(2, -1)
    if actor.log_std_form == "tanh":
        return mean, -10 + 12 * (1 + torch.tanh(log_std)) / 2
    return mean, log_std.clamp(-10, 2)


def hand_td(group: SACGroup, m: int, batch: Batch, noise: torch.Tensor | None) -> float:
    """Agent m's mean squared TD error; noise None is the deterministic backup a′ = tanh(μ(s′))."""
    with torch.no_grad():
        mean, log_std = hand_actor(group.actor, m, batch.next_obs)
        if noise is None:
            a_next, entropy_term = torch.tanh(mean), 0.0
        else:
            u = (mean + log_std.exp() * noise).double()
            a_next = torch.tanh(u).float()
            normal = -0.5 * noise.double() ** 2 - log_std.double() - 0.5 * math.log(2 * math.pi)
            log_prob = (normal - torch.log1p(-torch.tanh(u) ** 2)).sum(-1).float()
            entropy_term = group.log_alpha[m].exp() * log_prob
        qn = torch.stack([hand_q(group.target_critic, 2 * m + j, batch.next_obs, a_next) for j in range(2)])
        y = batch.reward + group.config.gamma * (1 - batch.terminated) * (qn.min(0).values - entropy_term)
        q = torch.stack([hand_q(group.critic, 2 * m + j, batch.obs, batch.action) for j in range(2)])
        return float(((q - y) ** 2).mean())


def _train(group: SACGroup, make_batch, n: int = 5) -> None:  # noqa: ANN001
    for i in range(n):
        batch = on(Batch.stack([make_batch(8, seed=100 * i + m) for m in range(group.k)]), group.device)
        group.update(batch, update_actor=i % 2 == 0)


# ----------------------------------------------------------------- the update
def test_update_changes_parameters_and_reports_per_agent_info(make_batch) -> None:  # noqa: ANN001
    group = group_of(["ln", "wd0.01"])
    critic0 = [p.detach().clone() for p in group.critic_params]
    actor0 = [p.detach().clone() for p in group.actor_params]
    target0 = [p.detach().clone() for p in group.target_params]
    info = group.update(Batch.stack([make_batch(8, 1), make_batch(8, 2)]), update_actor=True)
    for key in ("critic/loss", "critic/td_error", "critic/q", "actor/loss", "actor/entropy", "alpha/value",
                "alpha/loss"):
        assert info[key].shape == (2,), key
        assert torch.isfinite(info[key]).all(), key
    assert all(not torch.equal(a, p) for a, p in zip(critic0, group.critic_params, strict=True))
    assert any(not torch.equal(a, p) for a, p in zip(actor0, group.actor_params, strict=True))
    # Polyak: θ̄ moved by τ·(θ − θ̄) toward the updated critic.
    for t0, t, c in zip(target0, group.target_params, group.critic_params, strict=True):
        assert torch.allclose(t, 0.995 * t0 + 0.005 * c.detach(), atol=1e-6)
    assert group.critic_updates == 1 and group.actor_updates == 1
    info = group.update(Batch.stack([make_batch(8, 3), make_batch(8, 4)]), update_actor=False)
    assert "actor/loss" not in info and group.actor_updates == 1


def test_feature_norm_critics_have_no_output_bias(make_batch) -> None:  # noqa: ANN001
    group = group_of(["fn", "ln"])  # Members 0, 1: fn; 2, 3: ln.
    _train(group, make_batch)
    bias = group.critic.out.bias.detach().view(-1)
    assert torch.count_nonzero(bias[:2]) == 0 and torch.count_nonzero(bias[2:]) == 2  # LN's moved, FN's did not.
    # Even a nonzero stored bias does not enter an FN member's Q = wᵀ f / ‖f‖₂ (e.g. an older checkpoint).
    with torch.no_grad():
        group.critic.out.bias.add_(1.0)
    obs, act = torch.randn(4, 5, OBS_DIM), torch.rand(4, 5, ACT_DIM) * 2 - 1
    f = group.critic.features(obs, act)
    with torch.no_grad():
        q = group.critic(obs, act)
    manual = (f @ group.critic.out.weight).squeeze(-1)
    assert torch.allclose(q[:2], manual[:2], atol=1e-6)
    assert torch.allclose(q[2:], manual[2:] + group.critic.out.bias.view(-1)[2:, None], atol=1e-6)


def test_alpha_update_direction(make_batch) -> None:  # noqa: ANN001
    # A huge target entropy (entropy below target) must raise α; a very low one must lower it.
    for target, sign in ((50.0, 1), (-50.0, -1)):
        group = group_of(["none"], target_entropy=target)
        group.update(make_batch(8), update_actor=True)
        assert sign * float(group.log_alpha.detach()[0]) > 0


@pytest.mark.parametrize("backup", ["deterministic", "entropy"])
def test_td_error_equals_a_direct_computation(backup: str, make_batch) -> None:  # noqa: ANN001
    group = group_of(["ln", "none"], backup=backup)
    _train(group, make_batch)
    batch = make_batch(32, seed=9, terminated_frac=0.5)
    states = [g.get_state() for g in group.diag_generators]
    td = group.td_error(batch)
    noises = [None, None]
    if backup == "entropy":
        # Replay the diagnostics streams: the same a′ noise, one [B, |A|] draw per agent.
        for g, s in zip(group.diag_generators, states, strict=True):
            g.set_state(s)
        noises = [torch.randn(32, ACT_DIM, generator=g) for g in group.diag_generators]
    for m in range(2):
        assert float(td[m]) == pytest.approx(hand_td(group, m, batch, noises[m]), rel=1e-4)


def test_terminated_zeroes_the_bootstrap_in_the_agent(make_batch) -> None:  # noqa: ANN001
    group = group_of(["none"], backup="deterministic")
    _train(group, make_batch)
    batch = make_batch(16, seed=4)
    ended = batch._replace(terminated=torch.ones(16))
    with torch.no_grad():
        q = torch.stack([hand_q(group.critic, j, batch.obs, batch.action) for j in range(2)])
    # Terminated everywhere: y = r, whatever the next state.
    assert float(group.td_error(ended)[0]) == pytest.approx(float(((q - batch.reward) ** 2).mean()), rel=1e-5)
    moved = ended._replace(next_obs=batch.next_obs + 10.0)
    assert float(group.td_error(moved)[0]) == pytest.approx(float(group.td_error(ended)[0]), rel=1e-6)
    # Not terminated (a truncation is stored as terminated = 0): the bootstrap counts.
    assert float(group.td_error(batch._replace(terminated=torch.zeros(16)))[0]) != pytest.approx(
        float(group.td_error(ended)[0]), rel=1e-3)


def test_validation_td_of_the_learner_equals_a_direct_computation_on_the_heldout_set(fill_buffer) -> None:  # noqa: ANN001
    cfg = ExperimentConfig(agents=("ln", "wd0.01"), sac=SACConfig(hidden_dims=(16, 16), batch_size=8,
                           backup="deterministic"), service=ServiceConfig(agents_per_learner=2), progress=False,
                           avtd=AVTDConfig(valid_backup="deterministic"))
    learner = Learner(cfg, [0, 1], OBS_DIM, ACT_DIM)
    train, heldout = ReplayBuffer(OBS_DIM, ACT_DIM, 500), ReplayBuffer(OBS_DIM, ACT_DIM, 200)
    fill_buffer(train, 300, seed=1)
    fill_buffer(heldout, 150, seed=2)
    learner.update(train, 20)
    valid = learner.td_error(heldout, None)
    full = heldout.all()
    assert float(full.terminated.sum()) > 0  # Some terminations in the held-out set.
    for m in range(2):
        assert float(valid[m]) == pytest.approx(hand_td(learner.group, m, full, None), rel=1e-4)
    # The score the selector gets for valid_td is this very number.
    assert np.allclose(learner.score("valid_td", train, heldout), valid)
    assert np.isnan(learner.td_error(ReplayBuffer(OBS_DIM, ACT_DIM, 10), None)).all()


@pytest.mark.parametrize("valid_backup,backup", [("soft", "entropy"), ("deterministic", "deterministic")])
def test_validation_td_uses_the_backup_the_config_names(valid_backup: str, backup: str, fill_buffer) -> None:  # noqa: ANN001
    # Trained on the deterministic backup either way: the validation target is avtd.valid_backup's alone.
    cfg = ExperimentConfig(agents=("ln", "wd0.01"), sac=SACConfig(hidden_dims=(16, 16), batch_size=8,
                           backup="deterministic"), service=ServiceConfig(agents_per_learner=2), progress=False,
                           avtd=AVTDConfig(valid_backup=valid_backup))  # type: ignore[arg-type]
    learner = Learner(cfg, [0, 1], OBS_DIM, ACT_DIM)
    train, heldout = ReplayBuffer(OBS_DIM, ACT_DIM, 500), ReplayBuffer(OBS_DIM, ACT_DIM, 200)
    fill_buffer(train, 300, seed=1)
    fill_buffer(heldout, 150, seed=2)
    learner.update(train, 20)
    states = [g.get_state() for g in learner.group.diag_generators]
    valid = learner.td_error(heldout, None)
    for g, state in zip(learner.group.diag_generators, states, strict=True):
        g.set_state(state)
    expected = learner.group.td_error(heldout.all(), False, backup)
    np.testing.assert_allclose(valid, expected.numpy(), rtol=1e-6)
    for g, state in zip(learner.group.diag_generators, states, strict=True):
        g.set_state(state)
    other = learner.group.td_error(heldout.all(), False, "deterministic" if backup == "entropy" else "entropy")
    assert not np.allclose(valid, other.numpy(), rtol=1e-3)  # The choice does change the number.


# ----------------------------------------------------------------- dropout wiring (DroQ)
def _record_dropout(critic: EnsembleCritic, log: list[bool]) -> None:
    """Logs, for every pass of the critic, whether its output differs from the same pass with dropout off.

    Every pass goes through `forward` (the group runs eagerly here).
    """
    forward = critic.forward

    def logged(obs, act, noise=None):  # noqa: ANN001, ANN202
        q = forward(obs, act, noise)
        with torch.no_grad():
            plain = forward(obs, act, None)
        log.append(not torch.allclose(q, plain))
        return q

    critic.forward = logged  # type: ignore[method-assign]


@pytest.mark.parametrize(("spec", "active"), [("droq0.2", True), ("do0.2", True), ("ln", False)])
def test_dropout_is_on_in_target_critic_and_actor_pass_exactly_when_the_spec_has_it(
        spec: str, active: bool, make_batch) -> None:  # noqa: ANN001
    group = group_of([spec])
    online, target = [], []
    _record_dropout(group.critic, online)
    _record_dropout(group.target_critic, target)
    group.update(make_batch(8), update_actor=True)
    # Calls: the critic loss and the actor loss on the online critic, the target on the target critic.
    assert online == [active, active], online
    assert target == [active], target
    online.clear(), target.clear()
    group.td_error(make_batch(8), dropout=False)
    assert online == [False] and target == [False]
    online.clear(), target.clear()
    group.td_error(make_batch(8), dropout=True)
    assert online == [active] and target == [active]
    online.clear()
    group.q_values(make_batch(8).obs, make_batch(8).action)
    assert online == [False]


def test_diagnostics_draw_dropout_noise_eagerly_in_a_compiled_group(make_batch) -> None:  # noqa: ANN001
    # The diagnostics run eagerly on batches of any size; only the update's noise is compiled.
    group = SACGroup([parse_agent_spec("droq0.2")], OBS_DIM, ACT_DIM, SACConfig(hidden_dims=(16, 16), batch_size=8),
                     [0], compile=True)
    for n in (8, 5):
        group.td_error(make_batch(n), dropout=True)
    assert group._expand_noise.compile_seconds is None  # Never called.
    group.update(make_batch(8), update_actor=False)
    assert group._expand_noise.compile_seconds is not None


# ----------------------------------------------------------------- save → restore
def test_save_restore_gives_an_identical_next_update(make_batch) -> None:  # noqa: ANN001
    specs = ["ln+wd0.01", "droq0.01", "sn"]
    a = group_of(specs, seeds=[1, 2, 3])
    _train(a, make_batch, n=6)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = group_of(specs, seeds=[50, 60, 70])  # Different init and streams, all overwritten by the load.
    b.load_state_dict(torch.load(buf, weights_only=False))
    batch = Batch.stack([make_batch(8, seed=77 + m) for m in range(3)])
    info_a, info_b = a.update(batch, update_actor=True), b.update(batch, update_actor=True)
    assert info_a.keys() == info_b.keys()
    for k in info_a:
        assert torch.equal(info_a[k], info_b[k]), k
    for name, sa, sb in (("critic", a.critic, b.critic), ("target", a.target_critic, b.target_critic),
                         ("actor", a.actor, b.actor)):
        for (n, x), y in zip(sa.state_dict().items(), sb.state_dict().values(), strict=True):
            assert torch.equal(x, y), f"{name}.{n}"
    assert torch.equal(a.log_alpha, b.log_alpha)
    for oa, ob in ((a.critic_opt, b.critic_opt), (a.actor_opt, b.actor_opt), (a.alpha_opt, b.alpha_opt)):
        assert torch.equal(oa.steps, ob.steps)
        assert all(torch.equal(x, y) for x, y in zip(oa.exp_avg_sq, ob.exp_avg_sq, strict=True))
    obs = np.ones(OBS_DIM, np.float32)
    ga, gb = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    assert np.array_equal(a.act(1, obs, False, ga), b.act(1, obs, False, gb))


def test_load_refuses_a_checkpoint_of_other_agents() -> None:
    with pytest.raises(ValueError):
        group_of(["ln"]).load_state_dict(group_of(["wd0.01"]).state_dict())


# ----------------------------------------------------------------- acting
def test_act_deterministic_is_tanh_of_mean_and_in_bounds() -> None:
    group = group_of(["none", "ln"])
    obs = np.random.default_rng(0).normal(size=(5, OBS_DIM)).astype(np.float32) * 10
    det = group.act(1, obs, deterministic=True)
    with torch.no_grad():
        mean, _ = hand_actor(group.actor, 1, torch.from_numpy(obs))
    assert np.allclose(det, np.tanh(mean.numpy()), atol=1e-5)
    sto = group.act(1, obs, deterministic=False, generator=torch.Generator().manual_seed(0))
    assert sto.shape == (5, ACT_DIM) and np.all(np.abs(sto) <= 1) and not np.allclose(sto, det)
    assert group.act(0, obs[0], deterministic=True).shape == (ACT_DIM,)


# ----------------------------------------------------------------- resets
def _orthogonal(w: torch.Tensor, gain: float) -> bool:
    small = w.T @ w if w.shape[0] >= w.shape[1] else w @ w.T
    return bool(torch.allclose(small, gain**2 * torch.eye(small.shape[0]), atol=1e-4))


def test_reset_reinitializes_the_whole_agent_but_not_the_buffer_nor_the_other_agent(fill_buffer) -> None:  # noqa: ANN001
    cfg = ExperimentConfig(agents=("ln+reset1000", "droq0.01"), sac=SACConfig(hidden_dims=(16, 16), batch_size=8),
                           service=ServiceConfig(agents_per_learner=2), progress=False)
    learner = Learner(cfg, [0, 1], OBS_DIM, ACT_DIM)
    group = learner.group
    buffer = ReplayBuffer(OBS_DIM, ACT_DIM, 200)
    fill_buffer(buffer, 200)
    learner.update(buffer, 6)
    buffer_before = {k: np.copy(v) for k, v in buffer.state_dict().items()}

    def snapshot() -> dict[str, torch.Tensor]:
        out = {f"critic.{n}": t.clone() for n, t in group.critic.state_dict().items()}
        out |= {f"target.{n}": t.clone() for n, t in group.target_critic.state_dict().items()}
        out |= {f"actor.{n}": t.clone() for n, t in group.actor.state_dict().items()}
        out["log_alpha"] = group.log_alpha.detach().clone()
        for name, opt in (("copt", group.critic_opt), ("aopt", group.actor_opt), ("alopt", group.alpha_opt)):
            out |= {f"{name}.m{i}": t.clone() for i, t in enumerate(opt.exp_avg)}
            out |= {f"{name}.v{i}": t.clone() for i, t in enumerate(opt.exp_avg_sq)}
            out[f"{name}.steps"] = opt.steps.clone()
        return out

    assert learner.maybe_reset(999) == [] and learner.maybe_reset(1500) == []
    before = snapshot()
    assert learner.maybe_reset(1000) == ["ln+reset1000"]
    after = snapshot()
    assert group.resets == [1, 0]
    for key, old in before.items():
        new = after[key]
        if key.startswith(("critic.", "target.", "copt.")) and old.dim() and old.shape[0] == 4:
            mine, other = slice(0, 2), slice(2, 4)  # Critic members 0, 1 are agent 0's twins.
        else:
            mine, other = slice(0, 1), slice(1, 2)
        assert torch.equal(new[other], old[other]), f"{key}: the other agent changed"
        if key.startswith(("copt.", "aopt.", "alopt.")):
            assert torch.count_nonzero(new[mine]) == 0, f"{key}: optimizer state not reset"
    # Fresh networks: orthogonal weights (gain √2; the policy's log-std head gain 1), zero biases, LN (1, 0).
    for layer in group.critic.body.layers:
        assert all(_orthogonal(layer.weight[c].detach(), math.sqrt(2)) for c in (0, 1))
        assert torch.count_nonzero(layer.bias[:2]) == 0
    assert all(_orthogonal(group.critic.out.weight[c].detach(), math.sqrt(2)) for c in (0, 1))
    for i in range(2):
        scale, bias = group.critic.site_params[f"s{i}_ln_scale"], group.critic.site_params[f"s{i}_ln_bias"]
        assert torch.all(scale[:2] == 1) and torch.count_nonzero(bias[:2]) == 0
    assert all(_orthogonal(layer.weight[0].detach(), math.sqrt(2)) for layer in group.actor.hidden)
    head = group.actor.head.weight[0].detach()
    assert _orthogonal(head[:, :ACT_DIM], math.sqrt(2)) and _orthogonal(head[:, ACT_DIM:], 1.0)
    assert not torch.equal(after["actor.hidden.0.weight"][0], before["actor.hidden.0.weight"][0])
    # Targets equal the fresh critics; α is back to its initial value.
    for n, t in group.target_critic.state_dict().items():
        assert torch.equal(t[:2], group.critic.state_dict()[n][:2]), n
    assert float(group.log_alpha.detach()[0]) == pytest.approx(math.log(cfg.sac.init_temperature))
    # The buffer is untouched and training goes on from it.
    for k, v in buffer.state_dict().items():
        assert np.array_equal(v, buffer_before[k]), k
    learner.update(buffer, 1)
    assert group.critic_opt.steps.tolist() == [1, 1, 7, 7] and group.actor_opt.steps.tolist() == [1, 7]


# ----------------------------------------------------------------- fused group = separate agents
@pytest.mark.parametrize("device", DEVICES)
def test_fused_group_computes_what_separate_agents_compute(device: str, make_batch) -> None:  # noqa: ANN001
    specs, seeds = ["ln+wd0.01", "droq0.01"], [11, 12]
    fused = group_of(specs, seeds, device)
    alone = [group_of([s], [sd], device) for s, sd in zip(specs, seeds, strict=True)]
    for i in range(4):
        batches = [on(make_batch(8, seed=10 * i + m), device) for m in range(2)]
        fused.update(Batch.stack(batches), update_actor=i % 2 == 0)
        for g, b in zip(alone, batches, strict=True):
            g.update(b, update_actor=i % 2 == 0)
    for m, g in enumerate(alone):
        for pf, pa in zip(fused.critic_params, g.critic_params, strict=True):
            assert torch.allclose(pf[2 * m : 2 * m + 2], pa, atol=1e-5)
        for pf, pa in zip(fused.actor_params, g.actor_params, strict=True):
            assert torch.allclose(pf[m : m + 1], pa, atol=1e-5)
        assert torch.allclose(fused.log_alpha[m], g.log_alpha[0], atol=1e-6)


def test_learner_keeps_the_actor_update_period(fill_buffer) -> None:  # noqa: ANN001
    cfg = ExperimentConfig(agents=("ln",), actor_update_period=3, sac=SACConfig(hidden_dims=(8, 8), batch_size=4),
                           progress=False)
    learner = Learner(cfg, [0], OBS_DIM, ACT_DIM)
    buffer = ReplayBuffer(OBS_DIM, ACT_DIM, 50)
    fill_buffer(buffer, 50)
    learner.update(buffer, 7)
    assert (learner.updates, learner.group.actor_updates) == (7, 2)  # Actor after critic updates 3 and 6.
    assert learner.group.actor_opt.steps.tolist() == [2.0] and learner.group.critic_opt.steps.tolist() == [7.0, 7.0]


def test_group_needs_one_seed_per_agent() -> None:
    with pytest.raises(ValueError):
        SACGroup([parse_agent_spec("ln")], OBS_DIM, ACT_DIM, SACConfig(), [1, 2])


# ----------------------------------------------------------------- the update differentiates losses.py
MIXED = ["ln+wd0.01", "droq0.2", "sn", "fn+ln", "do0.1", "none"]


def _trained_mixed(make_batch, specs: list[str], device: str = "cpu") -> SACGroup:  # noqa: ANN001
    group = group_of(specs, [3 + i for i in range(len(specs))], device)
    _train(group, make_batch, n=3)  # Away from init: non-trivial LN affine, SN vectors, biases.
    return group


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("specs", [["none"], ["ln"], MIXED])
def test_the_critic_step_is_adam_on_the_gradient_of_a_hand_written_critic_loss(specs: list[str], device: str,
                                                                               make_batch) -> None:  # noqa: ANN001
    """J_Q written out from the raw parameters (`hand_q`: LN and none; the SN, FN and dropout agents
    of MIXED are left out), differentiated by autograd, is the gradient the update steps with: on
    Adam's first step from a fresh state, Δθ = −lr·sign(g) wherever g is not tiny."""
    group = _trained_mixed(make_batch, specs, device)
    batch = on(Batch.stack([make_batch(8, seed=70 + m) for m in range(group.k)]).grouped(), device)
    parsed = [parse_agent_spec(s) for s in specs]
    checked = [m for m, p in enumerate(parsed) if not (p.spectral_norm or p.feature_norm or p.dropout)]
    for c in range(group.critic.members):
        group.critic_opt.reset_member(c)  # A fresh optimizer state: the first step's direction is sign(g).
    snap = copy.deepcopy(group.critic)
    states = [g.get_state() for g in group.generators]
    next_noise = group._noise((8, ACT_DIM), group.generators)
    for g, st in zip(group.generators, states, strict=True):
        g.set_state(st)
    before = [p.detach().clone() for p in group.critic_params]
    with torch.no_grad():
        targets = {m: _hand_target(group, m, batch, next_noise[m]) for m in checked}
    group.update(batch, update_actor=False)
    names = [n for n, _ in group.critic.named_parameters()]
    lr = group.config.critic_lr
    for m in checked:
        loss = sum(((hand_q(snap, 2 * m + j, batch.obs[m], batch.action[m]) - targets[m]) ** 2).mean()
                   for j in range(2))
        grads = torch.autograd.grad(loss, list(snap.parameters()), allow_unused=True)
        rows = slice(2 * m, 2 * m + 2)
        for i, (name, p, b, g) in enumerate(zip(names, group.critic_params, before, grads, strict=True)):
            if g is None:
                assert "site_params" in name and "ln" not in specs[m], name
                continue
            step = (p.detach() - b)[rows]
            decay = group.critic_opt.decay.get(i)
            if decay is not None:
                step = step + (1 - decay[rows]) * b[rows]  # AdamW's decay, taken before the Adam step.
            big = g[rows].abs() > 1e-4
            assert big.any(), name
            assert torch.allclose(step[big], -lr * g[rows][big].sign(), rtol=1e-2, atol=1e-7), (specs[m], name)


def _hand_target(group: SACGroup, m: int, batch: Batch, noise: torch.Tensor) -> torch.Tensor:
    mean, log_std = hand_actor(group.actor, m, batch.next_obs[m])
    a_next, log_prob = losses.tanh_gaussian_sample(mean, log_std, noise)
    qn = torch.stack([hand_q(group.target_critic, 2 * m + j, batch.next_obs[m], a_next) for j in range(2)])
    alpha = group.log_alpha[m].exp()
    return batch.reward[m] + group.config.gamma * (1 - batch.terminated[m]) * (qn.min(0).values - alpha * log_prob)


def test_editing_losses_py_changes_what_trains(make_batch, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: ANN001
    """The update calls `losses.critic_loss` and `losses.actor_loss` as they are at call time: a term
    added to either changes the gradients the optimizer steps with."""
    batch = make_batch(8)
    base = group_of(["ln"], [4])
    base.update(batch, update_actor=True)

    def with_l2(loss_fn):  # noqa: ANN001, ANN202
        def edited(q, *args):  # noqa: ANN001, ANN002, ANN202
            loss, info = loss_fn(q, *args)
            return loss + 10.0 * q.pow(2).mean(), info
        return edited

    for name, nets in (("critic_loss", "critic_params"), ("actor_loss", "actor_params")):
        edited = group_of(["ln"], [4])
        monkeypatch.setattr(losses, name, with_l2(getattr(losses, name)))
        edited.update(batch, update_actor=True)
        monkeypatch.undo()
        changed = [not torch.equal(a, b) for a, b in zip(getattr(base, nets), getattr(edited, nets), strict=True)]
        assert any(changed), name
        other = "actor_params" if nets == "critic_params" else "critic_params"
        # Only the edited loss's networks move differently (the actor step comes after the critic step,
        # so an edited critic loss reaches the actor's update too; an edited actor loss leaves the critic).
        if name == "actor_loss":
            assert all(torch.equal(a, b) for a, b in zip(getattr(base, other), getattr(edited, other), strict=True))


@pytest.mark.slow
@pytest.mark.parametrize("device", DEVICES)
def test_a_compiled_group_computes_what_the_eager_group_computes(device: str, make_batch, caplog) -> None:  # noqa: ANN001
    """torch.compile (what a learner on CUDA uses) keeps the arithmetic, dropout draws and SN included."""
    specs, seeds = [parse_agent_spec(s) for s in ("droq0.2", "sn+ln")], [5, 6]
    cfg = SACConfig(hidden_dims=(16, 16), batch_size=8)
    eager = SACGroup(specs, OBS_DIM, ACT_DIM, cfg, seeds, device)
    compiled = SACGroup(specs, OBS_DIM, ACT_DIM, cfg, seeds, device, compile=True)
    with caplog.at_level("WARNING", logger="avtd_dist.agent"):
        for i in range(3):
            batch = on(Batch.stack([make_batch(8, seed=40 + 2 * i + m) for m in range(2)]), device)
            eager.update(batch, update_actor=True)
            compiled.update(batch, update_actor=True)
    assert not [r for r in caplog.records if r.name == "avtd_dist.agent"]  # Compiled, not fallen back.
    assert compiled.runs_compiled() and not eager.runs_compiled()
    assert all(t is not None and t > 0 for t in compiled.compile_seconds().values())  # Both losses, every device.
    for pe, pc in zip([*eager.critic_params, *eager.actor_params], [*compiled.critic_params, *compiled.actor_params],
                      strict=True):
        assert torch.allclose(pe, pc, atol=1e-5)
    assert not torch.equal(eager.critic_params[0], group_of(["droq0.2", "sn+ln"], seeds, device).critic_params[0])


def test_a_compiler_failure_falls_back_to_eager_and_says_why(caplog: pytest.LogCaptureFixture) -> None:
    from avtd_dist.agent import CompiledOrEager

    calls = []

    def broken_backend(gm, example_inputs):  # noqa: ANN001, ANN202
        calls.append(1)
        raise RuntimeError("no compiler for this device")

    def f(x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x) * 2

    run = CompiledOrEager(f, backend=broken_backend)
    x = torch.tensor([-1.0, 3.0])
    with caplog.at_level("WARNING", logger="avtd_dist.agent"):
        assert torch.equal(run(x), torch.tensor([0.0, 6.0]))
        assert torch.equal(run(x), torch.tensor([0.0, 6.0]))
    assert calls == [1] and run.eager  # Compiled once, then eager.
    assert len(caplog.records) == 1 and "no compiler for this device" in caplog.text

    def bad(x: torch.Tensor) -> torch.Tensor:
        raise ValueError("not the compiler's error")

    with pytest.raises(Exception, match="not the compiler's error"):
        CompiledOrEager(bad, backend="eager")(x)

    # An error of the computation itself (it fails eagerly too) propagates and leaves compiling on.
    traced = []

    def counting_backend(gm, example_inputs):  # noqa: ANN001, ANN202
        traced.append(1)
        return gm.forward

    mm = CompiledOrEager(torch.mm, backend=counting_backend)
    caplog.clear()
    with caplog.at_level("WARNING", logger="avtd_dist.agent"), pytest.raises(RuntimeError):
        mm(torch.ones(2, 3), torch.ones(2, 3))
    assert not [r for r in caplog.records if r.name == "avtd_dist.agent"]
    assert torch.equal(mm(torch.ones(2, 3), torch.ones(3, 1)), torch.full((2, 1), 3.0)) and traced
    assert not mm.eager
