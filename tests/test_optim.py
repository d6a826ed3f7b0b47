"""EnsembleAdam is torch's Adam/AdamW term for term; per-member resets; which parameters decay."""

from __future__ import annotations

import pytest
import torch

from avtd_dist.agent import SACGroup
from avtd_dist.config import SACConfig
from avtd_dist.optim import EnsembleAdam
from avtd_dist.specs import parse_agent_spec

OBS_DIM, ACT_DIM = 3, 2


def _grads(steps: int, shape: tuple[int, ...], seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(shape, generator=g) for _ in range(steps)]


@pytest.mark.parametrize("wd", [0.0, 0.1])
def test_matches_torch_adamw_per_member(wd: float) -> None:
    members, shape, lr = 3, (3, 4, 5), 1e-2
    p = torch.nn.Parameter(torch.randn(shape, generator=torch.Generator().manual_seed(1)))
    decay = torch.tensor([wd, 0.0, 2 * wd]).view(3, 1, 1)
    opt = EnsembleAdam([p], members, lr, weight_decay={0: decay} if wd else None)
    refs = [torch.nn.Parameter(p.detach()[m].clone()) for m in range(members)]
    ref_opts = [torch.optim.AdamW([refs[m]], lr=lr, weight_decay=float(decay[m])) for m in range(members)]
    for grad in _grads(5, shape):
        p.grad = grad.clone()
        opt.step()
        for m in range(members):
            refs[m].grad = grad[m].clone()
            ref_opts[m].step()
        for m in range(members):
            assert torch.allclose(p.detach()[m], refs[m].detach(), atol=1e-6, rtol=1e-5)
    # The moments too, term for term.
    for m in range(members):
        st = ref_opts[m].state[refs[m]]
        assert torch.allclose(opt.exp_avg[0][m], st["exp_avg"], atol=1e-7)
        assert torch.allclose(opt.exp_avg_sq[0][m], st["exp_avg_sq"], atol=1e-7)
    assert opt.steps.tolist() == [5.0] * members


@pytest.mark.parametrize("given", ["grad", "list", "in-place"])
def test_matches_torch_adam_over_several_parameters(given: str) -> None:
    """However the gradients come: as .grad, as a list of tensors, or written into `opt.grads` (no copy)."""
    shapes = [(2, 3, 4), (2, 1, 4), (2,)]
    params = [torch.nn.Parameter(torch.randn(s, generator=torch.Generator().manual_seed(i)))
              for i, s in enumerate(shapes)]
    refs = [torch.nn.Parameter(p.detach().clone()) for p in params]
    opt = EnsembleAdam(params, 2, 3e-4)
    ref = torch.optim.Adam(refs, lr=3e-4)
    for step in range(4):
        grads = [torch.randn(p.shape, generator=torch.Generator().manual_seed(100 * step + i))
                 for i, p in enumerate(params)]
        for p, r, g in zip(params, refs, grads, strict=True):
            p.grad, r.grad = (g.clone() if given == "grad" else None), g.clone()
        if given == "in-place":
            for v, g in zip(opt.grads, grads, strict=True):
                v.copy_(g)
            opt.step(opt.grads)
        else:
            # A list of other tensors is copied in: the buffer's stale contents must not count.
            for v in opt.grads:
                v.fill_(float("nan"))
            opt.step(grads if given == "list" else None)
        ref.step()
    for p, r in zip(params, refs, strict=True):
        assert torch.allclose(p, r, atol=1e-7)


