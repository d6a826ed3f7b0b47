"""SAC agents, one or a fused group: `update(batch) -> info`, diagnostics, resets, save/restore.

A group of K agents (each with its own critic regularizer) is updated as one batched computation;
K = 1 is the ordinary single SAC agent. Every agent draws its randomness (init, action noise,
dropout masks) from its own torch.Generator seeded from its seed, so a fused group and K separate
agents with the same seeds compute the same numbers.
"""

from __future__ import annotations

import copy
import logging
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from avtd_dist import losses, mlp_kernel, native
from avtd_dist.config import SACConfig
from avtd_dist.networks import EnsembleCritic, TanhGaussianActor
from avtd_dist.nograd import no_grad
from avtd_dist.optim import EnsembleAdam, flatten_
from avtd_dist.specs import RegularizerSpec
from avtd_dist.types import Batch

NUM_CRITICS = 2  # Twin critics (clipped double Q).
log = logging.getLogger(__name__)


class CompiledOrEager:
    """`fn` through torch.compile; where compiling fails (no compiler, an unsupported device), `fn` itself.

    `fn` must be pure (no randomness, no input changed), so that a call whose compilation failed
    part-way can run again eagerly. If the eager call succeeds where the compiled one failed, the
    failure is logged once with its cause and every later call runs eagerly (`eager` turns True);
    if it fails too, its error propagates and nothing changes.
    """

    def __init__(self, fn: Callable[..., Any], backend: str | Callable[..., Any] = "inductor") -> None:
        self.fn, self.compiled, self.eager = fn, torch.compile(fn, backend=backend), False

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if self.eager:
            return self.fn(*args, **kwargs)
        try:
            return self.compiled(*args, **kwargs)
        except torch._dynamo.exc.TorchDynamoException as e:  # BackendCompilerFailed and the like.
            out = self.fn(*args, **kwargs)  # An error of the computation itself is raised here.
            cause = getattr(e, "inner_exception", None) or e.__cause__ or e
            reason = next((line for line in str(cause).splitlines() if line.strip()), "")
            log.warning("torch.compile failed for %s (%s: %s); running it eagerly",
                        getattr(self.fn, "__qualname__", self.fn), type(cause).__name__, reason)
            self.eager = True
            return out



