"""Frozen, validated experiment configuration and the presets `demo`, `paper-gym`, `paper-dmc`."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

from avtd_dist.regularizers import load_plugins
from avtd_dist.runtime import MATMUL_PRECISIONS
from avtd_dist.specs import PAPER_AGENTS, SpecError, parse_agent_spec

MatmulBackend = Literal["auto", "onednn", "torch"]
MATMUL_BACKENDS: tuple[MatmulBackend, ...] = ("auto", "onednn", "torch")  # SACConfig.matmul (avtd_dist.products).


class ConfigError(Exception):
    """A configuration value that is not allowed; the message names the field."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


def _require(cond: bool, field: str, message: str) -> None:
    if not cond:
        raise ConfigError(field, message)


@dataclasses.dataclass(frozen=True, kw_only=True)
class SACConfig:
    """SAC hyperparameters (paper, Table "Hyperparameters used for the SAC algorithm")."""

    hidden_dims: tuple[int, ...] = (256, 256)
    """Hidden layer sizes of actor and critic."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the critics."""
    temperature_lr: float = 3e-4
    """Adam learning rate of log α."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak rate of the target critics, applied after every critic update."""
    batch_size: int = 256
    """Minibatch size of every update."""
    init_temperature: float = 1.0
    """Initial α."""
    target_entropy: float | None = None
    """Target entropy H̄; None means −|A|/2 (jaxrl's default)."""
    backup: Literal["entropy", "deterministic"] = "entropy"
    """Critic target: SAC's entropy backup, or a′ = tanh(mean) with no entropy term (offline analysis)."""
    log_std: Literal["clip", "tanh"] = "tanh"
    """How the policy's log-std head is bounded to [−10, 2]: "tanh" maps it through −10 + 12·(1 + tanh(x))/2
    (rl_with_resets; σ ≈ e⁻⁴ at init), "clip" clamps it (jaxrl; σ ≈ 1 at init). docs/reproduction.md §10
    measures both against rl_with_resets' published SAC returns."""
    matmul: MatmulBackend = "auto"
    """How the networks' batched products run (avtd_dist.products): onednn: on an x86 CPU (oneDNN
    enabled in torch, float32 matmul precision "highest"), each wide float32 product as one oneDNN
    product per member, everything else torch.bmm; torch: torch.bmm everywhere (on x86, MKL); auto:
    onednn on AMD CPUs with AVX-512 (Linux), where MKL takes its generic code path and oneDNN was the
    faster, torch elsewhere (docs/performance.md, "Wide products in oneDNN")."""

    def __post_init__(self) -> None:
        _require(len(self.hidden_dims) >= 1 and all(d > 0 for d in self.hidden_dims), "sac.hidden_dims",
                 f"needs positive sizes; got {self.hidden_dims}")
        for name in ("actor_lr", "critic_lr", "temperature_lr", "init_temperature"):
            value = getattr(self, name)
            _require(value > 0 and math.isfinite(value), f"sac.{name}", f"must be finite and > 0; got {value}")
        _require(self.target_entropy is None or math.isfinite(self.target_entropy), "sac.target_entropy",
                 f"must be a finite number or None; got {self.target_entropy}")
        _require(0 < self.gamma <= 1, "sac.gamma", f"must be in (0, 1]; got {self.gamma}")
        _require(0 < self.tau <= 1, "sac.tau", f"must be in (0, 1]; got {self.tau}")
        _require(self.batch_size > 0, "sac.batch_size", f"must be > 0; got {self.batch_size}")
        _require(self.backup in ("entropy", "deterministic"), "sac.backup",
                 f"must be entropy or deterministic; got {self.backup!r}")
        _require(self.log_std in ("clip", "tanh"), "sac.log_std", f"must be clip or tanh; got {self.log_std!r}")
        _require(self.matmul in MATMUL_BACKENDS, "sac.matmul",
                 f"must be one of {', '.join(MATMUL_BACKENDS)}; got {self.matmul!r}")


# On the 2-core CPU compiling the critic update takes about 25 s and saves about 1-2 ms per update.
AUTO_COMPILE_UPDATES = 50_000

SELECTION_METRICS = ("valid_td", "train_td", "q_gap", "random")


