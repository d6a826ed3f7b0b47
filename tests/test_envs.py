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


def test_module_colon_id_and_env_factories_with_kwargs():
    env = make_env("custom_env:PointMass-v0", seed=0)  # Gymnasium's module:Env-v0: importing registers it.
    assert env.observation_space.shape == (2,) and env.action_space.high.tolist() == [1.0]  # Rescaled to [-1, 1].
    env = make_env("custom_env:make_point", seed=0, kwargs={"goal": 3.0})
    obs, _ = env.reset(seed=1)
    assert obs[1] == 3.0
    with pytest.raises(ValueError, match="env_kwargs"):
        make_env("custom_env:make_point", kwargs={"gaol": 3.0})
    with pytest.raises(ValueError, match="bounded continuous"):
        make_env("custom_env:make_discrete")
    with pytest.raises(ValueError, match="not a gymnasium.Env"):
        make_env("custom_env:make_nothing")
    with pytest.raises(UnknownEnvError, match="cannot import module 'no_such_module'"):
        check_env_id("no_such_module:Thing-v0")


def test_the_config_carries_the_factory_and_its_kwargs(tmp_path):
    import custom_env

    from avtd_dist import AVTD, checkpoint, rundir
    from avtd_dist.config import ConfigError

    model = AVTD("demo", run_dir=tmp_path / "run", env=custom_env.make_point, env_kwargs={"goal": -0.5},
                 steps=200, warmup=50, eval_every=200, eval_episodes=1, agents=("ln",),
                 sac={"hidden_dims": (16, 16), "batch_size": 16}, torch_threads=1)
    assert model.config.env == "custom_env:make_point" and model.config.env_options == {"goal": -0.5}
    model.learn()
    saved = rundir.open_existing(tmp_path / "run")  # What resume and Ray workers build from.
    assert saved.env == "custom_env:make_point" and saved.env_options == {"goal": -0.5}
    obs = checkpoint.load(tmp_path / "run/checkpoints/state.pt")["train"]["obs"]
    assert obs.shape[1] == 2 and set(obs[:, 1].tolist()) == {-0.5}  # The env was built with the kwargs.
    with pytest.raises(ConfigError, match="^env: an env factory must be a module-level function"):
        AVTD("demo", env=lambda: custom_env.PointMass())
    with pytest.raises(ConfigError, match="^env_kwargs: must be a JSON object"):
        AVTD("demo", env_kwargs="[1, 2]")
    with pytest.raises(ConfigError, match="^env_kwargs:"):
        AVTD("demo", env="custom_env:make_point", env_kwargs={"gaol": 1})


def test_cli_takes_an_env_factory_and_kwargs(tmp_path):
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    cli = str(Path(sys.executable).with_name("avtd-dist"))
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent)}
    done = subprocess.run([cli, "train", "--dry-run", "--env", "custom_env:make_point", "--env-kwargs",
                           '{"goal": 2.0}'], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["env_kwargs"] == '{"goal": 2.0}'
    done = subprocess.run([cli, "train", "--dry-run", "--env", "custom_env:make_point", "--env-kwargs", "{bad"],
                          capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 2 and done.stderr.startswith("avtd-dist: error: env_kwargs: must be a JSON object")
