"""The driver: connects to Ray, places the actors, logs each evaluation, stops everything cleanly.

`run_service(config, run_dir, resume)` is what `avtd-dist train|resume --backend ray` runs. The run
directory is the serial runner's (config.json, metrics.jsonl with the same records, checkpoints/):
the replay's segments and the learners' checkpoints live in checkpoints/, so a stopped or killed
run resumes with `avtd-dist resume RUN_DIR` to its exact step budget.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import ray
from ray.exceptions import GetTimeoutError, RayActorError, RaySystemError, RayTaskError

from avtd_dist import rundir
from avtd_dist.config import ExperimentConfig, learner_groups
from avtd_dist.envs import env_dims, make_env
from avtd_dist.service import placement
from avtd_dist.service.blocks import default_block_size
from avtd_dist.service.env_worker import EnvWorker
from avtd_dist.service.evaluator import EvaluatorActor
from avtd_dist.service.learner_actor import LearnerActor
from avtd_dist.service.replay_actor import ReplayActor
from avtd_dist.service.selector_actor import SelectorActor

CALL_DEADLINE_S = 600.0  # How long the driver retries an actor that is restarting before it gives up.
EXIT_CLUSTER_GONE = 3


class ServiceError(RuntimeError):
    """The service cannot go on (an actor out of restarts, the cluster gone); the run directory is resumable."""


def connect(config: ExperimentConfig) -> bool:
    """Joins `service.address` / RAY_ADDRESS, or starts a local instance; True if this process started Ray."""
    if ray.is_initialized():
        return False
    address = config.service.address or os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address, logging_level=logging.WARNING)
        return False
    # A local instance on loopback only; ray.init() (Ray's local_mode is deprecated and not used).
    # address="local": always a new instance, never one found through /tmp/ray/ray_current_cluster.
    # Ray-private `_node_ip_address`: ray.init has no public argument that keeps a local instance on loopback.
    ray.init(address="local", include_dashboard=False, logging_level=logging.WARNING, _node_ip_address="127.0.0.1")
    return True


def call(ref_factory: Any, what: str, timeout: float = 120.0, deadline_s: float = CALL_DEADLINE_S) -> Any:
    """ray.get(ref_factory()), retried while the actor restarts (its handle stays valid)."""
    deadline = time.monotonic() + deadline_s
    while True:
        try:
            return ray.get(ref_factory(), timeout=timeout)
        except (RayActorError, GetTimeoutError) as e:
            if "creation task" in str(e):  # Its constructor raised: Ray does not restart it, so fail now.
                raise ServiceError(f"{what}: {e}") from None
            if time.monotonic() > deadline:
                raise ServiceError(f"{what}: no answer for {deadline_s:.0f}s ({type(e).__name__}: {e})") from None
            time.sleep(0.5)


def last_line(e: BaseException) -> str:
    """A task error's last non-empty line, which names the exception (its remote traceback precedes it)."""
    return next((line.strip() for line in reversed(str(e).splitlines()) if line.strip()), type(e).__name__)


