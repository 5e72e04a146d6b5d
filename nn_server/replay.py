"""A bounded, thread-safe replay ring for online training (train_frame).

Frames go in at the back; when full, the oldest is evicted. A mini-batch takes the not-yet-used ("fresh") frames
first, oldest first, up to `fresh_max` of the batch, and fills the rest uniformly from the whole ring. The ring
counts the fresh fraction of what it hands out. Training starts once it holds `min_fill` frames.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class _Entry:
    item: Any
    uses: int = 0


class ReplayRing:
    def __init__(self, capacity: int = 256, min_fill: int = 64, fresh_max: float = 0.5) -> None:
        if capacity < 1 or min_fill < 1 or min_fill > capacity:
            raise ValueError(f"need 1 <= min_fill <= capacity, got min_fill={min_fill}, capacity={capacity}")
        self.capacity = capacity
        self.min_fill = min_fill
        self.fresh_max = fresh_max
        self._ring: deque[_Entry] = deque(maxlen=capacity)
        self._lock = threading.Lock()
        self.added = 0
        self.evicted = 0
        self.served = 0
        self.served_fresh = 0

    def __len__(self) -> int:
        with self._lock:
            return len(self._ring)

    def ready(self) -> bool:
        return len(self) >= self.min_fill

    def add(self, item: Any) -> None:
        with self._lock:
            if len(self._ring) == self.capacity:
                self.evicted += 1
            self._ring.append(_Entry(item))
            self.added += 1

    def sample(self, n: int, rng: np.random.Generator) -> tuple[list[Any], int]:
        """n items (fresh ones first, then uniform with replacement); returns (items, number fresh)."""
        with self._lock:
            if not self._ring:
                raise ValueError("replay ring is empty")
            entries = list(self._ring)
            fresh = [e for e in entries if e.uses == 0][: int(np.ceil(self.fresh_max * n))]
            picks = fresh + [entries[i] for i in rng.integers(0, len(entries), size=n - len(fresh))]
            for e in picks:
                e.uses += 1
            self.served += n
            self.served_fresh += len(fresh)
            return [e.item for e in picks], len(fresh)

    def items(self) -> list[Any]:
        with self._lock:
            return [e.item for e in self._ring]

    def clear(self) -> None:
        with self._lock:
            self._ring.clear()

    def stats(self) -> dict:
        with self._lock:
            return {
                "size": len(self._ring),
                "capacity": self.capacity,
                "min_fill": self.min_fill,
                "added": self.added,
                "evicted": self.evicted,
                "fresh_fraction_total": (self.served_fresh / self.served) if self.served else 0.0,
            }
