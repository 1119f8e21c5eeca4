"""One direction of the emulated network: a delay line in virtual (or monotonic) time.

The same class serves the offline twin (virtual time) and the netem process (its monotonic
clock): `send(t, payload)` when a packet enters, `pop_due(t)` for everything due by t.
"""

from __future__ import annotations

from collections import deque

EPS_S = 1e-9  # release tolerance: a packet due at t is released at t despite float rounding


class Channel:
    def __init__(self, spec: dict, seed: int = 0):
        self.delay_s = float(spec["delay_s"])
        self._queue: deque[tuple[float, bytes]] = deque()
        self.stats = {"received": 0, "delivered": 0, "lost": 0, "dropped": 0, "duplicated": 0,
                      "reordered": 0}

    def target_delay(self, t_s: float) -> float:
        return self.delay_s

    def send(self, t_s: float, payload: bytes) -> None:
        self.stats["received"] += 1
        self._queue.append((t_s + self.target_delay(t_s), payload))

    def next_due(self) -> float | None:
        return self._queue[0][0] if self._queue else None

    def pop_due(self, t_s: float) -> list[bytes]:
        out = []
        q = self._queue
        while q and q[0][0] <= t_s + EPS_S:
            out.append(q.popleft()[1])
        self.stats["delivered"] += len(out)
        return out
