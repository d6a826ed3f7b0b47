"""SAC agents, one or a fused group: `update(batch) -> info`, diagnostics, resets, save/restore.

A group of K agents (each with its own critic regularizers) is updated as one batched computation
over stacked parameters; K = 1 is the ordinary single SAC agent. The update differentiates
`losses.critic_loss`, `losses.actor_loss` and `losses.temperature_loss` with autograd; with
`compile=True` the loss computations (forward and backward) run through torch.compile.

Every agent draws its randomness (init, action noise, dropout keys) from its own torch.Generator,
outside the compiled code, so a fused group and K separate agents with the same seeds compute the
same numbers (to float rounding). Dropout's per-unit noise is a keyed hash of each unit's counter
(`networks.dropout_uniforms`), computed from those keys by its own compiled function.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from avtd_dist import losses
from avtd_dist.config import SACConfig
from avtd_dist.networks import EnsembleCritic, TanhGaussianActor, set_matmul
from avtd_dist.optim import EnsembleAdam, flatten_
from avtd_dist.specs import RegularizerSpec
from avtd_dist.types import Batch

NUM_CRITICS = 2  # Twin critics (clipped double Q).
log = logging.getLogger(__name__)

Noise = list[list[torch.Tensor | None]] | None  # Dropout noise per site and run (EnsembleCritic.draw_noise).


class CompiledOrEager:
    """`fn` through torch.compile; where compiling fails (no compiler, an unsupported device), `fn` itself.

    `fn` must be pure (no randomness, no input changed), so that a call whose compilation failed
    part-way can run again eagerly. If the eager call succeeds where the compiled one failed, the
    failure is logged once with its cause and every later call runs eagerly (`eager` turns True);
    if it fails too, its error propagates and nothing changes. `compile_seconds` holds the wall
    time of the first call (tracing and code generation).
    """

    def __init__(self, fn: Callable[..., Any], mode: str | None = None,
                 backend: str | Callable[..., Any] = "inductor") -> None:
        self.fn, self.eager = fn, False
        self.compile_seconds: float | None = None
        self.compiled = torch.compile(fn, mode=mode, backend=backend, dynamic=False)
        self.cudagraphs = mode == "reduce-overhead"

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if self.eager:
            return self.fn(*args, **kwargs)
        start = time.perf_counter() if self.compile_seconds is None else None
        try:
            if self.cudagraphs:
                torch.compiler.cudagraph_mark_step_begin()  # The previous step's outputs are consumed.
            out = self.compiled(*args, **kwargs)
        except Exception as e:  # BackendCompilerFailed (no C++ compiler, …) and the like.
            if not _is_compile_error(e):
                raise
            out = self.fn(*args, **kwargs)  # An error of the computation itself is raised here.
            cause = getattr(e, "inner_exception", None) or e.__cause__ or e
            reason = next((line for line in str(cause).splitlines() if line.strip()), "")
            log.warning("torch.compile failed for %s (%s: %s); running it eagerly",
                        getattr(self.fn, "__qualname__", self.fn), type(cause).__name__, reason)
            self.eager = True
            return out
        if start is not None:
            self.compile_seconds = time.perf_counter() - start
        return out


def _is_compile_error(e: Exception) -> bool:
    from torch._dynamo import exc  # torch.compile's error types have no public module.

    return isinstance(e, exc.TorchDynamoException)


def compile_mode(device: torch.device) -> str | None:
    """CUDA: CUDA graphs ("reduce-overhead": an update is many small kernels); CPU: inductor's default."""
    return "reduce-overhead" if device.type == "cuda" else None


class MemberControl:
    """`regularizers.AgentControl` for member m of a group (what reset rules may do)."""

    def __init__(self, group: SACGroup, m: int) -> None:
        self.group, self.m = group, m

    def reset(self) -> None:
        self.group.reset_member(self.m)

    def shrink_perturb(self, shrink: float) -> None:
        self.group.shrink_perturb_member(self.m, shrink)


