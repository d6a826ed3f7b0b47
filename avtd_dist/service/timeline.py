"""The per-env-step timeline every component agrees on: what happened at step s, and what is due after it.

The env worker numbers env steps 0, 1, 2, … (the sequence numbers of the data path). Each step
carries its split, whether its transition was inserted (NaN/inf ones are not), the acting agent,
the episode and whether the episode ended. Learners replay this timeline in order, so a learner
does at step s exactly what the serial runner does at step s (Algorithm 1), whenever it gets there.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from avtd_dist.replay import FIELDS

TRAIN, HELDOUT = 0, 1
STEP_FIELDS = ("split", "inserted", "agent", "done")
STEP_DTYPES = {"split": np.int8, "inserted": np.bool_, "agent": np.int16, "done": np.bool_}


def columns(records: list[dict[str, Any]], obs_dim: int, act_dim: int) -> dict[str, np.ndarray]:
    """Per-step records (STEP_FIELDS and the transition FIELDS) → one columnar chunk."""
    n = len(records)
    out: dict[str, np.ndarray] = {k: np.array([r[k] for r in records], STEP_DTYPES[k]).reshape(n)
                                  for k in STEP_FIELDS}
    out["obs"] = np.array([r["obs"] for r in records], np.float32).reshape(n, obs_dim)
    out["action"] = np.array([r["action"] for r in records], np.float32).reshape(n, act_dim)
    out["next_obs"] = np.array([r["next_obs"] for r in records], np.float32).reshape(n, obs_dim)
    for k in ("reward", "terminated", "truncated"):
        out[k] = np.array([r[k] for r in records], np.float32).reshape(n)
    out["episode"] = np.array([r["episode"] for r in records], np.int64).reshape(n)
    return out


def select(chunk: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
    """The transition FIELDS of the rows of `chunk` where `mask` holds."""
    return {k: chunk[k][mask] for k in FIELDS}
