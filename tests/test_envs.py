"""make_env: flat float32 observations, actions in [-1, 1], termination kept apart from truncation."""

from __future__ import annotations

import numpy as np
import pytest

from avtd_dist.envs import UnknownEnvError, check_env_id, env_dims, make_env

IDS = ["Pendulum-v1", "Hopper-v5", "dm_control/cartpole-swingup-v0"]


def _episode(env, seed: int, max_steps: int = 2000):  # noqa: ANN001, ANN202
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for t in range(1, max_steps + 1):
        obs, reward, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        assert obs.dtype == np.float32 and obs.ndim == 1
        assert np.isscalar(reward) or np.ndim(reward) == 0
        if terminated or truncated:
            return t, bool(terminated), bool(truncated)
    return max_steps, False, False


@pytest.mark.parametrize("env_id", IDS)
def test_flat_float32_obs_and_unit_actions(env_id: str) -> None:
    env = make_env(env_id, seed=0)
    try:
        obs, _ = env.reset(seed=1)
        obs_dim, act_dim = env_dims(env)
        assert obs.dtype == np.float32 and obs.shape == (obs_dim,) == env.observation_space.shape
        assert np.allclose(env.action_space.low, -1) and np.allclose(env.action_space.high, 1)
        assert env.action_space.shape == (act_dim,)
        # The extremes of [-1, 1] are valid actions; the same reset seed gives the same observation.
        env.step(np.ones(act_dim, np.float32))
        env.step(-np.ones(act_dim, np.float32))
        again, _ = env.reset(seed=1)
        assert np.array_equal(again, obs)
    finally:
        env.close()


def test_rescaled_actions_reach_the_native_bounds() -> None:
    # Pendulum's torque is in [-2, 2]: action 1 must reach the native 2.
    env = make_env("Pendulum-v1")
    try:
        assert env.unwrapped.action_space.high[0] == pytest.approx(2.0)
        native = env.action(np.array([1.0], np.float32)) if hasattr(env, "action") else None
        assert native is not None and native[0] == pytest.approx(2.0)
    finally:
        env.close()


def test_dmc_obs_is_the_flattened_dict() -> None:
    env = make_env("dm_control/cartpole-swingup-v0")
    try:
        obs_dim, act_dim = env_dims(env)
        assert (obs_dim, act_dim) == (5, 1)  # position (3) + velocity (2); one motor.
    finally:
        env.close()


def test_pendulum_only_truncates_at_200() -> None:
    env = make_env("Pendulum-v1")
    try:
        for seed in range(3):
            assert _episode(env, seed) == (200, False, True)
    finally:
        env.close()


def test_hopper_terminates_on_falling() -> None:
    env = make_env("Hopper-v5")
    try:
        length, terminated, truncated = _episode(env, 0)
        assert terminated and not truncated and length < 1000
    finally:
        env.close()


@pytest.mark.parametrize(("bad", "close"), [
    ("Hoper-v5", "Hopper-v5"), ("Pendulum-v2", "Pendulum-v1"), ("dm_control/fish-swimm-v0", "dm_control/fish-swim-v0"),
])
def test_unknown_id_names_close_ids(bad: str, close: str) -> None:
    with pytest.raises(UnknownEnvError) as e:
        make_env(bad)
    assert bad in str(e.value) and close in str(e.value)
    with pytest.raises(UnknownEnvError):
        check_env_id(bad)


def test_discrete_action_space_is_refused() -> None:
    with pytest.raises(ValueError, match="Box"):
        make_env("CartPole-v1")


def test_dmc_time_limit_is_a_truncation() -> None:
    env = make_env("dm_control/cartpole-swingup-v0")
    try:
        assert _episode(env, 0, max_steps=1500) == (1000, False, True)
    finally:
        env.close()


def test_an_observation_space_that_does_not_flatten_to_a_box_is_named() -> None:
    import gymnasium as gym

    from avtd_dist.envs import FlatFloat32

    class Varying(gym.Env):  # Observations of varying length: Gymnasium's Sequence space.
        observation_space = gym.spaces.Sequence(gym.spaces.Box(-1.0, 1.0, (2,)))
        action_space = gym.spaces.Box(-1.0, 1.0, (1,))

    with pytest.raises(ValueError, match="does not flatten to a Box"):
        FlatFloat32(Varying())
    with pytest.raises(ValueError, match="spaces without a shape"):
        env_dims(Varying())
