"""In-memory message bus for the per-robot solvers: delivers round by round, can drop or delay.

Used by ``cbfmix simulate`` and tests in place of Zenoh. Every message is sized as the msgpack
payload it would be on the wire. Loss and delay are seeded, so runs are reproducible.
"""

from __future__ import annotations

from collections import defaultdict

import msgpack
import numpy as np

from cbfmix.core.distributed.view import Message


class InMemoryBus:
    def __init__(
        self, n: int, *, drop: float = 0.0, delay: float = 0.0, delay_rounds: int = 1, seed: int = 0
    ):
        if not (0.0 <= drop < 1.0 and 0.0 <= delay < 1.0):
            raise ValueError("drop and delay are probabilities in [0, 1)")
        self.n = n
        self.drop = drop
        self.delay = delay
        self.delay_rounds = delay_rounds
        self.rng = np.random.default_rng(seed)
        self._held: list[tuple[int, Message]] = []  # (rounds left, message)
        self.sent = np.zeros(n, dtype=np.int64)  # messages sent per robot (this tick)
        self.sent_bytes = np.zeros(n, dtype=np.int64)
        self.dropped = 0
        self._packer = msgpack.Packer()

    def new_tick(self) -> None:
        self.sent[:] = 0
        self.sent_bytes[:] = 0

    def deliver(self, outgoing: list[Message]) -> list[list[Message]]:
        """Deliver one round: returns each robot's inbox."""
        inbox: dict[int, list[Message]] = defaultdict(list)
        still: list[tuple[int, Message]] = []
        for left, msg in self._held:
            if left <= 1:
                inbox[msg.dst].append(msg)
            else:
                still.append((left - 1, msg))
        self._held = still
        for msg in outgoing:
            self.sent[msg.src] += 1
            self.sent_bytes[msg.src] += len(self._packer.pack(msg.to_wire()))
            if self.drop and self.rng.random() < self.drop:
                self.dropped += 1
                continue
            if self.delay and self.rng.random() < self.delay:
                self._held.append((self.delay_rounds, msg))
                continue
            inbox[msg.dst].append(msg)
        return [inbox.get(i, []) for i in range(self.n)]