class Service:
    """The actors of one run. `start()` places them; `run()` drives the run to its budget; `stop()` ends it."""

    def __init__(self, config: ExperimentConfig, run_dir: Path, block_size: int | None = None) -> None:
        # Absolute: the actors, on whatever node and working directory, write into this same directory.
        self.config, self.run_dir = config, Path(run_dir).resolve()
        env = make_env(config.env, config.seed, config.env_options)
        self.obs_dim, self.act_dim = env_dims(env)
        env.close()
        self.block_size = block_size or default_block_size(self.obs_dim, self.act_dim)
        self.log = rundir.MetricsLog(self.run_dir)
        self.groups = learner_groups(config)
        self.stop_requested = False
        self.stop_signal: int | None = None  # The signal that asked for the stop.
        self.env_steps_reached = 0  # As the env worker last said (its final status once stopped).
        self.started = time.time()
        self.last_record: dict[str, Any] = {}
        self.handles: list[Any] = []
        self.replay: Any = None  # Actor handles (Ray's types say little; Any keeps mypy honest here).
        self.learners: list[Any] = []
        self.released: set[int] = set()  # Learners pruning ended (their actors are gone).
        self.learner_threads: list[int] = []  # Each learner's torch threads.
        self.env_worker: Any = None
        self.selector: Any = None
        self.evaluator: Any = None

    def start(self) -> None:
        cfg, sv = self.config, self.config.service
        nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
        p = placement.plan(cfg, nodes)  # ConfigError before any actor starts.
        ckpt = self.run_dir / rundir.CHECKPOINTS
        c = cfg.to_dict()
        common = {"max_restarts": sv.max_restarts, "max_task_retries": 0}
        tag = uuid.uuid4().hex[:8]
        names = {"replay": f"avtd-replay-{tag}", "env": f"avtd-env-{tag}",
                 "learners": [f"avtd-learner{j}-{tag}" for j in range(len(self.groups))]}
        self.replay = ray.remote(ReplayActor).options(num_cpus=p.small["replay"], max_concurrency=32,
                                                      name=names["replay"], **common).remote(
            self.obs_dim, self.act_dim, cfg.steps, str(ckpt / rundir.REPLAY_DIR), self.block_size)
        threads = cfg.torch_threads or p.torch_threads
        self.learner_threads = [threads] * len(self.groups)
        self.learners = [
            ray.remote(LearnerActor).options(num_cpus=p.learner_cpus, num_gpus=p.learner_gpus, max_concurrency=8,
                                             name=names["learners"][j], **common).remote(
                c, j, g, self.obs_dim, self.act_dim, self.block_size, str(ckpt), names["replay"], threads)
            for j, g in enumerate(self.groups)]
        self.env_worker = ray.remote(EnvWorker).options(num_cpus=p.small["env_worker"], max_concurrency=4,
                                                        name=names["env"], **common).remote(
            c, names["replay"], names["learners"])
        watched = {"replay": names["replay"], "env_worker": names["env"], "selector": f"avtd-selector-{tag}",
                   "evaluator": f"avtd-eval-{tag}", **{f"learner{j}": n for j, n in enumerate(names["learners"])}}
        self.selector = ray.remote(SelectorActor).options(num_cpus=p.small["selector"], max_concurrency=4,
                                                          name=watched["selector"], **common).remote(
            c, names["learners"], names["env"], watched, str(self.run_dir))
        self.evaluator = ray.remote(EvaluatorActor).options(num_cpus=p.small["evaluator"],
                                                            name=watched["evaluator"], **common).remote(
            c, self.obs_dim, self.act_dim, names["learners"])
        self.handles = [self.replay, *self.learners, self.env_worker, self.selector, self.evaluator]
        # Fail here, not later, if an actor cannot start at all (bad environment on a worker node…).
        for h in self.handles:
            call(lambda h=h: h.pid.remote(), "starting the service's actors", deadline_s=300)
        if sv.metrics_port is not None:  # The selector serves it; with port 0 this says which port it got.
            print(f"metrics: {call(lambda: self.selector.metrics_url.remote(), 'selector')}", file=sys.stderr)

    def pids(self) -> dict[str, int]:
        names = ["replay", *[f"learner{j}" for j in range(len(self.learners))], "env_worker", "selector", "evaluator"]
        gone = {f"learner{j}" for j in self.released}
        return {n: call(lambda h=h: h.pid.remote(), n) for n, h in zip(names, self.handles, strict=True)
                if n not in gone}

    def active_learners(self) -> list[tuple[int, Any]]:
        return [(j, h) for j, h in enumerate(self.learners) if j not in self.released]

    def release_ended(self) -> list[int]:
        """Ends the learners whose agents pruning all retired: each writes its final checkpoint, its
        actor is killed (Ray frees its CPUs and GPUs), and the learners left on its node take its torch
        threads. The learners released now."""
        if self.config.avtd.prune == "none":
            return []
        ended = [j for j in call(lambda: self.selector.status.remote(), "selector")["ended"] if j not in self.released]
        for j in ended:
            h = self.learners[j]
            node = call(lambda h=h: h.node_id.remote(), f"learner {j}")
            call(lambda h=h: h.stop.remote(), f"learner {j}", timeout=300)
            ray.kill(h, no_restart=True)
            self.released.add(j)
            same_node = [(i, g) for i, g in self.active_learners()
                         if call(lambda g=g: g.node_id.remote(), f"learner {i}") == node]
            freed = self.learner_threads[j]
            for n, (i, g) in enumerate(same_node):
                self.learner_threads[i] += freed // len(same_node) + (1 if n < freed % len(same_node) else 0)
                call(lambda g=g, t=self.learner_threads[i]: g.set_threads.remote(t), f"learner {i}")
            print(f"avtd-dist: learner {j} ({', '.join(self.config.agents[a] for a in self.groups[j])}) retired; "
                  f"its {freed} threads go to learners {[i for i, _ in same_node]}", file=sys.stderr)
        return ended

    # ----------------------------------------------------------------- the run
    def _log_points(self) -> None:
        logged = self.last_record.get("env_steps", 0)
        for t, point in call(lambda: self.replay.eval_points.remote(logged), "replay"):
            record = call(lambda p=point: self.evaluator.evaluate.remote(p, self.started), f"evaluation at {t}",
                          timeout=900)
            self.log.write(record)
            self.last_record = record
            # Waited for (best effort): the endpoint has the record before a later stop() closes it.
            with contextlib.suppress(RayActorError, GetTimeoutError):
                ray.get(self.selector.observe_record.remote(record), timeout=10)
            for _, learner in self.active_learners():
                learner.release.remote(t)

    def run(self) -> dict[str, Any]:
        cfg = self.config
        previous = self.log.read()
        self.last_record = previous[-1] if previous else {}
        if previous and isinstance(previous[-1].get("wall_time_s"), (int, float)):
            self.started = time.time() - previous[-1]["wall_time_s"]  # Wall time goes on across a resume.
        if previous:  # A resumed run: snapshots its checkpoints kept of logged evaluations can go.
            for learner in self.learners:
                learner.release.remote(self.last_record["env_steps"])
        self.release_ended()  # A resumed run whose pruning had ended learners: they go again.
        bar = None
        if cfg.progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.steps, unit="step", dynamic_ncols=True)
        try:
            while not self.stop_requested:
                self._log_points()
                self.release_ended()
                status = call(lambda: self.env_worker.status.remote(), "env worker")
                self.env_steps_reached = status["env_steps"]
                if bar is not None:
                    bar.n = status["env_steps"]
                    bar.set_postfix({"greedy": self.last_record.get("greedy_agent"),
                                     "return": self.last_record.get("eval_return")}, refresh=True)
                if status["finished"] and self.last_record.get("env_steps", 0) >= cfg.steps:
                    break
                time.sleep(0.2)
        finally:
            if bar is not None:
                bar.close()
        self.stop()
        return self.last_record

    def _on_sigint(self, signum: int, frame: object) -> None:
        if self.stop_requested:  # A second Ctrl-C: no more waiting for the checkpoints.
            raise KeyboardInterrupt
        self.stop_requested = True
        self.stop_signal = signum

    @contextlib.contextmanager
    def sigint_stops(self) -> Iterator[None]:
        """Within: a first SIGINT or SIGTERM asks for a graceful stop (the checkpoints), a second one
        interrupts.

        It covers the actors' start and the final stop too, so a Ctrl-C at any moment of a run, or the
        SIGTERM of `ray job stop` or a pod's deletion, leaves its final checkpoints behind (only the
        main thread can set signal handlers).
        """
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        old = {sig: signal.signal(sig, self._on_sigint) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for sig, handler in old.items():
                signal.signal(sig, handler)

    def stop(self) -> None:
        """Stops collection, then training (every learner writes a final checkpoint), then the selector.

        Each is asked even if one before it fails, so one learner that cannot write its checkpoint
        does not cost the others theirs; the first failure is raised once all were asked.
        """
        steps = [("env worker", lambda: self.env_worker.stop.remote(), 300.0),
                 *[(f"learner {j}", lambda h=h: h.stop.remote(), 300.0) for j, h in self.active_learners()],
                 ("selector", lambda: self.selector.stop.remote(), 120.0)]
        failed: list[str] = []
        for what, ref, timeout in steps:
            try:
                answer = call(ref, what, timeout=timeout)
                if what == "env worker":
                    self.env_steps_reached = answer["env_steps"]
            except (RayTaskError, ServiceError) as e:
                failed.append(f"{what} did not stop cleanly: {last_line(e)}")
        if failed:
            raise ServiceError("; ".join(failed))

    def kill(self) -> None:
        for h in self.handles:
            ray.kill(h, no_restart=True)
        self.handles = []


class ClusterWatch:
    """Ends the driver with a clear message when the cluster's GCS goes away.

    Ray's own reaction to a lost GCS is to terminate the driver after 60 s with a log line about
    gcs_server.out; this watch gets there first (a GCS that comes back sooner, with Ray's GCS fault
    tolerance, is survived). It opens a TCP connection to the GCS every `every_s`; when none has
    succeeded for `lost_after_s` (service.cluster_timeout_s) it prints what failed and the resume
    command, and exits with EXIT_CLUSTER_GONE. The run directory needs nothing from this process:
    the replay persisted every chunk before acknowledging it and the learners wrote checkpoints.
    """

    def __init__(self, gcs_address: str, run_dir: Path, lost_after_s: float, every_s: float = 2.0) -> None:
        host, _, port = gcs_address.rpartition(":")
        self.target, self.run_dir = (host.strip("[]"), int(port)), run_dir
        self.lost_after_s, self.every_s = lost_after_s, every_s
        self.stopping = threading.Event()
        self.thread = threading.Thread(target=self._watch, name="cluster-watch", daemon=True)

    def start(self) -> ClusterWatch:
        self.thread.start()
        return self

    def reachable(self) -> bool:
        try:
            with socket.create_connection(self.target, timeout=min(2.0, self.every_s)):
                return True
        except OSError:
            return False

    def _watch(self) -> None:
        last_ok = time.monotonic()
        while not self.stopping.wait(self.every_s):
            if self.reachable():
                last_ok = time.monotonic()
            elif time.monotonic() - last_ok > self.lost_after_s:
                host, port = self.target
                sys.stdout.flush()
                print(f"avtd-dist: error: the Ray service failed: the cluster went away (its GCS at {host}:{port} "
                      f"has not accepted a connection for {self.lost_after_s:.0f}s)\n"
                      f"the run directory is resumable: avtd-dist resume {self.run_dir} "
                      f"[--ray-address ADDR|local]", file=sys.stderr, flush=True)
                os._exit(EXIT_CLUSTER_GONE)

    def stop(self) -> None:
        self.stopping.set()


def run_service(config: ExperimentConfig, run_dir: Path, resume: bool,
                sinks: Iterable[Callable[[dict[str, Any]], None]] = ()) -> dict[str, Any]:
    """Runs (or resumes: the replay's segments and learner checkpoints are picked up) one experiment on Ray.

    sinks: called with each metrics record after metrics.jsonl and TensorBoard have it.
    """
    run_dir = Path(run_dir)
    if not resume and any((run_dir / rundir.CHECKPOINTS).glob("*")):
        raise ServiceError(f"{run_dir} already holds service state; use `avtd-dist resume {run_dir}`")
    started_here = connect(config)
    service = watch = None
    try:
        watch = ClusterWatch(ray.get_runtime_context().gcs_address, run_dir,
                             lost_after_s=config.service.cluster_timeout_s).start()
        service = Service(config, run_dir)
        # TensorBoard events in the run directory, as the serial backend writes them.
        from avtd_dist.plots import record_sinks

        previous = service.log.read()
        boards = record_sinks(config, run_dir, purge_step=previous[-1]["env_steps"] + 1 if previous else None)
        service.log.sinks.extend(boards)
        service.log.sinks.extend(sinks)
        with service.sigint_stops():
            service.start()
            try:
                record = service.run()
            finally:
                for board in boards:
                    board.close()
        if service.stop_requested and service.env_steps_reached < config.steps:
            raise rundir.Interrupted(service.stop_signal or signal.SIGINT, service.env_steps_reached, config.steps,
                                     run_dir)  # Every learner wrote its checkpoint.
        return record
    except (RaySystemError, ServiceError, ConnectionError, RayTaskError) as e:
        what = last_line(e) if isinstance(e, RayTaskError) else str(e)
        raise SystemExit(f"avtd-dist: error: the Ray service failed: {what}\n"
                         f"the run directory is resumable: avtd-dist resume {run_dir}") from None
    finally:
        if watch is not None:
            watch.stop()
        if service is not None:
            try:
                service.kill()
            except Exception:  # noqa: BLE001 - the cluster may be gone already.
                pass
        if started_here:
            ray.shutdown()
