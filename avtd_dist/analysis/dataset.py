"""Logged datasets: a run's training and held-out transitions, exported to one versioned .npz file.

Format (version 1), one ``.npz`` archive holding:

- ``header``: a 0-d unicode array with a JSON object: ``format`` ("avtd-dataset"), ``version`` (1),
  ``env``, ``obs_dim``, ``act_dim``, ``gamma``, ``seed``, ``source`` (the run directory),
  ``env_steps`` (the run's step counter at export), ``counts`` ({train, heldout}) and ``evicted``
  (transitions a full ring buffer had overwritten before export; 0 for the serial runner).
- for each split ``train`` and ``heldout``, arrays named ``<split>_<field>``: ``obs`` [n, obs_dim],
  ``action`` [n, act_dim], ``reward``, ``next_obs``, ``terminated``, ``truncated`` (float32 0/1),
  ``episode`` (int64, numbered globally across both splits, so a split's episodes are not
  contiguous) and ``order`` (int64: the transition's position in the run's collection order,
  both splits together; a permutation of 0 … n_train + n_heldout − 1).

Each split's arrays are in insertion (= collection) order. Episode boundaries are where
``episode`` changes; ``terminated`` marks an MDP end and ``truncated`` a time-limit end (a run's last
episode may be unfinished). A JSON sidecar ``FILE.json`` repeats the header for people; the loader
trusts only the header inside the archive.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

FORMAT, VERSION = "avtd-dataset", 1
SPLITS = ("train", "heldout")
FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "truncated", "episode", "order")


class DatasetError(ValueError):
    """A dataset file that is missing, malformed, or of another format or version."""


@dataclasses.dataclass
class Dataset:
    """Transitions of both splits (dicts of arrays keyed by FIELDS) and the header."""

    header: dict[str, Any]
    train: dict[str, np.ndarray]
    heldout: dict[str, np.ndarray]

    @property
    def env(self) -> str:
        return str(self.header["env"])

    def split(self, name: str) -> dict[str, np.ndarray]:
        return self.train if name == "train" else self.heldout

    def __len__(self) -> int:
        return len(self.train["reward"])


def _in_insertion_order(state: dict[str, Any]) -> tuple[dict[str, np.ndarray], int]:
    """A ReplayBuffer state dict's arrays in insertion order, and how many were overwritten."""
    n, inserted, capacity = len(state["reward"]), int(state["inserted"]), int(state["capacity"])
    idx = (np.arange(inserted - n, inserted) % capacity) if inserted > capacity else np.arange(n)
    fields = {f: np.asarray(state[f])[idx] for f in FIELDS if f != "order"}
    return fields, max(0, inserted - capacity)


def collection_order(train_episode: np.ndarray, heldout_episode: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each transition's position in the run's collection order, both splits together.

    Episodes are numbered globally and each lies whole in one split, so sorting by (episode,
    position within the split) recovers the order the environment produced them in.
    """
    episode = np.concatenate([train_episode, heldout_episode])
    within = np.concatenate([np.arange(len(train_episode)), np.arange(len(heldout_episode))])
    rank = np.empty(len(episode), np.int64)
    rank[np.lexsort((within, episode))] = np.arange(len(episode))
    return rank[: len(train_episode)], rank[len(train_episode):]


def export_run(run_dir: str | Path) -> Dataset:
    """The dataset a run directory holds: the serial runner's (and serve's) checkpoint
    RUN_DIR/checkpoints/state.pt, or a Ray run's persisted replay RUN_DIR/checkpoints/replay/."""
    from avtd_dist import checkpoint, rundir

    config = rundir.open_existing(run_dir)
    path = Path(run_dir) / rundir.CHECKPOINTS / rundir.CHECKPOINT_FILE
    if path.is_file():
        state = checkpoint.load(path)
    else:
        from avtd_dist.envs import env_dims, make_env
        from avtd_dist.service.restore import replay_state

        env = make_env(config.env, None, config.env_options)
        dims = env_dims(env)
        env.close()
        found = replay_state(Path(run_dir), config, *dims)
        if found is None:
            raise DatasetError(f"{run_dir}: no checkpoint at {path} and no Ray replay in "
                               f"{path.parent / rundir.REPLAY_DIR}; a run writes one when it ends")
        state = found
    train, ev_train = _in_insertion_order(state["train"])
    heldout, ev_held = _in_insertion_order(state["heldout"])
    train["order"], heldout["order"] = collection_order(train["episode"], heldout["episode"])
    obs_dim, act_dim = train["obs"].shape[1], train["action"].shape[1]
    header = {
        "format": FORMAT, "version": VERSION, "env": config.env, "obs_dim": int(obs_dim), "act_dim": int(act_dim),
        "gamma": config.sac.gamma, "seed": config.seed, "source": str(run_dir), "env_steps": int(state["env_steps"]),
        "counts": {"train": len(train["reward"]), "heldout": len(heldout["reward"])},
        "evicted": {"train": ev_train, "heldout": ev_held},
    }
    return Dataset(header, train, heldout)


