"""What the drives held at each SYNC: the targets the loop wrote, by SYNC number.

A drive latches, at each SYNC, the target the loop wrote for it. A SYNC that went out while the
loop wrote nothing for it (the loop, the process or the machine late, the kernel-timed SYNC on
time) got none: a drive that extrapolates set-points (gateway.master.layout, counted) went on at
the velocity of the last two set-points for up to `extrapolate` SYNCs, then held; one that does not
held the target before. The following error of a TPDO is measured against that. Read from a ring
slot nobody wrote since `size` SYNCs ago it was an old target, a spurious following error of up to
`size` cycles of motion (X -3.06 mm against its 2 mm window after a 5-cycle stall inside UML; 1.22
mm on B1 against 1 mm after one late cycle).
"""

from __future__ import annotations


class SyncHistory:
    """A ring of per-axis targets by SYNC number: `put(n, v)` is what was written for SYNC n; a SYNC
    between two puts, or after the last, stands at the drives' extrapolation of the last two puts
    (`extrapolate` SYNCs at most; 0: the previous value held)."""

    def __init__(self, size: int, initial: list, extrapolate: int = 0):
        self.size = size
        self.extrapolate = extrapolate
        self._ring = [initial] * size
        self.newest = 0
        """The SYNC number of the last put."""
        self._before: tuple[int, list] | None = None  # (n, value) of the put before the newest

    def put(self, n: int, value: list) -> None:
        ring, size = self._ring, self.size
        for k in range(max(self.newest + 1, n - size + 1), n):
            ring[k % size] = self._beyond(k)
        self._before = (self.newest, ring[self.newest % size])
        ring[n % size] = value
        self.newest = n

    def get(self, n: int) -> list:
        """The value that stood at SYNC n (the ring keeps `size`)."""
        if n > self.newest:
            return self._beyond(n)
        return self._ring[max(n, self.newest - self.size + 1) % self.size]

    def _beyond(self, n: int) -> list:
        """What stood at SYNC n > newest, no set-point since: the last put, extrapolated."""
        last = self._ring[self.newest % self.size]
        steps = min(n - self.newest, self.extrapolate)
        if not steps or self._before is None:
            return last
        m, before = self._before
        k = steps / max(1, self.newest - m)
        return [round(b + (b - a) * k) for a, b in zip(before, last)]
