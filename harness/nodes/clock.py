"""A node's real-time clock: simulated seconds on the wall clock, absolute deadlines.

`NodeClock.now()` reads simulated time since `start()`: wall seconds divided by `time_scale`
(1: real time; 20: a simulated second takes 20 wall seconds, for slow machines such as an
emulated guest). Deadlines are absolute (the k-th step is due at k h, never "h after the last
one"), so lateness never accumulates into drift. `wait_until` sleeps until shortly before the
deadline and spins the rest. `arrival` reads a frame's receive timestamp (SocketCAN's and
udp_multicast's: the kernel's, on the epoch clock) on this clock. `raise_priority` has a node
run before the host's other work where it may: on a 2-core host with two busy processes beside
the nodes, the MPC's command lateness at time scale 1 went from 86-333 ms (actuator fallbacks)
to 6 ms at most, the plant's step lateness from 220-720 ms to 8-13 ms (benchmarks/node_lateness.py).
"""

import gc
import math
import os
import time
from contextlib import contextmanager

SPIN = 0.0003  # wall s spun before a deadline (the sleep's wake-up is later by up to about that)
TRUSTED_AGE = 1.0  # wall s: an older receive timestamp is taken for another time base's


class NodeClock:
    def __init__(self, time_scale: float = 1.0):
        if not time_scale > 0:
            raise ValueError(f"time scale must be > 0 (wall seconds per simulated second), got {time_scale}")
        self.time_scale = time_scale
        self.origin = time.perf_counter()

    def start(self, offset: float = 0.0) -> None:
        """Simulated time `offset` is now."""
        self.origin = time.perf_counter() - offset * self.time_scale

    def arrival(self, stamp: float | None) -> float:
        """The simulated time a frame with receive timestamp `stamp` arrived: the stamp read on
        this clock when it is an epoch time of the last TRUSTED_AGE wall seconds, else now (an
        interface with another time base, or none)."""
        now = self.now()
        age = time.time() - stamp if stamp else math.inf
        return now - age / self.time_scale if 0.0 <= age <= TRUSTED_AGE else now

    def now(self) -> float:
        return (time.perf_counter() - self.origin) / self.time_scale

    def wall(self, t: float) -> float:
        """The perf_counter reading at simulated time t."""
        return self.origin + t * self.time_scale

    def remaining(self, t: float) -> float:
        """Wall seconds until simulated time t (negative: past)."""
        return self.wall(t) - time.perf_counter()

    def wait_until(self, t: float) -> float:
        """Return at simulated time t (sleep, then spin the last SPIN); the lateness in
        simulated seconds."""
        deadline = self.wall(t)
        remaining = deadline - time.perf_counter()
        if remaining > SPIN:
            time.sleep(remaining - SPIN)
        while (now := time.perf_counter()) < deadline:
            pass
        return (now - deadline) / self.time_scale


NODE_NICENESS = -10  # the niceness a node asks for: a share of a busy core about 9 times a default process's


def raise_priority() -> str | None:
    """Lower this process's niceness to NODE_NICENESS (root or CAP_SYS_NICE); None when done or
    already there, else why not (the node runs on at its niceness)."""
    try:
        current = os.nice(0)
        if current > NODE_NICENESS:
            os.nice(NODE_NICENESS - current)
    except OSError as error:
        return f"its scheduling priority stays (niceness {os.nice(0)}): {error.strerror}"
    return None


@contextmanager
def no_collector_pauses():
    """Freeze the objects so far and switch the cyclic collector off for a paced loop."""
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.enable()
        gc.unfreeze()
