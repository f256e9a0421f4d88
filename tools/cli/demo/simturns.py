"""Turns between the simulated-time loop and the thread that drives a run.

The loop's thread runs the cell; the driver (run_sim's thread) waits for the job's end, then runs
the drilling alignment: it measures the normal, plans a move, streams it, measures again. Were the
two to run at once, how much simulated time passed during the driver's work would depend on the
machine, and so would the outcome (a normal measured while the axes still settle). So they take
turns. While the driver has the cell the loop stands still inside its tick (SteppedClock.on_tick,
before the cycle's SYNC). The driver hands it back until a condition on the loop holds at a tick
(the job has ended, a move has ended); a command it submits meanwhile is taken at the cycle right
after the one the loop stood still in.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from gateway.daemon import Gateway, MotionInterface
from gateway.states import LoopState as S

POLL_S = 0.001
"""How often (wall time) a standing loop looks for a submitted command."""


class Turns:
    """Whose turn it is: the loop's (`until` not yet met) or the driver's."""

    def __init__(self, gw: Gateway):
        self.gw = gw
        self._cond = threading.Condition()
        self._driver_turn = False
        self._until: Callable[[], bool] | None = None
        self._free = False

    def tick(self) -> None:
        """In the loop's thread, every cycle: once `until` holds, stand still until the driver hands
        the cell back or submits a command."""
        if self._until is None or self._free or not self._until():
            return
        with self._cond:
            self._until, self._driver_turn = None, True
            self._cond.notify_all()
            while self._driver_turn and not self._free:
                if self._until is not None and self.gw.loop.commands_waiting:
                    self._driver_turn = False
                    break
                self._cond.wait(POLL_S)

    def run_until(self, until: Callable[[], bool], timeout_s: float, waiting: Callable[[], None]) -> None:
        """Driver: the loop runs until `until()` holds at one of its ticks, then stands still.
        `waiting` is called about every 0.2 s meanwhile; TimeoutError after `timeout_s` (wall)."""
        self.hand_over(until)
        self.wait_turn(timeout_s, waiting)

    def hand_over(self, until: Callable[[], bool]) -> None:
        """Driver: the loop runs (at once, or if it stands, from the next command the driver
        submits) until `until()` holds."""
        with self._cond:  # a running loop reads it at its next tick; a standing one polls
            self._until = until

    def wait_turn(self, timeout_s: float, waiting: Callable[[], None] = lambda: None) -> None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._driver_turn:
                if time.monotonic() > deadline:
                    raise TimeoutError(
                        f"the simulated cell did not get there within {timeout_s:g} s of wall time"
                    )
                self._cond.wait(0.2)
                waiting()

    def release(self) -> None:
        """The loop runs freely from now on (before the gateway closes)."""
        with self._cond:
            self._free = True
            self._cond.notify_all()


class TurnMotion(MotionInterface):
    """The gateway's moves for the drilling alignment, each run in the loop's turn."""

    def __init__(self, gw: Gateway, turns: Turns):
        super().__init__(gw)
        self.turns = turns

    def move_to(self, pose, timeout_s: float = 60.0):
        # the loop's own state, not its snapshot: that is the last cycle's, from before the move
        self.turns.hand_over(lambda: self._gw.loop.state in (S.IDLE, S.FAULT))
        self._gw.move(pose)  # planned while the loop stands, taken at its next cycle
        self.turns.wait_turn(timeout_s)
        self._gw.wait_idle(timeout_s)  # at once: the move has ended (or faulted, which raises)
        return self.current_pose()
