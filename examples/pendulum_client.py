"""An external environment for `avtd-dist serve`: steps a Gymnasium env and learns through gRPC.

    avtd-dist serve --preset demo --bind 127.0.0.1:50051 &
    python examples/pendulum_client.py --target 127.0.0.1:50051 --stop

Each step follows the protocol of protos/avtd/v1/avtd.proto: BeginEpisode at an episode's start
(the server's schedule decides whether it is held out), Act for the action (the server applies
the ε-rule and may hold the call while its learners catch up), then the transition on one
long-lived SendTransitions stream. Resetting with the episode's `reset_seed` makes the run
reproduce `avtd-dist train` with the same config.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from avtd_dist.envs import make_env
from avtd_dist.rpc.client import Client, transition
from avtd_dist.rpc.gen import avtd_pb2 as pb


def drive(client: Client, env_id: str | None = None, max_steps: int | None = None) -> dict:
    """Runs episodes until the server's step budget (or `max_steps` more steps) is spent.

    Returns:
        steps taken by this call, episodes finished, and the last training-episode return.
    """
    spec = client.spec()
    env = make_env(env_id or spec.env, int(spec.seed))  # Flat float32 observations, actions in [-1, 1].
    shapes = (env.observation_space.shape, env.action_space.shape)
    if shapes != (tuple(spec.observation.shape), tuple(spec.action.shape)):
        raise SystemExit(f"{env_id or spec.env} does not match the server's spec {spec.observation.shape} → "
                         f"{spec.action.shape}")
    budget = spec.steps if max_steps is None else min(spec.steps, spec.env_steps + max_steps)
    taken, start = spec.env_steps, spec.env_steps
    stream = client.stream()
    finished, returns = 0, []
    try:
        while taken < budget:
            episode = client.begin_episode()
            obs, _ = env.reset(seed=int(episode.reset_seed))
            t, total, done = 0, 0.0, False
            while not done and taken < budget:
                action, _ = client.act(episode.episode_id, t, obs)
                next_obs, reward, terminated, truncated, _ = env.step(action)
                if not (np.all(np.isfinite(next_obs)) and np.isfinite(reward)):
                    break  # The server would refuse it (INVALID_ARGUMENT); this episode cannot go on.
                ack = stream.send([transition(episode.episode_id, t, obs, action, float(reward), next_obs,
                                              bool(terminated), bool(truncated))])
                taken, obs, t, total = ack.env_steps, next_obs, t + 1, total + float(reward)
                done = terminated or truncated
            if done:
                finished += 1
                if episode.split == pb.SPLIT_TRAIN:
                    returns.append(total)
    finally:
        stream.close()
        env.close()
    return {"steps": taken - start, "episodes": finished, "last_train_return": returns[-1] if returns else None}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--target", default="127.0.0.1:50051")
    p.add_argument("--env", default=None, help="Gymnasium id (default: the server's env)")
    p.add_argument("--token-file", default=None, help="bearer token file (or AVTD_TOKEN)")
    p.add_argument("--root-cert", default=None, help="PEM certificate to trust: use TLS")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--stop", action="store_true", help="ask the server to checkpoint and stop at the end")
    args = p.parse_args(argv)
    token = Path(args.token_file).read_text().strip() if args.token_file else os.environ.get("AVTD_TOKEN")
    with Client(args.target, token=token, root_cert=args.root_cert) as client:
        client.wait_ready()
        result = drive(client, args.env, args.max_steps)
        deadline = time.monotonic() + 120
        # The learners may still be on the last step (its updates, the final evaluation).
        while (status := client.status()).learner.pending_steps and time.monotonic() < deadline:
            time.sleep(0.1)
        last = status.last_eval_return
        result.update(env_steps=status.env_steps, greedy_agent=status.greedy_agent or None,
                      eval_return=last if math.isfinite(last) else None)
        if args.stop:
            result["checkpoint"] = client.stop().checkpoint_path
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
