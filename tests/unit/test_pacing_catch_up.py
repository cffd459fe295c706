"""Realtime pacing: the grid periods an overrun step skipped are handed to the loop to integrate (the plant
does not stop when the SITL is late); lockstep never skips."""
from sitl.pacing import Lockstep, Realtime


def test_realtime_reports_skipped_periods_once():
    p = Realtime(0.01, 1.0)
    p.start(0.0)
    p.end_step(0.005)                 # on time: nothing skipped
    assert p.catch_up() == 0
    p.end_step(0.0451)                # step 1 ran until 45 ms: grid points 20, 30, 40 ms were missed
    assert p.catch_up() == 3 and p.catch_up() == 0
    assert p.collect_deadline() == 0.05
    p.end_step(0.051)                 # 51 ms, next deadline 60 ms: on time again
    assert p.catch_up() == 0


def test_lockstep_never_catches_up():
    p = Lockstep(0.5)
    p.start(0.0)
    p.end_step(10.0)
    assert p.catch_up() == 0