def save(dataset: Dataset, path: str | Path) -> Path:
    """Writes the archive and its JSON sidecar; returns the archive's path."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")  # np.savez would append it anyway.
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"{s}_{f}": dataset.split(s)[f] for s in SPLITS for f in FIELDS}
    np.savez_compressed(path, header=np.array(json.dumps(dataset.header)), **arrays)  # type: ignore[arg-type]
    path.with_name(path.name + ".json").write_text(json.dumps(dataset.header, indent=2) + "\n")
    return path


def load(path: str | Path) -> Dataset:
    """Reads and validates a dataset file; DatasetError names what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such dataset file")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: not an .npz dataset ({e})") from None
    if "header" not in arrays:
        raise DatasetError(f"{path}: no 'header' array; not a {FORMAT} file")
    try:
        header = json.loads(str(arrays["header"]))
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: header is not JSON ({e})") from None
    if header.get("format") != FORMAT:
        raise DatasetError(f"{path}: format is {header.get('format')!r}, expected {FORMAT!r}")
    if header.get("version") != VERSION:
        raise DatasetError(f"{path}: version {header.get('version')!r} is not supported (this reader: {VERSION})")
    splits = {}
    for s in SPLITS:
        missing = [f"{s}_{f}" for f in FIELDS if f"{s}_{f}" not in arrays]
        if missing:
            raise DatasetError(f"{path}: missing arrays {missing}")
        splits[s] = {f: arrays[f"{s}_{f}"] for f in FIELDS}
    dataset = Dataset(header, splits["train"], splits["heldout"])
    validate(dataset, str(path))
    return dataset


def validate(dataset: Dataset, where: str = "dataset") -> None:
    """Shapes, dtypes, finiteness, 0/1 flags, and a true permutation in `order`."""
    h = dataset.header
    for key in ("env", "obs_dim", "act_dim", "gamma"):
        if key not in h:
            raise DatasetError(f"{where}: header lacks {key!r}")
    dims = {"obs": h["obs_dim"], "next_obs": h["obs_dim"], "action": h["act_dim"]}
    for s in SPLITS:
        a = dataset.split(s)
        n = len(a["reward"])
        for f in FIELDS:
            want = (n, dims[f]) if f in dims else (n,)
            if a[f].shape != want:
                raise DatasetError(f"{where}: {s}_{f} has shape {a[f].shape}, expected {want}")
            if f in ("episode", "order") and not np.issubdtype(a[f].dtype, np.integer):
                raise DatasetError(f"{where}: {s}_{f} must hold integers; got {a[f].dtype}")
            if f not in ("episode", "order") and not np.all(np.isfinite(a[f])):
                raise DatasetError(f"{where}: {s}_{f} holds non-finite values")
        for f in ("terminated", "truncated"):
            if not np.all((a[f] == 0) | (a[f] == 1)):
                raise DatasetError(f"{where}: {s}_{f} must be 0 or 1")
        if n and np.any(np.diff(a["episode"]) < 0):
            raise DatasetError(f"{where}: {s}_episode decreases; transitions are not in collection order")
    if len(dataset) == 0:
        raise DatasetError(f"{where}: the training split is empty")
    order = np.concatenate([dataset.train["order"], dataset.heldout["order"]])
    if not np.array_equal(np.sort(order), np.arange(len(order))):
        raise DatasetError(f"{where}: 'order' is not a permutation of 0..{len(order) - 1}")