class SACGroup:
    """K SAC agents updated together.

    Args:
        specs: one agent spec (its critic regularizers) per agent.
        obs_dim, act_dim: environment dimensions; actions live in [-1, 1].
        config: SAC hyperparameters.
        seeds: one seed per agent.
        device: torch device.
        compile: run the update's loss computations through torch.compile.
    """

    def __init__(self, specs: Sequence[RegularizerSpec], obs_dim: int, act_dim: int, config: SACConfig,
                 seeds: Sequence[int], device: str | torch.device = "cpu", compile: bool = False) -> None:
        if len(specs) != len(seeds):
            raise ValueError(f"{len(specs)} specs but {len(seeds)} seeds")
        self.specs, self.config, self.device = list(specs), config, torch.device(device)
        self.k, self.obs_dim, self.act_dim = len(specs), obs_dim, act_dim
        self.names = [s.name for s in specs]
        self.target_entropy = -act_dim / 2 if config.target_entropy is None else config.target_entropy
        self.generators = [torch.Generator(device=self.device).manual_seed(int(s)) for s in seeds]
        # Diagnostics draw from their own streams, so measuring never changes training.
        self.diag_generators = [torch.Generator(device=self.device).manual_seed(int(s) + 7919) for s in seeds]
        self.actor = TanhGaussianActor(self.k, obs_dim, act_dim, config.hidden_dims, config.log_std).to(self.device)
        self.critic = EnsembleCritic([s.regs for s in specs], obs_dim, act_dim, config.hidden_dims,
                                     NUM_CRITICS).to(self.device)
        set_matmul(self.actor, config.matmul)
        set_matmul(self.critic, config.matmul)
        self.log_alpha = torch.nn.Parameter(torch.zeros(self.k, device=self.device))
        for m in range(self.k):
            self._init_member(m)
        self.target_critic = copy.deepcopy(self.critic)
        self.target_critic.requires_grad_(False)
        self.critic_params = list(self.critic.parameters())
        self.actor_params = list(self.actor.parameters())
        decay = self.critic.decay_coefficients()
        self.critic_opt = EnsembleAdam(self.critic_params, self.critic.members, config.critic_lr,
                                       weight_decay={i: decay[p] for i, p in enumerate(self.critic_params)
                                                     if p in decay})
        self.actor_opt = EnsembleAdam(self.actor_params, self.k, config.actor_lr)
        self.alpha_opt = EnsembleAdam([self.log_alpha], self.k, config.temperature_lr)
        # The target critic in the online critic's flat layout: the Polyak step is one pass.
        self.target_params = list(self.target_critic.parameters())
        self.target_flat = flatten_(self.target_params)
        assert [p.shape for p in self.target_params] == [p.shape for p in self.critic_params]
        # The weight hooks' buffers (target, online), copied after each update; the output-bias mask is fixed.
        self._hook_buffers = [(t, o) for (n, t), (_, o) in zip(self.target_critic.named_buffers(),
                                                               self.critic.named_buffers(), strict=True)
                              if n != "out_bias_keep"]
        self.critic_updates = 0
        self.actor_updates = 0
        self.resets = [0] * self.k
        self.dropout_on = self.critic.dropout_on
        self.compiled = compile
        mode = compile_mode(self.device)
        self._critic_loss: Callable[..., Any] = CompiledOrEager(self.critic_loss, mode) if compile else self.critic_loss
        self._actor_loss: Callable[..., Any] = CompiledOrEager(self.actor_loss, mode) if compile else self.actor_loss
        # The dropout noise of a pass, keys to uniforms, compiled on its own: inside the losses the
        # hash was fused into every kernel that reads a mask, and their cold compile took 60.6–62.1 s
        # to the first update against 48.0 s (docs/performance.md).
        # Without CUDA graphs: a replay would overwrite the previous pass's noise, still in use.
        expand = self.critic.expand_noise
        self._expand_noise: Callable[..., Any] = CompiledOrEager(expand) if compile and self.dropout_on else expand
        self._critic_names = [n for n, _ in self.critic.named_parameters()]

    def runs_compiled(self) -> bool:
        """Whether the update's compiled losses run compiled (compile=True and none fell back to eager)."""
        fns = [f for f in (self._critic_loss, self._actor_loss) if isinstance(f, CompiledOrEager)]
        return bool(fns) and not any(f.eager for f in fns)

    def compile_seconds(self) -> dict[str, float | None]:
        """Wall time of each compiled loss's first call (tracing and code generation), where compiled."""
        return {name: f.compile_seconds if isinstance(f, CompiledOrEager) else None
                for name, f in (("critic", self._critic_loss), ("actor", self._actor_loss))}

    def member(self, m: int) -> MemberControl:
        return MemberControl(self, m)

    # ----------------------------------------------------------------- initialization and resets
    def _cpu_generator(self, m: int) -> torch.Generator:
        g = self.generators[m]
        # Init runs on the CPU generator's stream when the device is CPU; on CUDA the generator
        # lives on the device, so draw on a CPU generator seeded from it.
        if g.device.type == "cpu":
            return g
        return torch.Generator().manual_seed(int(torch.randint(2**62, (1,), generator=g, device=g.device)))

    def _init_member(self, m: int) -> None:
        g = self._cpu_generator(m)
        with torch.no_grad():
            self.actor.init_member(m, g)
            for c in range(NUM_CRITICS):
                self.critic.init_member(m * NUM_CRITICS + c, g)
            self.log_alpha[m] = math.log(self.config.init_temperature)

    def _critic_rows(self, m: int) -> slice:
        return slice(m * NUM_CRITICS, (m + 1) * NUM_CRITICS)

    def reset_member(self, m: int) -> None:
        """Re-initializes agent m from scratch: actor, critics, targets, α, optimizer states (Reset)."""
        self._init_member(m)
        sl = self._critic_rows(m)
        with torch.no_grad():
            for t, o in zip(self.target_critic.state_dict().values(), self.critic.state_dict().values()):
                if t.dim() and t.shape[0] == self.critic.members:
                    t[sl] = o[sl]
        for c in range(NUM_CRITICS):
            self.critic_opt.reset_member(m * NUM_CRITICS + c)
        self.actor_opt.reset_member(m)
        self.alpha_opt.reset_member(m)
        self.resets[m] += 1

    @torch.no_grad()
    def shrink_perturb_member(self, m: int, shrink: float) -> None:
        """θ ← shrink·θ + (1 − shrink)·θ₀′ for agent m's critics and their targets, θ₀′ a fresh
        initialization drawn from the agent's stream; buffers (spectral norm's vectors) stay."""
        sl = self._critic_rows(m)
        params = dict(self.critic.named_parameters())
        old = {n: p[sl].clone() for n, p in params.items()}
        buffers = {n: b[sl].clone() for n, b in self.critic.named_buffers()
                   if b.dim() and b.shape[0] == self.critic.members}
        g = self._cpu_generator(m)
        for c in range(NUM_CRITICS):
            self.critic.init_member(m * NUM_CRITICS + c, g)
        targets = dict(self.target_critic.named_parameters())
        for n, p in params.items():
            fresh = p[sl].clone()
            p[sl] = torch.lerp(fresh, old[n], shrink)
            targets[n][sl] = torch.lerp(fresh, targets[n][sl], shrink)
        own = dict(self.critic.named_buffers())
        for n, b in buffers.items():
            own[n][sl] = b
        self.resets[m] += 1

    # ----------------------------------------------------------------- the losses
    def _noise(self, shape: tuple[int, ...], generators: Sequence[torch.Generator]) -> torch.Tensor:
        draws = [torch.randn(shape, generator=g, device=self.device) for g in generators]
        return draws[0].unsqueeze(0) if len(draws) == 1 else torch.stack(draws)

    def _pairs(self, x: torch.Tensor) -> torch.Tensor:
        """[K, B, d] → [2K, B, d]: each agent's input to both of its critics."""
        return x.repeat_interleave(NUM_CRITICS, dim=0)

    def _q(self, critic: EnsembleCritic, obs: torch.Tensor, act: torch.Tensor, noise: Noise) -> torch.Tensor:
        """Q of every critic, [K, 2, B]."""
        return critic(self._pairs(obs), self._pairs(act), noise).view(self.k, NUM_CRITICS, -1)

    def _alpha(self) -> torch.Tensor:
        return self.log_alpha.detach().exp().unsqueeze(-1)

    def target(self, batch: Batch, next_noise: torch.Tensor, target_noise: Noise,
               backup: str | None = None) -> torch.Tensor:
        """The critic target y, [K, B] (no gradient), from the actor's a′ ~ π(·|s′) with noise ε.

        backup: "entropy" (SAC's soft backup) or "deterministic" (a′ = tanh μ, no entropy term); None:
        the training backup, `config.backup`.
        """
        with torch.no_grad():
            mean, log_std = self.actor(batch.next_obs)
            if (backup or self.config.backup) == "deterministic":
                next_act, next_logp = torch.tanh(mean), None
            else:
                next_act, next_logp = losses.tanh_gaussian_sample(mean, log_std, next_noise)
            next_q = self._q(self.target_critic, batch.next_obs, next_act, target_noise)
            return losses.critic_target(batch.reward, batch.terminated, next_q, next_logp, self._alpha(),
                                        self.config.gamma)

    def critic_loss(self, batch: Batch, next_noise: torch.Tensor, target_noise: Noise, noise: Noise,
                    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """J_Q of every agent (`losses.critic_loss`), summed, against `target`; pure in its inputs."""
        target = self.target(batch, next_noise, target_noise)
        return losses.critic_loss(self._q(self.critic, batch.obs, batch.action, noise), target)

    def actor_loss(self, obs: torch.Tensor, noise: torch.Tensor, critic_noise: Noise,
                   critic_params: dict[str, torch.Tensor] | None = None,
                   ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """J_π + J(α) of every agent (`losses.actor_loss`, `losses.temperature_loss`), summed.

        α enters J_π as a constant and log π enters J(α) as one, so one backward pass gives each
        loss's own gradients, for the actor and log α. `critic_params` (the critics' weights,
        detached), where given, stand in for the critics' own. The update passes them: otherwise the
        critics' weight gradients, which this step never uses, would be a fifth of its products,
        because a compiled graph differentiates every input that requires a gradient, and so does
        the oneDNN product's autograd formula eagerly (`products.member_mm`: a custom op's formula
        sees which inputs require a gradient, not which gradients a call asks for).
        """
        mean, log_std = self.actor(obs)
        act, logp = losses.tanh_gaussian_sample(mean, log_std, noise)
        # DroQ keeps dropout on in the critic pass of the actor loss too.
        inputs = (self._pairs(obs), self._pairs(act), critic_noise)
        q = self.critic(*inputs) if critic_params is None else torch.func.functional_call(self.critic, critic_params,
                                                                                           inputs)
        pi_loss, info = losses.actor_loss(q.view(self.k, NUM_CRITICS, -1), logp, self._alpha())
        t_loss, t_info = losses.temperature_loss(self.log_alpha, logp, self.target_entropy)
        return pi_loss + t_loss, {**info, **t_info}

    # ----------------------------------------------------------------- the update
    def _dropout_noise(self, batch: int, generators: Sequence[torch.Generator] | None, update: bool = True) -> Noise:
        """A pass's dropout noise; compiled with the update's losses, eager for the diagnostics (which
        run eagerly, on batches of varying size that would each compile anew)."""
        if generators is None or not self.dropout_on:
            return None
        expand = self._expand_noise if update else self.critic.expand_noise
        return expand(self.critic.draw_keys(generators, self.device), batch)

    def update(self, batch: Batch, update_actor: bool = True) -> dict[str, torch.Tensor]:
        """One critic update (and, when `update_actor`, one actor and temperature update).

        Args:
            batch: [K, B, ·] (one batch per agent) or [B, ·] for K = 1.
            update_actor: also take the actor and temperature step (the caller keeps the period).

        Returns:
            info: per-agent tensors [K] keyed `critic/loss`, `critic/td_error`, `critic/q`, and
            after an actor step `actor/loss`, `actor/entropy`, `alpha/value`, `alpha/loss`.
        """
        batch = batch.grouped()
        n, gens = batch.reward.shape[-1], self.generators
        self.critic.refresh()  # Spectral norm's power iteration (no gradient).
        # Each agent's stream, in order: a′ noise, the target critics' dropout, the critics' dropout
        # (DroQ: dropout stays on in the target computation).
        next_noise = self._noise((n, self.act_dim), gens)
        target_noise = self._dropout_noise(n, gens)
        noise = self._dropout_noise(n, gens)
        loss, info = self._critic_loss(batch, next_noise, target_noise, noise)
        self.critic_opt.step(_grads(loss, self.critic_params))
        losses.polyak_update(self.target_flat, self.critic_opt.flat, self.config.tau)
        with torch.no_grad():
            for t, o in self._hook_buffers:
                t.copy_(o)  # The weight hooks' running state (spectral norm's u, v) is the online critic's.
        self.critic_updates += 1
        info = dict(info)
        if update_actor:
            act_noise = self._noise((n, self.act_dim), gens)
            critic_noise = self._dropout_noise(n, gens)
            critic = {name: p.detach() for name, p in zip(self._critic_names, self.critic_params, strict=True)}
            loss, a_info = self._actor_loss(batch.obs, act_noise, critic_noise, critic)
            grads = _grads(loss, [*self.actor_params, self.log_alpha])
            self.actor_opt.step(grads[:-1])
            self.alpha_opt.step(grads[-1:])
            self.actor_updates += 1
            info.update(a_info)
        return {k: v.clone() for k, v in info.items()} if self.device.type == "cuda" and self.compiled else info

    # ----------------------------------------------------------------- acting and diagnostics
    @torch.no_grad()
    def act(self, m: int, obs: np.ndarray, deterministic: bool, generator: torch.Generator | None = None) -> np.ndarray:
        """Agent m's action for one observation or a batch [B, obs_dim]."""
        x = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        single = x.dim() == 1
        mean, log_std = self.actor.forward_member(m, x.view(1, -1) if single else x)
        if deterministic:
            a = torch.tanh(mean)
        else:
            # The caller's generator may live on the CPU while the networks are on CUDA.
            where = generator.device if generator is not None else self.device
            noise = torch.randn(mean.shape, generator=generator, device=where).to(self.device)
            a = torch.tanh(mean + log_std.exp() * noise)
        out = a.cpu().numpy()
        return out[0] if single else out

    @torch.no_grad()
    def td_error(self, batch: Batch, dropout: bool = False, backup: str | None = None) -> torch.Tensor:
        """Mean squared TD error of each agent's critics against its own target, [K].

        The batch is the same for every agent ([B, ·]); with dropout=False every critic runs as the
        deterministic function it has become, and a′ is drawn from the diagnostics streams. backup: as
        `target`'s.
        """
        return self.td_errors(batch, dropout, backup).mean(dim=1)

    @torch.no_grad()
    def td_parts(self, batch: Batch, dropout: bool = False, backup: str | None = None,
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """What a TD error compares, drawn from the diagnostic streams: each agent's twin-critic values
        [K, 2, B] and its target [K, B]."""
        batch = self.broadcast(batch)
        n = batch.reward.shape[-1]
        gens = self.diag_generators if dropout else None
        next_noise = self._noise((n, self.act_dim), self.diag_generators)
        target = self.target(batch, next_noise, self._dropout_noise(n, gens, update=False), backup)
        q = self._q(self.critic, batch.obs, batch.action, self._dropout_noise(n, gens, update=False))
        return q, target

    @torch.no_grad()
    def td_errors(self, batch: Batch, dropout: bool = False, backup: str | None = None) -> torch.Tensor:
        """`td_error` per transition: each agent's squared TD error averaged over its critics, [K, B]."""
        q, target = self.td_parts(batch, dropout, backup)
        return (q - target.unsqueeze(1)).pow(2).mean(dim=1)

    @torch.no_grad()
    def q_values(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Mean of the twin critics (dropout off), [K, B], for one shared set of (s, a)."""
        o = obs.unsqueeze(0).expand(self.k, -1, -1)
        a = act.unsqueeze(0).expand(self.k, -1, -1) if act.dim() == 2 else act
        return self._q(self.critic, o, a, None).mean(dim=1)

    @torch.no_grad()
    def q_gap(self, batch: Batch) -> torch.Tensor:
        """ΔQ = E_{s~D, a~π}[Q(s, a)] − E_{(s,a)~D}[Q(s, a)] per agent, [K] (paper, Section 3.1)."""
        mean, log_std = self.actor(self.broadcast(batch).obs)
        act, _ = losses.tanh_gaussian_sample(mean, log_std, self._noise(tuple(mean.shape[1:]), self.diag_generators))
        return self.q_values(batch.obs, act).mean(-1) - self.q_values(batch.obs, batch.action).mean(-1)

    def broadcast(self, batch: Batch) -> Batch:
        """One shared [B, ·] batch → [K, B, ·] views."""
        if batch.reward.dim() == 2:
            return batch
        return Batch(*(t.unsqueeze(0).expand(self.k, *t.shape) for t in batch))

    # ----------------------------------------------------------------- weights and state
    def actor_state(self, m: int | None = None) -> dict[str, torch.Tensor]:
        """The actor's weights (all members, or member m), detached CPU copies for the env worker."""
        sd = self.actor.state_dict()
        return {k: (v if m is None else v[m : m + 1]).detach().cpu().clone() for k, v in sd.items()}

    def state_dict(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
            "target_critic": self.target_critic.state_dict(), "log_alpha": self.log_alpha.detach().clone(),
            "critic_opt": self.critic_opt.state_dict(), "actor_opt": self.actor_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(),
            "generators": [g.get_state() for g in self.generators],
            "diag_generators": [g.get_state() for g in self.diag_generators],
            "critic_updates": self.critic_updates, "actor_updates": self.actor_updates, "resets": list(self.resets),
            "names": list(self.names),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if list(state["names"]) != self.names:
            raise ValueError(f"checkpoint holds agents {state['names']}, this group is {self.names}")
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.target_critic.load_state_dict(state["target_critic"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.alpha_opt.load_state_dict(state["alpha_opt"])
        for g, s in zip(self.generators, state["generators"]):
            g.set_state(s)
        for g, s in zip(self.diag_generators, state["diag_generators"]):
            g.set_state(s)
        self.critic_updates, self.actor_updates = state["critic_updates"], state["actor_updates"]
        self.resets = list(state["resets"])


def _grads(loss: torch.Tensor, params: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    """d loss / d params by autograd; zeros for a parameter the loss does not reach."""
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads)]
