"""What each actor's process loads: the replay and the selector store, ship and rank arrays and need no torch.

A Ray worker imports its actor's module before it runs the constructor; on a small node six processes
starting at once each pay torch's import (seconds of CPU), so the two actors that make no tensor skip it.
"""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.parametrize(("module", "torch_free"), [
    ("avtd_dist.service.replay_actor", True),
    ("avtd_dist.service.selector_actor", True),
    ("avtd_dist.service.learner_actor", False),  # The check can see torch where it is loaded.
])
def test_the_replay_and_selector_actors_load_no_torch(module: str, torch_free: bool) -> None:
    code = f"import sys, {module}; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == str(not torch_free), out


def test_a_replay_batch_is_still_torch() -> None:
    import numpy as np
    import torch

    from avtd_dist.replay import ReplayBuffer

    buf = ReplayBuffer(3, 1, 10)
    rows = {"obs": np.ones((4, 3), np.float32), "action": np.zeros((4, 1), np.float32),
            "reward": np.arange(4, dtype=np.float32), "next_obs": np.ones((4, 3), np.float32),
            "terminated": np.zeros(4, np.float32), "truncated": np.zeros(4, np.float32),
            "episode": np.zeros(4, np.int64)}
    buf.add_many(rows)
    b = buf.batch(np.array([3, 1]))
    assert all(isinstance(t, torch.Tensor) for t in b)
    assert b.reward.tolist() == [3.0, 1.0] and b.obs.shape == (2, 3)
