"""Environments: any Gymnasium id, every DMC task through Shimmy, and a user's own, as flat float32
boxes in [-1, 1].

An environment is named by
- a registered Gymnasium id: ``Hopper-v5``, Shimmy's ``dm_control/fish-swim-v0``;
- Gymnasium's ``module:Env-v0``: the module is imported (it registers ``Env-v0``), then made;
- an env factory ``pkg.mod:make_env``: a callable that returns a `gymnasium.Env`.
Keyword arguments (`ExperimentConfig.env_kwargs`) go to `gymnasium.make` or to the factory.
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np


class UnknownEnvError(ValueError):
    """An environment id that is not registered."""


def _registry() -> Mapping[str, object]:
    try:  # Importing Shimmy registers the dm_control/<domain>-<task>-v0 ids.
        import shimmy

        gym.register_envs(shimmy)
    except ImportError:  # pragma: no cover - shimmy is a dependency
        pass
    return gym.registry


def resolve(env_id: str) -> tuple[Callable[..., gym.Env] | None, str]:
    """(the factory, None for a registered id; the id to make). UnknownEnvError when the module of a
    ``module:name`` id does not import, or its factory is not callable."""
    if ":" not in env_id:
        return None, env_id
    module, _, name = env_id.partition(":")
    try:
        mod = importlib.import_module(module)
    except Exception as e:  # noqa: BLE001 - any failure of a user's module is reported, by name.
        raise UnknownEnvError(f"environment {env_id!r}: cannot import module {module!r}: "
                              f"{type(e).__name__}: {e}") from None
    factory = getattr(mod, name, None) if name.isidentifier() else None
    if factory is None:
        return None, name  # Gymnasium's module:Env-v0: importing the module registered Env-v0.
    if not callable(factory):
        raise UnknownEnvError(f"environment {env_id!r}: {module}.{name} is not callable")
    return factory, env_id


def factory_path(factory: Callable[..., Any]) -> str:
    """The ``module:name`` of an importable env factory (Ray workers and `resume` build it by name)."""
    module, name = getattr(factory, "__module__", None), getattr(factory, "__qualname__", "")
    if not module or not name.isidentifier() or module == "__main__":
        raise UnknownEnvError(f"an env factory must be a module-level function of an importable module, so "
                              f"Ray workers and resume can build it by name; got {factory!r}")
    return f"{module}:{name}"


def check_env_id(env_id: str) -> None:
    """Raises UnknownEnvError, naming the closest registered ids, unless `env_id` names an environment."""
    factory, env_id = resolve(env_id)
    if factory is not None:
        return
    registry = _registry()
    if env_id not in registry:
        close = difflib.get_close_matches(env_id, list(registry), n=5, cutoff=0.5)
        hint = f"; closest: {', '.join(close)}" if close else "; e.g. Hopper-v5, dm_control/fish-swim-v0"
        raise UnknownEnvError(f"unknown environment id {env_id!r}{hint}")


class FlatFloat32(gym.ObservationWrapper):
    """Flattens any (Dict) observation to one float32 vector."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._space = env.observation_space
        flat = gym.spaces.flatten_space(self._space)
        if not isinstance(flat, gym.spaces.Box):
            raise ValueError(f"the observation space {self._space} does not flatten to a Box")
        self.observation_space = gym.spaces.Box(flat.low.astype(np.float32), flat.high.astype(np.float32),
                                                dtype=np.float32)

    def observation(self, observation: object) -> np.ndarray:
        return np.asarray(gym.spaces.flatten(self._space, observation), dtype=np.float32)


def make_env(env_id: str, seed: int | None = None, kwargs: Mapping[str, Any] | None = None,
             render_mode: str | None = None) -> gym.Env:
    """Builds an environment for the agents.

    Observations become flat float32 vectors and actions are rescaled to [-1, 1]. Termination
    and time-limit truncation stay apart (Gymnasium's `terminated` / `truncated`).

    Args:
        env_id: a Gymnasium id (``Hopper-v5``), Shimmy's DMC id (``dm_control/fish-swim-v0``),
            ``module:Env-v0`` or an env factory ``pkg.mod:make_env``.
        seed: seeds the action space (the episodes are seeded at each reset by the caller).
        kwargs: keyword arguments of `gymnasium.make` or of the factory.
        render_mode: Gymnasium's render mode ("rgb_array" for videos), passed as a keyword argument.

    Raises:
        UnknownEnvError: the id is not registered (the message names the closest ids).
        ValueError: the action space is not a bounded Box.
    """
    check_env_id(env_id)
    factory, name = resolve(env_id)
    kwargs = dict(kwargs or {})
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    try:
        env = factory(**kwargs) if factory is not None else gym.make(name, **kwargs)
    except TypeError as e:
        raise ValueError(f"{env_id}: the env_kwargs {kwargs} are not accepted: {e}") from None
    if not isinstance(env, gym.Env):
        raise ValueError(f"{env_id}: the factory returned {type(env).__name__}, not a gymnasium.Env")
    box = env.action_space
    if not isinstance(box, gym.spaces.Box) or not np.all(np.isfinite(box.low)) or not np.all(np.isfinite(box.high)):
        env.close()
        raise ValueError(f"{env_id}: needs a bounded continuous (Box) action space; got {box}")
    try:
        env = FlatFloat32(env)
    except ValueError:
        env.close()
        raise
    if not (np.allclose(box.low, -1) and np.allclose(box.high, 1)):
        ones = np.ones(box.shape, np.float32)
        env = gym.wrappers.RescaleAction(env, -ones, ones)
    if seed is not None:
        env.action_space.seed(seed)
    return env


def env_dims(env: gym.Env) -> tuple[int, int]:
    """(obs_dim, act_dim) of a flat env from make_env."""
    obs, act = env.observation_space.shape, env.action_space.shape
    if obs is None or act is None:
        raise ValueError(f"env_dims: spaces without a shape ({env.observation_space}, {env.action_space})")
    return int(np.prod(obs)), int(np.prod(act))
