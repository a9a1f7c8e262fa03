"""rtcontrol.core.clock: the stepped clock moves only when told; the monotonic one sleeps to absolute deadlines."""

from rtcontrol.core.clock import MonotonicClock, SteppedClock, now_ns


def test_stepped_clock_moves_only_when_advanced_or_slept_forward() -> None:
    c = SteppedClock(start_ns=5)
    assert c.ns() == 5 and c.ns() == 5
    c.advance(1_000_000)
    assert c.ns() == 1_000_005 and abs(c.seconds() - 1.000005e-3) < 1e-15
    c.sleep_until(2_000_000)
    assert c.ns() == 2_000_000
    c.sleep_until(10)  # a past deadline does not move time back
    assert c.ns() == 2_000_000


def test_monotonic_clock_sleeps_to_an_absolute_deadline() -> None:
    c = MonotonicClock()
    deadline = now_ns() + 2_000_000
    c.sleep_until(deadline)
    assert c.ns() >= deadline
    before = c.ns()
    c.advance(10**9)  # the real clock ignores lockstep advances
    assert c.ns() - before < 10**9
