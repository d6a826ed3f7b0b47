"""Regularizers as plug-ins: the registry, the tokens' parsing, the post-paper built-ins (res, snp),
a user's plug-in loaded by path or module, and AVTD selecting among them on a short run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from avtd_dist.agent import SACGroup
from avtd_dist.config import ConfigError, ExperimentConfig, SACConfig, ServiceConfig, learner_groups
from avtd_dist.networks import EnsembleCritic
from avtd_dist.regularizers import Regularizer, SpecError, load_plugins, parse_token, register, registry
from avtd_dist.specs import parse_agent_spec
from avtd_dist.types import Batch

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "custom_regularizer.py"
OBS, ACT = 3, 2


def batch(n: int = 8, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(torch.randn(n, OBS, generator=g), torch.rand(n, ACT, generator=g) * 2 - 1,
                 torch.randn(n, generator=g), torch.randn(n, OBS, generator=g), torch.zeros(n))


def test_the_builtins_are_registered_through_the_same_api() -> None:
    names = set(registry())
    assert {"none", "ln", "wd", "do", "droq", "sn", "fn", "reset", "res", "snp"} <= names
    assert all(issubclass(cls, Regularizer) for cls in registry().values())


def test_tokens_parse_to_their_regularizer_with_arguments() -> None:
    assert parse_token("wd0.05").weight_decay == pytest.approx(0.05)
    assert parse_token("reset100k").every == 100_000  # type: ignore[attr-defined]
    assert parse_token("snp2000").every == 2_000  # type: ignore[attr-defined]
    assert parse_token("res").architecture == "res" and parse_token("sn").architecture is None
    for bad in ("wd0.01k", "ln3", "snp", "res2", "nope"):
        with pytest.raises(SpecError):
            parse_token(bad)


def test_a_taken_name_is_refused_for_another_class_and_names_are_checked() -> None:
    with pytest.raises(ValueError, match="registered already"):
        @register("ln")
        class Other(Regularizer):
            pass
    with pytest.raises(ValueError, match="lower-case"):
        register("My-Token")


def _group(specs: list[str], seeds: list[int], hidden: tuple[int, ...] = (8, 8)) -> SACGroup:
    return SACGroup([parse_agent_spec(s) for s in specs], OBS, ACT, SACConfig(hidden_dims=hidden, batch_size=8),
                    seeds)


def test_the_residual_critic_computes_pre_ln_blocks_and_its_gradient_is_autograds() -> None:
    critic = EnsembleCritic([parse_agent_spec("res")], OBS, ACT, (6, 6)).double()
    g = torch.Generator().manual_seed(0)
    for m in range(2):
        critic.init_member(m, g)
    body = critic.body
    obs, act = torch.randn(2, 5, OBS, dtype=torch.float64), torch.rand(2, 5, ACT, dtype=torch.float64)
    # By hand, member 0: x = W_in(s, a); x += W2 relu(W1 LN(x)); Q = wᵀ LN(x) + b.
    x = torch.cat([obs[0], act[0]], -1) @ body.embed.weight[0] + body.embed.bias[0]
    ln = torch.nn.functional.layer_norm
    y = torch.relu(ln(x, (6,)) @ body.inner[0].weight[0] + body.inner[0].bias[0])
    x = x + y @ body.outer[0].weight[0] + body.outer[0].bias[0]
    q = ln(x, (6,)) @ critic.out.weight[0] + critic.out.bias[0]
    assert torch.allclose(critic(obs, act)[0], q.squeeze(-1))
    params = tuple(critic.parameters())

    def f(*ps: torch.Tensor) -> torch.Tensor:
        return torch.func.functional_call(critic, dict(zip([n for n, _ in critic.named_parameters()], ps)),
                                          (obs, act)).sum()

    assert torch.autograd.gradcheck(f, tuple(p.detach().requires_grad_(True) for p in params))


def test_agents_with_different_critic_bodies_go_to_different_groups() -> None:
    cfg = ExperimentConfig(agents=("ln", "wd0.01", "res", "res+wd0.01", "sn"),
                           service=ServiceConfig(agents_per_learner=5))
    assert learner_groups(cfg) == [[0, 1], [2, 3], [4]]
    with pytest.raises(ValueError, match="different groups"):
        EnsembleCritic([parse_agent_spec("ln"), parse_agent_spec("res")], OBS, ACT, (8, 8))
    with pytest.raises(ConfigError, match="equal hidden sizes"):
        ExperimentConfig(agents=("res",), sac=SACConfig(hidden_dims=(8, 4)))


def test_shrink_and_perturb_interpolates_the_critic_toward_a_fresh_init() -> None:
    group, twin = _group(["ln+snp10", "ln"], [3, 4]), _group(["ln+snp10"], [3])
    for i in range(3):
        group.update(Batch(*(torch.stack([t, t]) for t in batch(seed=i))), True)
        twin.update(batch(seed=i).grouped(), True)
    before = {n: p.detach().clone() for n, p in group.critic.named_parameters()}
    target_before = {n: p.detach().clone() for n, p in group.target_critic.named_parameters()}
    actor_before = [p.detach().clone() for p in group.actor_params]
    state = group.generators[0].get_state()
    rule = group.specs[0].regs[1]
    assert rule.after_env_step(group.member(0), 9) is None
    assert rule.after_env_step(group.member(0), 10) == "shrink_perturb"
    # The fresh init θ₀′ is what init_member draws from the agent's stream at that point.
    fresh = EnsembleCritic([parse_agent_spec("ln")], OBS, ACT, (8, 8))
    g = torch.Generator()
    g.set_state(state)
    for c in range(2):
        fresh.init_member(c, g)
    for (n, p), (_, f) in zip(group.critic.named_parameters(), fresh.named_parameters(), strict=True):
        assert torch.allclose(p[:2], 0.5 * before[n][:2] + 0.5 * f.detach(), atol=1e-6), n
        assert torch.equal(p[2:], before[n][2:]), n  # The other agent is untouched.
        t = dict(group.target_critic.named_parameters())[n]
        assert torch.allclose(t[:2], 0.5 * target_before[n][:2] + 0.5 * f.detach(), atol=1e-6), n
    assert all(torch.equal(a, b) for a, b in zip(actor_before, group.actor_params, strict=True))
    assert group.resets == [1, 0]
    # The fused agent and the one-agent group stay the same agent through the rule.
    twin.specs[0].regs[1].after_env_step(twin.member(0), 10)
    for (n, p), (_, q) in zip(group.critic.named_parameters(), twin.critic.named_parameters(), strict=True):
        assert torch.allclose(p[:2], q, atol=1e-5), n


def test_a_plugin_file_registers_its_token_and_trains(tmp_path: Path) -> None:
    load_plugins([str(EXAMPLE)])
    load_plugins([str(EXAMPLE)])  # Loading twice is harmless.
    cfg = ExperimentConfig(agents=("ln", "mynorm"), plugins=(str(EXAMPLE),))
    assert cfg.plugins == (str(EXAMPLE),)
    group = _group(["mynorm", "ln"], [1, 2])
    assert any("rms_gain" in n for n, _ in group.critic.named_parameters())
    gains = [p for n, p in group.critic.named_parameters() if "rms_gain" in n]
    before = [g.detach().clone() for g in gains]
    b = Batch(*(torch.stack([t, t]) for t in batch()))
    for _ in range(3):
        group.update(b, True)
    assert any(not torch.equal(a, g) for a, g in zip(before, gains, strict=True))  # The gain learns.
    # The hook's formula: Q of a mynorm critic with unit gains is the RMS-normalized MLP's.
    critic = EnsembleCritic([parse_agent_spec("mynorm")], OBS, ACT, (8, 8))
    gen = torch.Generator().manual_seed(0)
    for m in range(2):
        critic.init_member(m, gen)
    obs, act = torch.randn(2, 4, OBS), torch.rand(2, 4, ACT)
    x = torch.cat([obs[0], act[0]], -1)
    for layer in critic.body.layers:
        h = x @ layer.weight[0] + layer.bias[0]
        x = torch.relu(h / h.pow(2).mean(-1, keepdim=True).add(1e-6).sqrt())
    assert torch.allclose(critic(obs, act)[0], (x @ critic.out.weight[0] + critic.out.bias[0]).squeeze(-1),
                          atol=1e-5)


def test_a_missing_plugin_is_a_config_error_naming_it(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="plugins.*nope_module"):
        ExperimentConfig(plugins=("nope_module",))
    with pytest.raises(ConfigError, match="plugins.*does not exist"):
        ExperimentConfig(plugins=(str(tmp_path / "missing.py"),))
    broken = tmp_path / "broken.py"
    broken.write_text("raise RuntimeError('boom')\n")
    with pytest.raises(ConfigError, match="plugins.*RuntimeError: boom"):
        ExperimentConfig(plugins=(str(broken),))
    with pytest.raises(ConfigError, match="agents.*unknown agent spec token 'yournorm'"):
        ExperimentConfig(agents=("ln", "yournorm"))


def test_the_config_carries_the_plugins_to_a_fresh_process(tmp_path: Path) -> None:
    """As a Ray actor or `serve` rebuilds the config from config.json, a fresh interpreter does."""
    cfg = ExperimentConfig(agents=("mynorm", "ln"), plugins=(str(EXAMPLE),))
    path = tmp_path / "config.json"
    cfg.save(path)
    code = ("import sys; from pathlib import Path; from avtd_dist.config import ExperimentConfig; "
            "c = ExperimentConfig.load(Path(sys.argv[1])); print(c.agents, c.plugins)")
    out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, cwd=tmp_path,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert "('mynorm', 'ln')" in out.stdout


def _run_cli(tmp_path: Path, backend: str) -> list[dict]:
    run = tmp_path / f"run-{backend}"
    cmd = [sys.executable, "-m", "avtd_dist.cli", "train", "--backend", backend, "--plugins", str(EXAMPLE),
           "--agents", "ln", "res", "snp400", "mynorm", "--steps", "900", "--warmup", "200", "--utd", "1",
           "--eval-every", "450", "--eval-episodes", "1", "--mc-trajectories", "1", "--avtd.validate-every", "150",
           "--avtd.heldout-every", "1", "--sac.hidden-dims", "32", "32", "--sac.batch-size", "32",
           "--checkpoint-every", "0", "--seed", "2", "--no-progress", "--run-dir", str(run)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-4000:]
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def _check_records(records: list[dict]) -> None:
    agents = ["ln", "res", "snp400", "mynorm"]
    assert [r["env_steps"] for r in records] == [450, 900]
    last = records[-1]
    assert last["greedy_agent"] in agents and set(last["agents"]) == set(agents)
    updates = {last["agents"][name]["updates"] for name in agents}
    assert len(updates) == 1 and updates.pop() > 0  # UTD 1: every agent took the same updates.
    for name in agents:
        a = last["agents"][name]
        assert {"valid_td", "train_td", "q_gap", "eval_return", "updates", "selected_frac"} <= set(a)
        assert np.isfinite(a["valid_td"]), (name, a)


def test_a_short_avtd_run_selects_among_builtins_and_a_plugin_on_the_serial_backend(tmp_path: Path) -> None:
    _check_records(_run_cli(tmp_path, "serial"))


@pytest.mark.slow
@pytest.mark.ray
def test_a_short_avtd_run_selects_among_builtins_and_a_plugin_on_the_ray_backend(tmp_path: Path) -> None:
    _check_records(_run_cli(tmp_path, "ray"))
