"""Checkpoints load without running code: a malicious pickle is refused on every load path."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest
import torch

from avtd_dist import AVTD, checkpoint, rundir
from avtd_dist.checkpoint import UnsafeCheckpoint


class Payload:
    """Unpickling this runs os.system: what a checkpoint from an untrusted source could hold."""

    def __reduce__(self):  # noqa: ANN204
        return (os.system, ("touch PWNED",))


def test_round_trip_keeps_numpy_tensors_and_numbers(tmp_path):
    state = {"a": np.arange(5, dtype=np.int16), "b": torch.ones(2), "c": [1, 2.5, None, "x", (True, np.float32(2))],
             "rng": np.random.default_rng(3).bit_generator.state}
    back = checkpoint.load(checkpoint.save(state, tmp_path / "s.pt"))
    assert isinstance(back["a"], np.ndarray) and back["a"].dtype == np.int16 and back["a"].tolist() == list(range(5))
    assert torch.equal(back["b"], torch.ones(2)) and back["c"] == [1, 2.5, None, "x", (True, 2.0)]
    assert back["rng"] == state["rng"]
    torch.load(tmp_path / "s.pt", weights_only=True)  # Plain torch reads it too, without running code.


def test_a_malicious_pickle_is_refused(tmp_path, monkeypatch):
    bad = tmp_path / "bad.pt"
    torch.save({"env_steps": 1, "x": Payload()}, bad)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(UnsafeCheckpoint, match="refusing to unpickle"):
        checkpoint.load(bad)
    with pytest.raises(UnsafeCheckpoint):
        AVTD.load(bad)
    assert not (tmp_path / "PWNED").exists()
    with open(bad, "wb") as f:  # A plain pickle, not even torch's format.
        pickle.dump(Payload(), f)
    with pytest.raises((UnsafeCheckpoint, pickle.UnpicklingError, RuntimeError)):
        checkpoint.load(bad)
    assert not (tmp_path / "PWNED").exists()


def test_a_run_checkpoint_is_weights_only_and_resume_refuses_a_malicious_one(tmp_path, capsys, monkeypatch):
    from avtd_dist.cli import main

    model = AVTD("demo", run_dir=tmp_path / "run", steps=300, warmup=100, eval_every=300, eval_episodes=1,
                 agents=("ln",), sac={"hidden_dims": (16, 16), "batch_size": 16}, torch_threads=1)
    model.learn()
    path = tmp_path / "run" / rundir.CHECKPOINTS / rundir.CHECKPOINT_FILE
    torch.load(path, weights_only=True)
    torch.save({"env_steps": 1, "x": Payload()}, path)
    monkeypatch.chdir(tmp_path)
    assert main(["resume", str(tmp_path / "run")]) == 2
    assert "refusing to unpickle" in capsys.readouterr().err
    assert not (tmp_path / "PWNED").exists()