def test_reset_member_resets_only_that_member() -> None:
    members, shape, lr = 3, (3, 2, 2), 1e-2
    p = torch.nn.Parameter(torch.randn(shape, generator=torch.Generator().manual_seed(2)))
    opt = EnsembleAdam([p], members, lr)
    refs = [torch.nn.Parameter(p.detach()[m].clone()) for m in range(members)]
    ref_opts = [torch.optim.Adam([r], lr=lr) for r in refs]
    grads = _grads(6, shape, seed=3)
    for t, grad in enumerate(grads):
        if t == 3:
            before = [a.clone() for a in opt.exp_avg]
            opt.reset_member(1)
            # A fresh optimizer for member 1 from its current value, as a Reset would build.
            ref_opts[1] = torch.optim.Adam([refs[1]], lr=lr)
            assert torch.count_nonzero(opt.exp_avg[0][1]) == 0 and torch.count_nonzero(opt.exp_avg_sq[0][1]) == 0
            assert torch.equal(opt.exp_avg[0][0], before[0][0]) and torch.equal(opt.exp_avg[0][2], before[0][2])
            assert opt.steps.tolist() == [3.0, 0.0, 3.0]
        p.grad = grad.clone()
        opt.step()
        for m in range(members):
            refs[m].grad = grad[m].clone()
            ref_opts[m].step()
        for m in range(members):
            assert torch.allclose(p.detach()[m], refs[m].detach(), atol=1e-6), (t, m)
    assert opt.steps.tolist() == [6.0, 3.0, 6.0]


def test_state_dict_round_trip() -> None:
    p = torch.nn.Parameter(torch.ones(2, 3))
    opt = EnsembleAdam([p], 2, 0.1)
    p.grad = torch.ones(2, 3)
    opt.step()
    q = torch.nn.Parameter(torch.ones(2, 3))
    q.grad = torch.ones(2, 3)
    other = EnsembleAdam([q], 2, 0.1)
    other.load_state_dict(opt.state_dict())
    assert torch.equal(other.exp_avg[0], opt.exp_avg[0]) and torch.equal(other.steps, opt.steps)
    # Unequal step counts survive the round trip, and later steps count on from them.
    opt.reset_member(0)
    opt.step()
    other.load_state_dict(opt.state_dict())
    other.step()
    assert other.steps.tolist() == [2.0, 3.0]
    opt.steps[0] = 7.0  # `steps` is a copy: writing it changes nothing.
    assert opt.steps.tolist() == [1.0, 2.0]
    with pytest.raises(ValueError, match=r"steps tensor\(\[1\.\], dtype=torch.float64\) for 2 members"):
        other.load_state_dict({**opt.state_dict(), "steps": torch.ones(1, dtype=torch.float64)})


def _decay_probe(group: SACGroup) -> dict[str, torch.Tensor]:
    """Steps the critic optimizer with all-zero gradients: Adam moves nothing, only decay acts.

    Returns each critic parameter's after/before ratio (1 where nothing changed).
    """
    names = [n for n, _ in group.critic.named_parameters()]
    # Non-zero values everywhere, so a ratio is defined for every entry.
    with torch.no_grad():
        for p in group.critic_params:
            p.add_(0.5)
    before = [p.detach().clone() for p in group.critic_params]
    for p in group.critic_params:
        p.grad = torch.zeros_like(p)
    group.critic_opt.step()
    return {n: p.detach() / b for n, p, b in zip(names, group.critic_params, before, strict=True)}


def test_weight_decay_touches_hidden_weight_matrices_only() -> None:
    cfg = SACConfig(hidden_dims=(8, 8), critic_lr=1e-2)
    group = SACGroup([parse_agent_spec("ln+wd0.1"), parse_agent_spec("ln")], OBS_DIM, ACT_DIM, cfg, [0, 1])
    ratios = _decay_probe(group)
    shrink = 1 - 1e-2 * 0.1
    decayed = {n for n in ratios if n.startswith("body.layers.") and n.endswith(".weight")}
    assert decayed == {"body.layers.0.weight", "body.layers.1.weight"}
    for name, r in ratios.items():
        if name in decayed:
            # Critic members 0, 1 belong to the wd agent; 2, 3 to the plain LN agent.
            assert torch.allclose(r[:2], torch.full_like(r[:2], shrink), atol=1e-7), name
            assert torch.equal(r[2:], torch.ones_like(r[2:])), name
        else:  # Biases, LayerNorm scale/bias and the last layer never decay.
            assert torch.equal(r, torch.ones_like(r)), name
    assert any("_ln_" in n for n in ratios) and "out.weight" in ratios and "out.bias" in ratios