@dataclasses.dataclass(frozen=True, kw_only=True)
class AVTDConfig:
    """Model selection (paper, Algorithm 1 and Appendix "AVTD")."""

    epsilon: float = 0.1
    """Probability of acting with a uniformly random agent instead of the selected one."""
    selection: str = "valid_td"
    """valid_td | train_td | q_gap | random (ε = 1, the uniform ensemble) | fixed:<agent>."""
    heldout_every: int = 10
    """One held-out episode after every this many training episodes."""
    validate_every: int = 1000
    """Recompute every agent's selection score every this many env steps."""
    valid_samples: int | None = None
    """Held-out transitions to measure validation TD on; None: all of D_heldout."""
    train_td_samples: int = 2560
    """Training transitions sampled for train TD and ΔQ."""
    valid_dropout: bool = False
    """Keep dropout on when measuring validation TD (off: the deterministic function is measured)."""
    valid_backup: Literal["soft", "deterministic"] = "soft"
    """The target of validation and training TD: soft is SAC's own (a′ ~ π, the entropy term with each
    agent's α), as the paper's online SAC; deterministic: a′ = tanh(μ(s′)), no entropy term."""
    prune: Literal["none", "halving"] = "none"
    """Retire agents validation TD has ruled out (avtd_dist/pruning.py): none | halving (at each prune_at
    point, those worse than the best with confidence, at most half of the active ones)."""
    prune_at: tuple[float, ...] = (0.1, 0.2, 0.4)
    """When the pruning rule runs, as fractions of the step budget."""
    prune_confidence: float = 0.95
    """Level of the paired bootstrap interval an agent's validation TD must lie above the best's by."""
    min_agents: int = 2
    """The fewest agents pruning leaves active."""
    prune_blocks: int = 20
    """Contiguous blocks of D_heldout the paired bootstrap resamples."""

    def __post_init__(self) -> None:
        _require(0.0 <= self.epsilon <= 1.0, "avtd.epsilon", f"must be in [0, 1]; got {self.epsilon}")
        _require(self.selection in SELECTION_METRICS or self.selection.startswith("fixed:"), "avtd.selection",
                 f"must be one of {', '.join(SELECTION_METRICS)} or fixed:<agent>; got {self.selection!r}")
        _require(self.heldout_every >= 1, "avtd.heldout_every", f"must be ≥ 1; got {self.heldout_every}")
        _require(self.validate_every >= 1, "avtd.validate_every", f"must be ≥ 1; got {self.validate_every}")
        _require(self.valid_samples is None or self.valid_samples > 0, "avtd.valid_samples", "must be > 0 or None")
        _require(self.train_td_samples > 0, "avtd.train_td_samples", "must be > 0")
        _require(self.prune in ("none", "halving"), "avtd.prune", f"must be none or halving; got {self.prune!r}")
        object.__setattr__(self, "prune_at", tuple(float(f) for f in self.prune_at))
        _require(len(self.prune_at) > 0 and all(0.0 < f < 1.0 for f in self.prune_at), "avtd.prune_at",
                 f"needs fractions of the step budget in (0, 1); got {list(self.prune_at)}")
        _require(0.5 < self.prune_confidence < 1.0, "avtd.prune_confidence",
                 f"must be in (0.5, 1); got {self.prune_confidence}")
        _require(self.min_agents >= 1, "avtd.min_agents", f"must be ≥ 1; got {self.min_agents}")
        _require(self.prune_blocks >= 2, "avtd.prune_blocks", f"must be ≥ 2; got {self.prune_blocks}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class ServiceConfig:
    """The Ray service (docs/architecture.md); the serial backend ignores it."""

    learner_cpus: float | None = None
    """CPUs per learner actor; None: the largest equal share with which every learner fits on the
    cluster's nodes (on one machine its CPUs split evenly, fractional on a laptop)."""
    learner_gpus: float = 0.0
    """GPUs per learner actor."""
    agents_per_learner: int = 1
    """Agents per learner actor (1: one actor each; K: all in one fused learner)."""
    weight_sync_every: int = 1
    """Env steps between actor-weight syncs to the env worker."""
    tolerance: int = 0
    """Rate-limiter slack in updates (0 with weight_sync_every 1: lockstep, Algorithm 1 exactly)."""
    chunk_size: int = 256
    """Transitions per chunk handed from env worker to replay."""
    learner_checkpoint_every: int = 5000
    """Learner updates between learner checkpoints (restarts resume from them); 0: none (a restarted
    learner redoes its updates from the start)."""
    max_restarts: int = 3
    """Ray restarts of each actor before the run fails (-1: no limit)."""
    address: str | None = None
    """Ray address to join (None: start a local instance, or join RAY_ADDRESS if set)."""
    metrics_port: int | None = None
    """Prometheus exposition port on metrics_host (0: any free port); None: no endpoint."""
    metrics_host: str = "127.0.0.1"
    """Interface of the Prometheus endpoint (0.0.0.0 inside a pod, so the cluster's Prometheus can scrape)."""
    cluster_timeout_s: float = 45.0
    """Seconds the driver waits for a cluster whose GCS takes no connection before it fails the run,
    resumable (Ray's own GCS reconnect gives up after 60 s)."""

    @property
    def lockstep(self) -> bool:
        """Tolerance 0 with weights every step: the service computes what the serial runner computes."""
        return self.tolerance == 0 and self.weight_sync_every == 1

    def __post_init__(self) -> None:
        _require(self.learner_cpus is None or (self.learner_cpus > 0 and math.isfinite(self.learner_cpus)),
                 "service.learner_cpus", f"must be finite and > 0, or None; got {self.learner_cpus}")
        _require(self.learner_gpus >= 0 and math.isfinite(self.learner_gpus), "service.learner_gpus",
                 f"must be finite and ≥ 0; got {self.learner_gpus}")
        _require(self.learner_checkpoint_every >= 0, "service.learner_checkpoint_every",
                 f"must be ≥ 0 (0: no learner checkpoints); got {self.learner_checkpoint_every}")
        _require(self.max_restarts >= -1, "service.max_restarts",
                 f"must be ≥ 0, or -1 for no limit; got {self.max_restarts}")
        _require(self.agents_per_learner >= 1, "service.agents_per_learner", "must be ≥ 1")
        _require(self.weight_sync_every >= 1, "service.weight_sync_every", "must be ≥ 1")
        _require(self.tolerance >= 0, "service.tolerance", "must be ≥ 0")
        _require(self.chunk_size >= 1, "service.chunk_size", "must be ≥ 1")
        _require(self.cluster_timeout_s > 0 and math.isfinite(self.cluster_timeout_s), "service.cluster_timeout_s",
                 f"must be finite and > 0; got {self.cluster_timeout_s}")
        _require(self.metrics_port is None or 0 <= self.metrics_port <= 65535, "service.metrics_port",
                 f"must be a TCP port in [0, 65535] or None; got {self.metrics_port}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExperimentConfig:
    """One AVTD experiment; the same config runs on the serial and the Ray backend."""

    env: str = "Pendulum-v1"
    """Gymnasium id (Hopper-v5), Shimmy DMC id (dm_control/fish-swim-v0), module:Env-v0, or an env factory
    pkg.mod:make_env (a callable returning a gymnasium.Env)."""
    env_kwargs: str = "{}"
    """Keyword arguments of the environment (gymnasium.make or the factory), as a JSON object."""
    agents: tuple[str, ...] = PAPER_AGENTS
    """Agent specs (critic regularizers), e.g. ln+wd0.01 ln wd0.01 droq0.03 droq0.01."""
    plugins: tuple[str, ...] = ()
    """Modules (my_pkg.regs) or .py files that register more regularizer tokens; every process that
    builds this config (Ray actors, serve) imports them before the agents are parsed."""
    utd: int = 1
    """Critic updates per training transition, per agent."""
    actor_update_period: int = 1
    """Actor and temperature update once per this many critic updates."""
    steps: int = 10_000
    """Environment steps in all (held-out episodes count)."""
    warmup: int = 1_000
    """Random actions, and no updates, until the training buffer holds this many transitions."""
    seed: int = 0
    """Seeds every component (each derives its own generator from it)."""
    eval_every: int = 1_000
    """Env steps between evaluations (one metrics.jsonl line each)."""
    eval_episodes: int = 10
    """Deterministic-policy episodes per evaluation."""
    eval_all_agents: bool = False
    """Evaluate every agent's own policy too, not only the selected one (costs K× the episodes)."""
    eval_video: int = 0
    """Record this many episodes of the selected agent's deterministic policy (the first agent's while none
    is selected) at each evaluation, as MP4 files in RUN_DIR/videos (the [video] extra and a renderer)."""
    mc_trajectories: int = 10
    """Trajectories for the Monte-Carlo bias of each evaluated agent: the first of its evaluation
    episodes, so at most eval_episodes."""
    checkpoint_every: int = 10_000
    """Env steps between checkpoints (taken at the next episode boundary); 0 disables."""
    backend: Literal["serial", "ray"] = "serial"
    """serial: one process, Algorithm 1 exactly; ray: the actor-learner service."""
    run_dir: str | None = None
    """Run directory; None makes runs/<env>-<seed>-<time>."""
    device: str = "cpu"
    """torch device of the learners (cpu, cuda)."""
    compile: Literal["auto", "on", "off"] = "auto"
    """torch.compile the learners' update; auto: on CUDA, and on a CPU when each agent's planned updates
    (utd × (steps − warmup)) reach AUTO_COMPILE_UPDATES, enough to repay the compile time (tens of seconds)."""
    torch_threads: int | None = None
    """torch intra-op threads; None: the CPU share of the process (all cores for serial)."""
    matmul_precision: Literal["highest", "high", "medium"] = "highest"
    """torch.set_float32_matmul_precision of every process that runs the networks: highest (float32
    products); high (TF32 on CUDA); medium (on CPUs whose oneDNN has bf16 kernels, e.g. AMX: bfloat16
    inputs with float32 accumulation, faster and less exact; on CUDA the same as high)."""
    progress: bool = True
    """Show a progress bar."""
    wandb_project: str | None = None
    """Also log every record to Weights & Biases under this project (the [wandb] extra; WANDB_MODE=offline
    keeps the run on disk, in RUN_DIR/wandb)."""
    sac: SACConfig = SACConfig()
    avtd: AVTDConfig = AVTDConfig()
    service: ServiceConfig = ServiceConfig()

    def __post_init__(self) -> None:
        object.__setattr__(self, "plugins", tuple(self.plugins))
        try:
            load_plugins(self.plugins)
        except SpecError as e:
            raise ConfigError("plugins", str(e)) from None
        agents = tuple(a.strip() for item in self.agents for a in item.split(",") if a.strip())
        object.__setattr__(self, "agents", agents)
        _require(len(agents) >= 1, "agents", "needs at least one agent spec")
        parsed = []
        for spec in agents:
            try:
                parsed.append(parse_agent_spec(spec))
            except SpecError as e:
                raise ConfigError("agents", str(e)) from None
        _require(len(set(agents)) == len(agents), "agents", f"names must be distinct; got {agents}")
        _require(self.utd >= 1, "utd", f"must be a positive integer; got {self.utd}")
        _require(self.actor_update_period >= 1, "actor_update_period", f"must be ≥ 1; got {self.actor_update_period}")
        _require(self.steps >= 1, "steps", f"must be ≥ 1; got {self.steps}")
        _require(self.warmup >= 0, "warmup", f"must be ≥ 0; got {self.warmup}")
        _require(self.eval_every >= 1, "eval_every", f"must be ≥ 1; got {self.eval_every}")
        _require(self.eval_episodes >= 1, "eval_episodes", f"must be ≥ 1; got {self.eval_episodes}")
        _require(self.mc_trajectories >= 1, "mc_trajectories", f"must be ≥ 1; got {self.mc_trajectories}")
        _require(self.eval_video >= 0, "eval_video", f"must be ≥ 0; got {self.eval_video}")
        _require(self.checkpoint_every >= 0, "checkpoint_every", f"must be ≥ 0; got {self.checkpoint_every}")
        _require(self.backend in ("serial", "ray"), "backend", f"must be serial or ray; got {self.backend!r}")
        _require(self.device == "cpu" or self.device.startswith("cuda"), "device",
                 f"must be cpu or cuda[:N]; got {self.device!r}")
        _require(self.compile in ("auto", "on", "off"), "compile", f"must be auto, on or off; got {self.compile!r}")
        _require(self.torch_threads is None or self.torch_threads >= 1, "torch_threads", "must be ≥ 1")
        _require(self.matmul_precision in MATMUL_PRECISIONS, "matmul_precision",
                 f"must be one of {', '.join(MATMUL_PRECISIONS)}; got {self.matmul_precision!r}")
        try:
            options = json.loads(self.env_kwargs)
        except json.JSONDecodeError as e:
            raise ConfigError("env_kwargs", f"must be a JSON object; got {self.env_kwargs!r} ({e})") from None
        _require(isinstance(options, dict), "env_kwargs", f"must be a JSON object; got {self.env_kwargs!r}")
        for p in parsed:
            message = p.check(tuple(self.sac.hidden_dims))
            _require(message is None, "sac.hidden_dims", f"{message}; got {self.sac.hidden_dims}")
        if self.avtd.prune != "none":
            _require(self.avtd.selection in ("valid_td", "train_td", "q_gap"), "avtd.prune",
                     f"needs a selection by scores (valid_td, train_td or q_gap); got {self.avtd.selection!r}")
            _require(self.avtd.min_agents <= len(agents), "avtd.min_agents",
                     f"must be at most the {len(agents)} agents for pruning to keep them; got {self.avtd.min_agents}")
        sel = self.avtd.selection
        if sel.startswith("fixed:"):
            _require(sel[len("fixed:"):] in agents, "avtd.selection",
                     f"fixed:<agent> must name one of the agents {', '.join(agents)}; got {sel!r}")

    @property
    def env_options(self) -> dict[str, Any]:
        """`env_kwargs` as a dict."""
        return dict(json.loads(self.env_kwargs))

    @property
    def compiles(self) -> bool:
        """Whether the learners torch.compile their update."""
        if self.compile != "auto":
            return self.compile == "on"
        return self.device.startswith("cuda") or self.utd * max(0, self.steps - self.warmup) >= AUTO_COMPILE_UPDATES

    @property
    def epsilon(self) -> float:
        """The ε actually applied: 1 for `random` (uniform ensemble), 0 for `fixed:`."""
        if self.avtd.selection == "random":
            return 1.0
        if self.avtd.selection.startswith("fixed:"):
            return 0.0
        return self.avtd.epsilon

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(data: dict[str, Any]) -> ExperimentConfig:
        data = dict(data)
        sub = {"sac": SACConfig, "avtd": AVTDConfig, "service": ServiceConfig}
        for key, cls in sub.items():
            if key in data:
                fields = dict(data[key])
                if key == "sac" and "hidden_dims" in fields:
                    fields["hidden_dims"] = tuple(fields["hidden_dims"])
                data[key] = cls(**fields)
        for key in ("agents", "plugins"):
            if key in data:
                data[key] = tuple(data[key])
        known = {f.name for f in dataclasses.fields(ExperimentConfig)}
        unknown = set(data) - known
        _require(not unknown, "config", f"unknown fields {sorted(unknown)}")
        return ExperimentConfig(**data)

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @staticmethod
    def load(path: Path) -> ExperimentConfig:
        return ExperimentConfig.from_dict(json.loads(path.read_text()))


PRESETS: dict[str, ExperimentConfig] = {
    # Learns in about ten minutes on 2 CPU cores: Pendulum swings up after ~3k steps.
    "demo": ExperimentConfig(
        env="Pendulum-v1", agents=("ln", "wd0.01", "droq0.01"), utd=2, steps=6_000, warmup=500,
        eval_every=1_000, eval_episodes=5, checkpoint_every=2_000,
        avtd=AVTDConfig(validate_every=250),
    ),
    # Gym setting (paper, Appendix): UTD 20, actor once per 20 critic updates, 5k warm-up, 300k steps.
    "paper-gym": ExperimentConfig(
        env="Hopper-v5", agents=PAPER_AGENTS, utd=20, actor_update_period=20, steps=300_000, warmup=5_000,
        eval_every=5_000, eval_episodes=10,
    ),
    # DMC setting (paper, Appendix): UTD 9, actor every critic update, 10k warm-up, 1M steps.
    "paper-dmc": ExperimentConfig(
        env="dm_control/fish-swim-v0", agents=PAPER_AGENTS, utd=9, actor_update_period=1, steps=1_000_000,
        warmup=10_000, eval_every=10_000, eval_episodes=10,
    ),
}


def learner_groups(config: ExperimentConfig) -> list[list[int]]:
    """The agents of each learner: up to `service.agents_per_learner` consecutive agents, a new group
    wherever the critic body changes (a fused group stacks critics of one shape)."""
    bodies = [parse_agent_spec(a).architecture for a in config.agents]
    groups: list[list[int]] = []
    for i, body in enumerate(bodies):
        if groups and len(groups[-1]) < config.service.agents_per_learner and bodies[groups[-1][0]] == body:
            groups[-1].append(i)
        else:
            groups.append([i])
    return groups


def preset(name: str) -> ExperimentConfig:
    if name not in PRESETS:
        raise ConfigError("preset", f"unknown preset {name!r}; allowed: {', '.join(PRESETS)}")
    return PRESETS[name]


def require_extra(module: str, extra: str, field: str, feature: str) -> None:
    """ConfigError naming the extra to install when `feature` needs `module` and it is not installed."""
    import importlib.util

    if importlib.util.find_spec(module) is None:
        raise ConfigError(field, f"{feature} needs the [{extra}] extra: pip install 'avtd-dist[{extra}]'")


class UsageError(Exception):
    """Bad command-line input that is not a config field (the CLI prints it as one line, exit code 2)."""


def parse_args(argv: Sequence[str], prog: str = "avtd-dist train") -> tuple[ExperimentConfig, bool]:
    """A config from command-line arguments: --preset NAME (default demo) and --dry-run, then any
    field overriding the preset (`--utd 20 --sac.batch-size 128`). Returns (config, dry_run)."""
    import argparse

    import tyro

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default="demo")
    pre.add_argument("--dry-run", action="store_true")
    known, rest = pre.parse_known_args(list(argv))
    base = preset(known.preset)
    config = tyro.cli(ExperimentConfig, default=base, args=rest, prog=prog,
                      description="Train AVTD. Fields override the preset (--preset demo|paper-gym|paper-dmc); "
                      "--dry-run prints the resolved config and exits.")
    return config, known.dry_run


def check_environment(config: ExperimentConfig) -> None:
    """Checks what the dataclasses cannot without the environment, before anything starts: the id is
    registered and the environment builds with a bounded continuous action space, and a CUDA device is
    there if one is asked for. ConfigError naming the field."""
    from avtd_dist.envs import UnknownEnvError, check_env_id, make_env

    if config.backend == "ray":
        require_extra("ray", "ray", "backend", "--backend ray")
    if config.service.metrics_port is not None:
        require_extra("prometheus_client", "observability", "service.metrics_port", "the Prometheus endpoint")
    if config.env.startswith("dm_control/"):
        require_extra("shimmy", "dmc", "env", "a DMC task")
    if config.eval_video:
        require_extra("moviepy", "video", "eval_video", "recording evaluation videos")
    if config.wandb_project:
        require_extra("wandb", "wandb", "wandb_project", "logging to Weights & Biases")
    if config.device.startswith("cuda") and config.backend == "serial":
        # The serial runner trains in this process. (A Ray run's learners train on the nodes the placement
        # gives them GPUs on; the driver's machine may have none.)
        import torch

        if not torch.cuda.is_available():
            raise ConfigError("device", f"{config.device}: this machine has no CUDA device torch {torch.__version__} "
                                        f"can use (CUDA build: {torch.version.cuda or 'no'})")
        index = int(config.device.partition(":")[2] or 0)
        if index >= torch.cuda.device_count():
            raise ConfigError("device", f"{config.device}: there are {torch.cuda.device_count()} CUDA devices")
    try:
        check_env_id(config.env)
        make_env(config.env, None, config.env_options).close()
    except (UnknownEnvError, ValueError) as e:
        field = "env_kwargs" if "env_kwargs" in str(e) else "env"
        raise ConfigError(field, str(e)) from None
