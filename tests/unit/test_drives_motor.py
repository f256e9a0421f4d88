"""The motor model: position loop lag, velocity/acceleration saturation, quantization, profiles."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drives.motor import Motor, Profile

DT = 0.002


def test_ramp_is_followed_with_the_first_order_lag():
    m = Motor(lag_s=0.01, vmax=1e6, amax=1e8)
    speed = 50_000.0
    for k in range(1, 2000):
        m.follow(speed * k * DT, DT)
    lag = speed * 1999 * DT - m.position
    a = math.exp(-DT / 0.01)
    assert lag == pytest.approx(speed * DT * a / (1 - a), rel=1e-6)
    assert m.velocity == pytest.approx(speed, rel=1e-6)


def test_velocity_and_acceleration_saturate():
    m = Motor(lag_s=0.001, vmax=1000.0, amax=10_000.0)
    speeds = []
    for _ in range(200):
        before = m.velocity
        m.follow(1e9, DT)
        speeds.append(m.velocity)
        assert m.velocity - before <= 10_000.0 * DT + 1e-9
    assert max(speeds) == pytest.approx(1000.0)


def test_encoder_reports_whole_counts_and_the_axis_settles_on_the_count():
    m = Motor(lag_s=0.01, vmax=1e6, amax=1e7, position=0.4)
    assert m.counts == 0 and isinstance(m.counts, int)
    for _ in range(500):
        m.follow(12345.0, DT)
    assert m.counts == 12345 and m.velocity_counts == 0


def test_brake_stops_at_the_deceleration():
    m = Motor(lag_s=0.01, vmax=1e6, amax=1e7, velocity=10_000.0)
    steps = 0
    while not m.stopped:
        m.brake(100_000.0, DT)
        steps += 1
    assert steps == pytest.approx(10_000.0 / 100_000.0 / DT, abs=1)
    assert m.position == pytest.approx(10_000.0**2 / (2 * 100_000.0), rel=0.05)


@given(
    target=st.integers(-200_000, 200_000),
    velocity=st.floats(20_000, 200_000),
    accel=st.floats(10_000, 2_000_000),
)
def test_profile_reaches_the_target_exactly_within_its_limits(target, velocity, accel):
    p = Profile()
    p.reset(0.0)
    p.target = float(target)
    prev = 0.0
    for _ in range(200_000):
        d = p.step(DT, velocity, accel, accel)
        assert abs(d - prev) <= velocity * DT * (1 + 1e-9) + 1e-6
        prev = d
        if p.done:
            break
    assert p.done and p.demand == target


def test_profile_halt_decelerates_to_rest():
    p = Profile()
    p.reset(0.0)
    p.target = 1e7
    for _ in range(100):
        p.step(DT, 50_000, 500_000, 500_000)
    for _ in range(100):
        p.step(DT, 50_000, 500_000, 500_000, halt=True)
    assert p.speed == 0.0 and not p.done