class SACGroup:
    """K SAC agents updated together.

    Args:
        specs: one critic regularizer per agent.
        obs_dim, act_dim: environment dimensions; actions live in [-1, 1].
        config: SAC hyperparameters.
        seeds: one seed per agent.
        device: torch device.
        compile: run the networks' forward computation (`kernel_forward`) through torch.compile.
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
        self.actor = TanhGaussianActor(self.k, obs_dim, act_dim, config.hidden_dims).to(self.device)
        self.critic = EnsembleCritic(specs, obs_dim, act_dim, config.hidden_dims, NUM_CRITICS).to(self.device)
        self.log_alpha = torch.nn.Parameter(torch.zeros(self.k, device=self.device))
        for m in range(self.k):
            self._init_member(m)
        self.target_critic = copy.deepcopy(self.critic)
        self.target_critic.requires_grad_(False)
        if compile:
            for net in (self.critic, self.target_critic, self.actor):
                net.kernel_forward = CompiledOrEager(mlp_kernel.forward)
        self.critic_params = list(self.critic.parameters())
        self.target_params = list(self.target_critic.parameters())
        self.actor_params = list(self.actor.parameters())
        names = [n for n, _ in self.critic.named_parameters()]
        decay = self.critic.decay_mask()
        self.critic_opt = EnsembleAdam(self.critic_params, self.critic.members, config.critic_lr,
                                       weight_decay={names.index(n): wd for n, wd in decay.items()})
        self.actor_opt = EnsembleAdam(self.actor_params, self.k, config.actor_lr)
        self.alpha_opt = EnsembleAdam([self.log_alpha], self.k, config.temperature_lr)
        # The target critic in the online critic's flat layout: the Polyak step is one pass.
        self.target_flat = flatten_(self.target_params)
        assert [p.shape for p in self.target_params] == [p.shape for p in self.critic_params]
        self.critic_updates = 0
        self.actor_updates = 0
        self.resets = [0] * self.k
        self.dropout_on = any(s.dropout > 0 for s in specs)

    def runs_compiled(self) -> bool:
        """Whether every network's forward computation runs compiled (compile=True, none fell back)."""
        kernels = [vars(net).get("kernel_forward") for net in (self.critic, self.target_critic, self.actor)]
        return all(isinstance(k, CompiledOrEager) and not k.eager for k in kernels)

    # ----------------------------------------------------------------- initialization and resets
    def _init_member(self, m: int) -> None:
        g = self.generators[m]
        with torch.no_grad():
            # Init runs on the CPU generator's stream when the device is CPU; on CUDA the
            # generator lives on the device, so draw on a CPU generator seeded from it.
            if g.device.type == "cpu":
                cpu_g = g
            else:
                cpu_g = torch.Generator().manual_seed(int(torch.randint(2**62, (1,), generator=g, device=g.device)))
            self.actor.init_member(m, cpu_g)
            for c in range(NUM_CRITICS):
                self.critic.init_member(m * NUM_CRITICS + c, cpu_g)
            self.log_alpha[m] = math.log(self.config.init_temperature)

    def reset_member(self, m: int) -> None:
        """Re-initializes agent m from scratch: actor, critics, targets, α, optimizer states (Reset)."""
        self._init_member(m)
        sl = slice(m * NUM_CRITICS, (m + 1) * NUM_CRITICS)
        with torch.no_grad():
            for t, o in zip(self.target_critic.state_dict().values(), self.critic.state_dict().values()):
                if t.dim() and t.shape[0] == self.critic.members:
                    t[sl] = o[sl]
        for c in range(NUM_CRITICS):
            self.critic_opt.reset_member(m * NUM_CRITICS + c)
        self.actor_opt.reset_member(m)
        self.alpha_opt.reset_member(m)
        self.resets[m] += 1

    # ----------------------------------------------------------------- the update
    def _noise(self, shape: tuple[int, ...], generators: Sequence[torch.Generator]) -> torch.Tensor:
        draws = [torch.randn(shape, generator=g, device=self.device) for g in generators]
        return draws[0].unsqueeze(0) if len(draws) == 1 else torch.stack(draws)

    def _pairs(self, x: torch.Tensor) -> torch.Tensor:
        """[K, B, d] → [2K, B, d]: each agent's input to both of its critics."""
        return x.repeat_interleave(NUM_CRITICS, dim=0) if self.k > 1 else x.expand(NUM_CRITICS, -1, -1)

    def _q(self, critic: EnsembleCritic, obs: torch.Tensor, act: torch.Tensor,
           generators: Sequence[torch.Generator] | None) -> torch.Tensor:
        """Q of every critic, [K, 2, B]."""
        q = critic(self._pairs(obs), self._pairs(act), generators)
        return q.view(self.k, NUM_CRITICS, -1)

    @no_grad
    def _target(self, batch: Batch, dropout: Sequence[torch.Generator] | None,
                noise: Sequence[torch.Generator]) -> torch.Tensor:
        """The critic target y, [K, B] (no gradient); a′ noise drawn from `noise`."""
        head, _ = self.actor.run_head(batch.next_obs)
        if self.config.backup == "deterministic":
            next_act, next_logp = torch.tanh(head[..., : self.act_dim]), None
        else:
            eps = self._noise((head.shape[1], self.act_dim), noise)
            next_act, next_logp = self.actor.sample(head, eps)
        next_q = self._q(self.target_critic, batch.next_obs, next_act, dropout)
        if native.usable(batch.reward, batch.terminated, next_q, next_logp, self.log_alpha):
            return native.sac_target(batch.reward, batch.terminated, next_q, next_logp, self.log_alpha,
                                     self.config.gamma)
        alpha = self.log_alpha.exp().unsqueeze(-1)
        return losses.critic_target(batch.reward, batch.terminated, next_q, next_logp, alpha, self.config.gamma)

    def update(self, batch: Batch, update_actor: bool = True) -> dict[str, torch.Tensor]:
        """One critic update (and, every `actor_update_period`, one actor and temperature update).

        Args:
            batch: [K, B, ·] (one batch per agent) or [B, ·] for K = 1.
            update_actor: also take the actor and temperature step (the caller keeps the period).

        Returns:
            info: per-agent tensors [K] keyed `critic/loss`, `critic/td_error`, `critic/q`, and
            after an actor step `actor/loss`, `actor/entropy`, `alpha/value`, `alpha/loss`.
        """
        batch = batch.grouped()
        dropout = self.generators if self.dropout_on else None
        # No autograd graph: the losses' gradients are closed-form and the networks' backward
        # passes are chained by hand (critic_grads, actor_grads).
        with torch.no_grad():
            self.critic.power_iteration()
            # DroQ: dropout stays on in the target computation.
            target = self._target(batch, dropout, self.generators)
            # The gradients go straight into the optimizers' flat buffers (`out`).
            grads, info = self.critic_grads(batch, target, dropout, out=self.critic_opt.grads)
            self.critic_opt.step(grads)
            losses.polyak_update([self.target_flat], [self.critic_opt.flat], self.config.tau)
            if self.critic.sn_mode != "none":
                self.target_critic.sn_u.copy_(self.critic.sn_u)
                self.target_critic.sn_v.copy_(self.critic.sn_v)
            self.critic_updates += 1
            if update_actor:
                info.update(self._update_actor(batch.obs, dropout))
        return info

    @no_grad
    def critic_grads(self, batch: Batch, target: torch.Tensor, dropout: Sequence[torch.Generator] | None,
                     out: Sequence[torch.Tensor] | None = None) -> tuple[list[torch.Tensor], dict[str, torch.Tensor]]:
        """d J_Q / d(critic parameters) against `target` ([K, B]), and the loss's info.

        dJ_Q/dQ is closed-form (losses.critic_loss_grad; losses.critic_loss is the loss it
        differentiates), then back-propagated by the critic's hand-written backward. `out`: where
        to write the gradients (shaped as the parameters), else new tensors.
        """
        q, tape = self.critic.run(self._pairs(batch.obs), self._pairs(batch.action), dropout)
        qs = q.view(self.k, NUM_CRITICS, -1)
        # The losses' arithmetic in the C kernel where it runs (native.sac_*), else as torch operations.
        if native.usable(qs, target):
            grad_q, info = native.sac_critic_grad(qs, target)
        else:
            grad_q, info = losses.critic_loss_grad(qs, target)
        return self.critic.grads(tape, grad_q.view(q.shape), out=out), info

    @no_grad
    def actor_grads(self, obs: torch.Tensor, dropout: Sequence[torch.Generator] | None,
                    out: Sequence[torch.Tensor] | None = None,
                    ) -> tuple[list[torch.Tensor], torch.Tensor, dict[str, torch.Tensor]]:
        """d J_π / d(actor parameters) (losses.actor_loss), log π of the sampled actions, and the info.

        Draws the actions' noise, then (DroQ) the critics' dropout masks, from the agents' streams.
        `out`: where to write the gradients (shaped as the parameters), else new tensors.
        """
        head, actor_tape = self.actor.run_head(obs)
        noise = self._noise((head.shape[1], self.act_dim), self.generators)
        act, logp = self.actor.sample(head, noise)
        # DroQ keeps dropout on in the critic pass of the actor loss too.
        q, critic_tape = self.critic.run(self._pairs(obs), self._pairs(act), dropout)
        qs = q.view(self.k, NUM_CRITICS, -1)
        if native.usable(qs, logp, self.log_alpha):
            grad_q, grad_logp, info = native.sac_actor_grad(qs, logp, self.log_alpha)
        else:
            grad_q, grad_logp, info = losses.actor_loss_grads(qs, logp, self.log_alpha.exp().unsqueeze(-1))
        # Each agent's action feeds both of its critics: their gradients add up.
        grad_act = self.critic.action_grad(critic_tape, grad_q.view(q.shape))
        grad_act = grad_act.view(self.k, NUM_CRITICS, *grad_act.shape[1:]).sum(1)
        grad_head = self.actor.sample_grad(head, noise, act, grad_act, grad_logp)
        return self.actor.grads(actor_tape, grad_head, out=out), logp, info

    def _update_actor(self, obs: torch.Tensor, dropout: Sequence[torch.Generator] | None) -> dict[str, torch.Tensor]:
        grads, logp, info = self.actor_grads(obs, dropout, out=self.actor_opt.grads)
        self.actor_opt.step(grads)
        # The entropy the actor's info holds is the temperature loss's (-mean log π of these actions).
        _, t_info = losses.temperature_loss_of_entropy(self.log_alpha, info["actor/entropy"], self.target_entropy)
        # J(α) = α·(H − H̄) per agent with α = exp(log α), so dJ/d log α is J itself.
        self.alpha_opt.step([t_info["alpha/loss"]])
        self.actor_updates += 1
        info.update(t_info)
        return info

    # ----------------------------------------------------------------- acting and diagnostics
    @no_grad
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

    @no_grad
    def td_error(self, batch: Batch, dropout: bool = False) -> torch.Tensor:
        """Mean squared TD error of each agent's critics against its own target, [K].

        The batch is the same for every agent ([B, ·]); with dropout=False every critic runs as the
        deterministic function it has become, and a′ is drawn from the diagnostics streams.
        """
        batch = self.broadcast(batch)
        gens = self.diag_generators if dropout and self.dropout_on else None
        target = self._target(batch, gens, self.diag_generators)
        q = self._q(self.critic, batch.obs, batch.action, gens)
        return (q - target.unsqueeze(1)).pow(2).mean(dim=(1, 2))

    @no_grad
    def q_values(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Mean of the twin critics (dropout off), [K, B], for one shared set of (s, a)."""
        o = obs.unsqueeze(0).expand(self.k, -1, -1)
        a = act.unsqueeze(0).expand(self.k, -1, -1) if act.dim() == 2 else act
        return self._q(self.critic, o, a, None).mean(dim=1)

    @no_grad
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
