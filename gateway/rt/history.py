"""What the drives held at each SYNC: the targets the loop wrote, by SYNC number.

A drive latches, at each SYNC, the last target it received before it. A SYNC that went out while
the loop wrote nothing (the loop, the process or the machine late, the kernel-timed SYNC on time)
latches the target of the SYNC before it again. The following error of a TPDO is measured against
that target; read from a ring slot nobody wrote since `size` SYNCs ago it was an old target, a
spurious following error of up to `size` cycles of motion (X -3.06 mm against its 2 mm window
after a 5-cycle stall inside UML; 1.22 mm on B1 against 1 mm after one late cycle).
"""

from __future__ import annotations


class SyncHistory:
    """A ring of values by SYNC number: `put(n, v)` is what was written before SYNC n, and the SYNC
    numbers since the previous put (which got nothing new) hold the previous value."""

    def __init__(self, size: int, initial):
        self.size = size
        self._ring = [initial] * size
        self.newest = 0
        """The SYNC number of the last put."""

    def put(self, n: int, value) -> None:
        ring, size = self._ring, self.size
        held = ring[self.newest % size]
        for k in range(max(self.newest + 1, n - size + 1), n):
            ring[k % size] = held
        ring[n % size] = value
        self.newest = n

    def get(self, n: int):
        """The value that stood at SYNC n: the newest put at or before n (the ring keeps `size`)."""
        if n >= self.newest:
            return self._ring[self.newest % self.size]
        return self._ring[max(n, self.newest - self.size + 1) % self.size]
