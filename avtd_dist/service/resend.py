"""The env worker's resend buffer: every record numbered, kept until the replay acknowledges it."""

from __future__ import annotations

from collections import deque
from typing import Any


class ResendBuffer:
    """Sequence-numbered records and step-keyed events not yet acknowledged by the replay.

    The replay acknowledges the highest contiguous sequence number it has made durable; anything
    after it is sent again (after a replay restart the replay's acknowledgement goes back to what
    its snapshot holds, and the same records go again; the replay ignores the ones it has).

    Args:
        start: the sequence number of the first record (the replay's count on a restart).
    """

    def __init__(self, start: int = 0) -> None:
        self.acked = start
        self.records: deque[dict[str, Any]] = deque()
        self.events: dict[int, dict[str, Any]] = {}  # Keyed by the env step they follow.
        self.sent = start  # Records before this were sent at least once.

    @property
    def next_seq(self) -> int:
        return self.acked + len(self.records)

    @property
    def unsent(self) -> int:
        return self.next_seq - self.sent

    def append(self, record: dict[str, Any]) -> int:
        """Adds a record; returns its sequence number."""
        self.records.append(record)
        return self.next_seq - 1

    def add_event(self, env_steps: int, info: dict[str, Any]) -> None:
        """An event that follows record env_steps − 1 (an evaluation point)."""
        self.events[env_steps] = info

    def pending(self) -> tuple[int, list[dict[str, Any]], dict[int, dict[str, Any]]]:
        """(first sequence number, the unacknowledged records, the unacknowledged events)."""
        self.sent = self.next_seq
        return self.acked, list(self.records), dict(self.events)

    def ack(self, upto: int) -> None:
        """The replay holds every record before `upto` (and every event at or before it)."""
        if upto > self.next_seq:
            raise ValueError(f"ack {upto} beyond the last record sent ({self.next_seq})")
        while self.acked < upto:
            self.records.popleft()
            self.acked += 1
        for t in [t for t in self.events if t <= upto]:
            del self.events[t]
        # A replay that lost records (restart) acknowledges less than was sent: send again.
        self.sent = max(self.sent, self.acked) if upto >= self.sent else self.acked
