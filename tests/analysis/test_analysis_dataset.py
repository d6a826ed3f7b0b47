"""Dataset export → load round trip, collection order, and clear errors on bad files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from avtd_dist import checkpoint, cli, rundir
from avtd_dist.analysis import dataset
from avtd_dist.replay import ReplayBuffer


def test_collection_order_interleaves_splits_by_episode() -> None:
    # Episodes 0, 1 train; 2 held out; 3 train (schedule T T H T).
    train_ep = np.array([0, 0, 1, 1, 1, 3])
    held_ep = np.array([2, 2])
    t, h = dataset.collection_order(train_ep, held_ep)
    assert t.tolist() == [0, 1, 2, 3, 4, 7]
    assert h.tolist() == [5, 6]


def test_round_trip_of_a_real_run(tiny_run: Path, tiny_dataset: Path) -> None:
    state = checkpoint.load(tiny_run / rundir.CHECKPOINTS / rundir.CHECKPOINT_FILE)
    data = dataset.load(tiny_dataset)
    assert data.header["env"] == "Pendulum-v1" and data.header["version"] == dataset.VERSION
    for split in dataset.SPLITS:
        for f in ("obs", "action", "reward", "next_obs", "terminated", "truncated", "episode"):
            np.testing.assert_array_equal(data.split(split)[f], state[split][f])
    assert len(data) + len(data.heldout["reward"]) == state["env_steps"] == 600
    # Pendulum episodes are 200 steps; heldout_every=1 alternates T, H, T.
    assert sorted(set(data.heldout["episode"].tolist())) == [1]
    assert data.train["order"].tolist() == list(range(200)) + list(range(400, 600))
    assert json.loads(Path(str(tiny_dataset) + ".json").read_text()) == data.header


def test_a_wrapped_ring_buffer_exports_in_insertion_order(tmp_path: Path, tiny_config) -> None:  # noqa: ANN001
    config = tiny_config(tmp_path / "run", steps=8)
    rundir.create(config)
    train, held = ReplayBuffer(2, 1, 5), ReplayBuffer(2, 1, 5)
    for i in range(8):
        train.add(np.full(2, i, np.float32), np.zeros(1, np.float32), float(i), np.zeros(2, np.float32),
                  False, False, i // 4)
    checkpoint.save({"train": train.state_dict(), "heldout": held.state_dict(), "env_steps": 8},
                    tmp_path / "run" / rundir.CHECKPOINTS / rundir.CHECKPOINT_FILE)
    data = dataset.export_run(tmp_path / "run")
    assert data.train["reward"].tolist() == [3, 4, 5, 6, 7]
    assert data.header["evicted"]["train"] == 3


def _resave(src: Path, dst: Path, **changes: object) -> Path:
    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(str(arrays.pop("header")))
    for k, v in changes.items():
        if k == "header":
            header.update(v)  # type: ignore[arg-type]
        elif v is None:
            arrays.pop(k)
        else:
            arrays[k] = v  # type: ignore[assignment]
    np.savez(dst, header=np.array(json.dumps(header)), **arrays)
    return dst


@pytest.mark.parametrize(("changes", "message"), [
    ({"header": {"version": 99}}, "version 99 is not supported"),
    ({"header": {"format": "other"}}, "format is 'other'"),
    ({"train_reward": None}, "missing arrays ['train_reward']"),
    ({"heldout_order": np.zeros(200, np.int64)}, "not a permutation"),
    ({"train_terminated": np.full(400, 0.5, np.float32)}, "must be 0 or 1"),
    ({"train_obs": np.zeros((400, 2), np.float32)}, "train_obs has shape (400, 2)"),
])
def test_load_names_what_is_wrong(tiny_dataset: Path, tmp_path: Path, changes: dict, message: str) -> None:
    bad = _resave(tiny_dataset, tmp_path / "bad.npz", **changes)
    with pytest.raises(dataset.DatasetError, match=None) as e:
        dataset.load(bad)
    assert message in str(e.value)


def test_a_file_that_is_not_a_dataset(tmp_path: Path) -> None:
    p = tmp_path / "x.npz"
    p.write_text("hello")
    with pytest.raises(dataset.DatasetError, match="not an .npz dataset"):
        dataset.load(p)
    with pytest.raises(dataset.DatasetError, match="no such dataset file"):
        dataset.load(tmp_path / "missing.npz")


def test_cli_export_and_bad_input_exit_2(tiny_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["analyze", "export", str(tiny_run), "--out", str(tmp_path / "d")]) == 0
    assert dataset.load(tmp_path / "d.npz").header["counts"] == {"train": 400, "heldout": 200}
    assert cli.main(["analyze", "export", str(tmp_path), "--out", str(tmp_path / "e.npz")]) == 2
    assert "not a run directory" in capsys.readouterr().err
    (tmp_path / "junk.npz").write_text("junk")
    assert cli.main(["analyze", "tandem", "--dataset", str(tmp_path / "junk.npz"), "--mode", "shuffled",
                     "--out", str(tmp_path / "t")]) == 2
    assert "dataset:" in capsys.readouterr().err
