"""Capped exponential back-off with jitter, shared by stream reconnects and Redis retries."""

from __future__ import annotations

import random
import threading
from dataclasses import dataclass, field


@dataclass
class Backoff:
    """Delays ``initial * factor**n`` capped at ``cap``, each scaled by a random factor in ``[1 - jitter, 1]``.

    Jitter spreads the retries of many cameras (or many workers) that lost the same server at
    the same moment, so they do not all hammer it again in lock-step.
    """

    initial: float = 0.5
    cap: float = 10.0
    factor: float = 2.0
    jitter: float = 0.5
    rng: random.Random = field(default_factory=random.Random, repr=False)
    attempts: int = 0

    def __post_init__(self) -> None:
        if self.initial <= 0 or self.cap < self.initial or self.factor < 1 or not 0 <= self.jitter < 1:
            raise ValueError(
                f"invalid back-off: need 0 < initial <= cap, factor >= 1 and 0 <= jitter < 1; "
                f"got initial={self.initial}, cap={self.cap}, factor={self.factor}, jitter={self.jitter}"
            )

    def peek(self) -> float:
        """The un-jittered delay the next call to :meth:`next_delay` is based on."""
        return min(self.cap, self.initial * self.factor ** min(self.attempts, 64))

    def next_delay(self) -> float:
        delay = self.peek() * (1.0 - self.jitter * self.rng.random())
        self.attempts += 1
        return delay

    def reset(self) -> None:
        self.attempts = 0

    def sleep(self, stop: threading.Event) -> bool:
        """Wait the next delay; return True if ``stop`` was set meanwhile (so callers can exit at once)."""
        return stop.wait(self.next_delay())
