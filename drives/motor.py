"""The simulated axis: a position loop with velocity and acceleration saturation, in encoder counts.

The loop is first order with time constant `lag_s` (the following lag: at constant speed v the
actual position trails the demand by v * dt * a / (1 - a), a = exp(-dt / lag_s), about
v * (lag_s - dt / 2)); its speed is clipped to `vmax`
and its change of speed to `amax`. The encoder reports whole counts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class Motor:
    """One axis. Position in counts (float, the encoder rounds), velocity in counts/s.

    lag_s: position-loop time constant, s. vmax: counts/s. amax: counts/s^2.
    """

    lag_s: float
    vmax: float
    amax: float
    position: float = 0.0
    velocity: float = 0.0

    @property
    def counts(self) -> int:
        """Encoder reading: the position quantized to whole counts."""
        return round(self.position)

    @property
    def velocity_counts(self) -> int:
        return round(self.velocity)

    def follow(self, demand: float, dt: float) -> None:
        """Advance dt seconds with the position loop closed on `demand` (counts)."""
        # Exact discretisation of the first-order loop, so large dt/lag ratios stay stable.
        wanted = (demand - self.position) * (1.0 - math.exp(-dt / self.lag_s)) / dt
        self._move(wanted, self.amax, dt)

    def brake(self, decel: float, dt: float) -> None:
        """Advance dt seconds decelerating to standstill at `decel` counts/s^2."""
        self._move(0.0, decel, dt)

    def hold(self) -> None:
        """Loop open (not enabled): the brake holds the axis where it is."""
        self.velocity = 0.0

    @property
    def stopped(self) -> bool:
        return self.velocity == 0.0

    def _move(self, wanted: float, accel: float, dt: float) -> None:
        wanted = max(-self.vmax, min(self.vmax, wanted))
        dv = max(-accel * dt, min(accel * dt, wanted - self.velocity))
        new_v = self.velocity + dv
        self.position += 0.5 * (self.velocity + new_v) * dt
        # Below one count per cycle of speed the axis is at rest (no creeping on rounding).
        self.velocity = 0.0 if wanted == 0.0 and abs(new_v) * dt < 0.5 else new_v


@dataclass
class Profile:
    """Profile position (mode 1) set-point generator: a trapezoidal demand toward `target`.

    velocity: 0x6081 (counts/s), accel and decel: 0x6083, 0x6084 (counts/s^2).
    """

    demand: float = 0.0
    speed: float = 0.0
    target: float = 0.0

    def reset(self, position: float) -> None:
        self.demand = self.target = position
        self.speed = 0.0

    @property
    def done(self) -> bool:
        return self.demand == self.target and self.speed == 0.0

    def step(self, dt: float, velocity: float, accel: float, decel: float, halt: bool = False) -> float:
        """Advance the demand by dt; with `halt` it decelerates to rest instead. Returns the demand."""
        togo = self.target - self.demand
        direction = 1.0 if togo > 0 else -1.0
        stop_dist = self.speed * self.speed / (2.0 * decel)
        moving_away = self.speed * direction < 0
        if halt or moving_away or abs(togo) <= stop_dist + abs(self.speed) * dt:
            new_speed = self.speed - math.copysign(min(abs(self.speed), decel * dt), self.speed)
        else:
            new_speed = self.speed + direction * accel * dt
            new_speed = math.copysign(min(abs(new_speed), velocity), new_speed)
        step = 0.5 * (self.speed + new_speed) * dt
        self.speed = new_speed
        if not halt and step * togo >= 0 and abs(togo) <= abs(step):
            self.demand, self.speed = self.target, 0.0  # arrived: land exactly on the target
        else:
            self.demand += step
        return self.demand