def test_actor_and_temperature_do_not_decay() -> None:
    group = SACGroup([parse_agent_spec("wd0.5")], OBS_DIM, ACT_DIM, SACConfig(hidden_dims=(8, 8)), [0])
    assert group.actor_opt.decay == {} and group.alpha_opt.decay == {}


def test_wd_critic_differs_from_plain_by_exactly_the_decay_after_one_update(make_batch) -> None:  # noqa: ANN001
    # Same seed, same batch: the only difference after one update is −lr·λ·W on hidden matrices.
    lr, wd = 1e-3, 0.01
    cfg = SACConfig(hidden_dims=(16, 16), critic_lr=lr, batch_size=8)
    group = SACGroup([parse_agent_spec("ln+wd0.01"), parse_agent_spec("ln")], OBS_DIM, ACT_DIM, cfg, [7, 7])
    names = [n for n, _ in group.critic.named_parameters()]
    before = {n: p.detach().clone() for n, p in zip(names, group.critic_params, strict=True)}
    assert all(torch.equal(b[:2], b[2:]) for b in before.values())  # Identical inits.
    group.update(group.broadcast(make_batch(8)), update_actor=False)
    for n, p in zip(names, group.critic_params, strict=True):
        diff = p.detach()[2:] - p.detach()[:2]
        if n in ("body.layers.0.weight", "body.layers.1.weight"):
            assert torch.allclose(diff, lr * wd * before[n][:2], atol=1e-7), n
        else:
            assert torch.allclose(diff, torch.zeros_like(diff), atol=1e-7), n


def test_fused_kernel_and_explicit_formula_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    import avtd_dist.optim as optim

    if not optim.FUSED:
        pytest.skip("this torch has no fused Adam kernel")
    shapes = [(2, 3, 4), (2, 1, 4), (2,)]
    results = []
    for fused in (True, False):
        monkeypatch.setattr(optim, "FUSED", fused)
        params = [torch.nn.Parameter(torch.randn(s, generator=torch.Generator().manual_seed(i)))
                  for i, s in enumerate(shapes)]
        opt = EnsembleAdam(params, 2, 1e-2, weight_decay={0: torch.tensor([0.1, 0.0]).view(2, 1, 1)})
        for step in range(5):
            opt.step([torch.randn(s, generator=torch.Generator().manual_seed(100 * step + i))
                      for i, s in enumerate(shapes)])
        results.append([p.detach().clone() for p in params] + [t.clone() for t in opt.exp_avg_sq])
    for a, b in zip(*results, strict=True):
        assert torch.allclose(a, b, atol=1e-7, rtol=1e-6)


def test_a_parameter_given_new_storage_is_refused_not_silently_frozen() -> None:
    import copy

    params = [torch.nn.Parameter(torch.ones(2, 3)), torch.nn.Parameter(torch.zeros(2, 1))]
    opt, moved = copy.deepcopy((EnsembleAdam(params, 2, 0.1), params))
    moved[1].data = moved[1].data.clone()  # As .to(device) or load_state_dict(assign=True) would.
    with pytest.raises(RuntimeError, match="no longer lives in the optimizer's flat buffer"):
        opt.step([torch.ones(2, 3), torch.ones(2, 1)])


def test_parameters_are_views_of_one_flat_buffer_that_the_step_updates() -> None:
    params = [torch.nn.Parameter(torch.ones(2, 3)), torch.nn.Parameter(torch.zeros(2, 1))]
    opt = EnsembleAdam(params, 2, 0.1)
    assert opt.flat.numel() == 8 and all(p.untyped_storage().data_ptr() == opt.flat.untyped_storage().data_ptr()
                                         for p in params)
    with pytest.raises(ValueError, match="3 gradients for 2 parameters"):
        opt.step([torch.ones(2, 3), torch.ones(2, 1), torch.ones(1)])
    opt.step([torch.ones(2, 3), torch.ones(2, 1)])
    assert torch.allclose(params[0], torch.full((2, 3), 0.9)) and torch.allclose(params[1], torch.full((2, 1), -0.1))
