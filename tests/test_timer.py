"""rtcontrol.runtime.timer: absolute deadlines; an overrun skips whole periods instead of catching up."""

from rtcontrol.core.clock import SteppedClock
from rtcontrol.runtime.timer import PeriodicTimer


def test_on_time_cycles_keep_the_period_and_report_the_wakeup_latency() -> None:
    clock = SteppedClock(start_ns=0)
    timer = PeriodicTimer(1000, clock)
    for k in range(1, 4):
        assert timer.wait() == 0 and clock.ns() == 1000 * k
        clock.advance(300)  # the cycle's work
        assert timer.finish() == 0


def test_an_overrun_skips_whole_periods_and_never_bursts() -> None:
    clock = SteppedClock(start_ns=0)
    timer = PeriodicTimer(1000, clock)
    timer.wait()  # t = 1000
    clock.advance(3500)  # a 3.5-period stall: t = 4500
    assert timer.finish() == 3  # deadlines 2000, 3000, 4000 missed
    assert timer.deadline_ns == 5000
    assert timer.wait() == 0 and clock.ns() == 5000  # the next cycle waits for its own deadline


def test_a_late_wakeup_is_measured_against_the_deadline() -> None:
    clock = SteppedClock(start_ns=0)
    timer = PeriodicTimer(1000, clock)
    clock.advance(1200)  # already past the first deadline when waiting
    assert timer.wait() == 200
