"""The replay's state: D, D_heldout and the step timeline; idempotent, sequence-numbered, durable.

`insert(seq, chunk)` accepts the records it does not have yet and acknowledges the highest
contiguous sequence number; duplicates are ignored and a chunk past a gap is refused (the sender
re-sends from the acknowledgement). Every accepted chunk is written to the run directory before it
is acknowledged or shown to a learner, so a restarted replay has everything it ever acknowledged.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from avtd_dist.replay import FIELDS
from avtd_dist.service.blocks import Arrays, BlockBuffer
from avtd_dist.service.timeline import HELDOUT, STEP_DTYPES, STEP_FIELDS, TRAIN, select

COMPACT_EVERY = 256  # Segment files folded into one pack past this many; packs into the snapshot past as many.


class ReplayStore:
    """Args:
        obs_dim, act_dim: transition dimensions.
        steps: the env-step budget (the timeline's length).
        directory: where segments and snapshots live (None: memory only, for tests).
        block_size: transitions per sealed block.
        seal: BlockBuffer's seal (the replay actor's puts blocks in the object store).
    """

    def __init__(self, obs_dim: int, act_dim: int, steps: int, directory: Path | None, block_size: int,
                 seal: Any = None) -> None:
        self.obs_dim, self.act_dim, self.steps = obs_dim, act_dim, steps
        self.timeline: dict[str, np.ndarray] = {k: np.zeros(steps, STEP_DTYPES[k]) for k in STEP_FIELDS}
        self.episode = np.full(steps, -1, np.int64)
        self.n = 0  # Env steps held: the next expected sequence number.
        self.train = BlockBuffer(obs_dim, act_dim, block_size, seal)
        self.heldout = BlockBuffer(obs_dim, act_dim, block_size, seal)
        self.events: dict[int, dict[str, Any]] = {}
        # The env worker's random streams after the last step held (EnvCore.streams): a restarted worker
        # continues them, so its later actions are those of an uninterrupted run.
        self.streams: dict[str, Any] | None = None
        self.duplicates = 0  # Records received again and ignored (re-sends).
        self.directory = directory
        self.segments: list[Path] = []
        self.packs: list[Path] = []
        self.folded = 0  # Steps [0, folded) are in the snapshot and the packs; the segments hold the rest.
        if directory is not None:
            directory.mkdir(parents=True, exist_ok=True)
            self._load()

    # ----------------------------------------------------------------- writing
    def insert(self, seq: int, chunk: Arrays, events: dict[int, dict[str, Any]] | None = None,
               persist: bool = True, streams: dict[str, Any] | None = None) -> int:
        """Accepts records seq, seq+1, … that are new; returns the acknowledgement (the next expected seq).

        `streams`: the sender's random streams after the chunk's last record (kept with the records).
        """
        n = len(chunk["split"])
        if seq > self.n:
            return self.n  # A gap: refuse; the sender re-sends from our acknowledgement.
        if seq + n < self.n:
            streams = None  # An old re-send: its streams are not those after the last step held.
        skip = self.n - seq
        self.duplicates += min(skip, n)
        fresh = {k: v[skip:] for k, v in chunk.items()} if skip else chunk
        m = max(0, n - skip)
        if self.n + m > self.steps:
            raise ValueError(f"records up to step {self.n + m} exceed the budget of {self.steps} steps")
        new_events = {int(t): e for t, e in (events or {}).items() if int(t) not in self.events}
        if m == 0 and not new_events:
            return self.n
        if persist and self.directory is not None:
            self._write_segment(self.n, fresh, new_events, streams if m else None)
        sl = slice(self.n, self.n + m)
        for k in STEP_FIELDS:
            self.timeline[k][sl] = fresh[k]
        self.episode[sl] = fresh["episode"]
        ins = fresh["inserted"].astype(bool)
        self.train.append(select(fresh, ins & (fresh["split"] == TRAIN)))
        self.heldout.append(select(fresh, ins & (fresh["split"] == HELDOUT)))
        self.n += m
        self.events.update({t: e for t, e in new_events.items() if t <= self.n})
        if m and streams is not None:
            self.streams = streams
        return self.n

    # ----------------------------------------------------------------- reading
    def since(self, step_cursor: int, train_have: tuple[int, int], heldout_have: tuple[int, int]) -> dict[str, Any]:
        """The timeline after `step_cursor` and the data a replica (blocks, available) lacks, consistently."""
        return {
            "n": self.n,
            "split": self.timeline["split"][step_cursor : self.n].copy(),
            "inserted": self.timeline["inserted"][step_cursor : self.n].copy(),
            "train": self.train.since(*train_have),
            "heldout": self.heldout.since(*heldout_have),
        }

    def worker_state(self) -> dict[str, Any]:
        """What a (re)started env worker continues from: the steps, counts and the episode schedule."""
        tl, n = self.timeline, self.n
        split, done = tl["split"][:n], tl["done"][:n]
        return {
            "env_steps": n, "train_inserted": self.train.available, "heldout_inserted": self.heldout.available,
            "counts": np.bincount(tl["agent"][:n].astype(np.int64), minlength=1).tolist(),
            "next_episode": int(self.episode[:n].max()) + 1 if n else 0,
            "episodes": {"train": int((done & (split == TRAIN)).sum()),
                         "heldout": int((done & (split == HELDOUT)).sum())},
            "nan_rejections": int((~tl["inserted"][:n]).sum()),
            # Whether the evaluation point of step n (if one is due there) has arrived: a worker killed
            # between step n's records and its event leaves it to the next incarnation.
            "event_at_n": n in self.events,
            "open_episode": self._open_episode(),
            "streams": self.streams if n else None,
        }

    def _open_episode(self) -> dict[str, Any] | None:
        """The episode the timeline's last step left open (not done), with its transitions' actions, next
        observations and return, for a restarted env worker to continue; None at an episode boundary."""
        tl, n = self.timeline, self.n
        if n == 0 or tl["done"][n - 1]:
            return None
        episode = int(self.episode[n - 1])
        split = int(tl["split"][n - 1])
        steps = int((self.episode[:n] == episode).sum())  # Every step of an open episode was inserted.
        buffer = self.train if split == TRAIN else self.heldout
        rows = np.arange(buffer.available - steps, buffer.available)
        return {"episode": episode, "split": "train" if split == TRAIN else "heldout",
                "actions": buffer.field("action", rows), "next_obs": buffer.field("next_obs", rows),
                "return": float(buffer.field("reward", rows).astype(np.float64).sum())}

    def eval_points(self, after: int) -> list[tuple[int, dict[str, Any]]]:
        return sorted((t, e) for t, e in self.events.items() if t > after)

    def check(self) -> dict[str, Any]:
        """The invariants of the data path: a contiguous timeline whose inserted rows are exactly D and D_heldout."""
        tl, n = self.timeline, self.n
        ins = tl["inserted"][:n]
        train_rows = int((ins & (tl["split"][:n] == TRAIN)).sum())
        heldout_rows = int((ins & (tl["split"][:n] == HELDOUT)).sum())
        episodes = self.episode[:n]
        return {
            "env_steps": n, "train": self.train.available, "heldout": self.heldout.available,
            "consistent": train_rows == self.train.available and heldout_rows == self.heldout.available,
            "no_gaps": bool((episodes >= 0).all()), "episodes_ordered": bool((np.diff(episodes) >= 0).all()),
            "duplicates_ignored": self.duplicates,
        }

    # ----------------------------------------------------------------- persistence
    def _write_segment(self, seq: int, chunk: Arrays, events: dict[int, dict[str, Any]],
                       streams: dict[str, Any] | None) -> None:
        # Unique names: an events-only segment and the records after it share their first seq.
        self.segments.append(self._save(f"seg-{seq:012d}-{time.time_ns():020d}.npz", seq, chunk, events, streams))
        if len(self.segments) > COMPACT_EVERY:
            self._fold(extra=(seq, chunk, events), streams=streams)

    def _save(self, name: str, seq: int, chunk: Arrays, events: dict[int, dict[str, Any]],
              streams: dict[str, Any] | None = None) -> Path:
        assert self.directory is not None
        path = self.directory / name
        tmp = path.with_name(path.name + ".tmp")
        with tmp.open("wb") as f:
            np.savez(f, seq=np.int64(seq), events=np.array(json.dumps({str(t): e for t, e in events.items()})),
                     streams=np.array(json.dumps(streams)), **chunk)  # type: ignore[arg-type]
        tmp.replace(path)  # Atomic: a crash mid-write leaves no half file.
        return path

    def _fold(self, extra: tuple[int, Arrays, dict[int, dict[str, Any]]], streams: dict[str, Any] | None) -> None:
        """Folds the segments, and the one being inserted, into one pack of the steps since the last fold;
        past COMPACT_EVERY packs, everything into the snapshot instead.

        A step is written once in a segment, once in a pack and once per snapshot rewrite, which comes
        every COMPACT_EVERY² segments instead of every COMPACT_EVERY: in a lockstep run of 1M steps
        (a segment per step), about 15 rewrites of the whole replay instead of about 3,900. A crash
        between writing a fold and deleting what it replaces leaves both; loading ignores duplicates.
        """
        seq, chunk, events = extra
        assert seq == self.n
        start = 0 if len(self.packs) >= COMPACT_EVERY else self.folded
        part = self._as_chunk(start)
        merged = {k: np.concatenate([part[k], chunk[k]]) for k in part}
        top = self.n + len(chunk["split"])
        kept = {t: e for t, e in {**self.events, **events}.items() if t <= top}  # Events are small: all of them.
        last = streams if len(chunk["split"]) else self.streams  # The streams after step `top`.
        if start == 0:
            self._save("snapshot.npz", 0, merged, kept, last)
            replaced, self.packs = self.segments + self.packs, []
        else:
            self.packs.append(self._save(f"pack-{start:012d}-{time.time_ns():020d}.npz", start, merged, kept, last))
            replaced = self.segments
        for path in replaced:
            path.unlink(missing_ok=True)
        self.segments = []
        self.folded = top

    def _as_chunk(self, start: int) -> Arrays:
        """Steps [start, n) in the insert format (non-inserted rows carry zeros).

        The buffers hold exactly the inserted rows of [0, n) (`check`), so a split's rows of the
        range are its last ones: the cost is that of the range, not of the whole replay.
        """
        tl, n = self.timeline, self.n
        out: Arrays = {k: tl[k][start:n].copy() for k in STEP_FIELDS}
        data = {k: np.zeros((n - start, *v.shape[1:]), v.dtype) for k, v in self.train.tail.items()}
        for split, buf in ((TRAIN, self.train), (HELDOUT, self.heldout)):
            rows = np.flatnonzero(tl["inserted"][start:n] & (tl["split"][start:n] == split))
            part = buf.chunk(buf.available - len(rows), buf.available)
            for k in FIELDS:
                data[k][rows] = part[k]
        data["episode"] = self.episode[start:n].copy()
        out.update(data)
        return out

    def _load(self) -> None:
        assert self.directory is not None
        snapshot = self.directory / "snapshot.npz"
        self.packs = sorted(self.directory.glob("pack-*.npz"))
        self.segments = sorted(self.directory.glob("seg-*.npz"))
        if snapshot.exists():
            self._load_file(snapshot)
        for path in self.packs:
            self._load_file(path)
        self.folded = self.n  # The segments hold what follows.
        for path in self.segments:
            self._load_file(path)
        self.duplicates = 0

    def _load_file(self, path: Path) -> None:
        with np.load(path) as data:
            chunk = {k: data[k] for k in data.files if k not in ("seq", "events", "streams")}
            events = {int(t): e for t, e in json.loads(str(data["events"])).items()}
            streams = json.loads(str(data["streams"])) if "streams" in data.files else None  # (older files: none)
            self.insert(int(data["seq"]), chunk, events, persist=False, streams=streams)
