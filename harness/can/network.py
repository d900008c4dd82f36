"""The bus between the nodes: one python-can bus object per node, on one channel.

`--can virtual` (python-can's in-process bus, the default), `--can socketcan:vcan0`, or any
python-can `INTERFACE:CHANNEL`. Frames go through the fault injector, are logged as they reach
the bus (candump .log and Vector .asc, timestamps in simulation time, or wall time in real-time
runs) and are read back by the receiving nodes. `receive` drains a node's queue: it waits until
every frame the other nodes put on the bus has arrived (so the simulated loop stays deterministic
on a real interface too), then takes whatever else has arrived. Frames no node of the harness
sent (another ECU, cansend, an attacker) are `foreign` and counted; they never take the place of
the harness's own, so they delay nothing. Which frames a node uses is the node's business (each
ignores, and counts, those not for it).

A frame is sent, logged and counted with SIGINT and SIGTERM held back, so that an interrupted
run never has a frame counted but not logged (or on the bus but not in the log).
"""

import signal
import threading
import time

import can

from harness.can.codec import FrameCodec
from harness.can.faults import FaultInjector
from harness.rundir import run_files_error
from lkfmu.errors import LkfmuError

NODES = ("controller", "actuator", "vehicle")
RECEIVE_TIMEOUT = 1.0  # s: a frame on the bus that does not arrive by then is reported
MAX_DRAIN = 4096  # frames beyond the expected taken per call (a flooded bus cannot stall a step)
HELD_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class CanError(LkfmuError):
    """The bus cannot be opened or does not deliver frames."""


def parse_bus(spec: str) -> tuple[str, str]:
    """(interface, channel) from `virtual`, `socketcan:vcan0` or `INTERFACE:CHANNEL`."""
    interface, _, channel = spec.partition(":")
    if not interface:
        raise CanError(f"--can {spec!r}: expected INTERFACE[:CHANNEL], e.g. virtual or socketcan:vcan0")
    return interface, channel or ("lkfmu" if interface == "virtual" else "")


class FrameLog:
    """All frames on the bus in candump's log format and in Vector ASC; a file that cannot be
    written is a RunFilesError naming it, as the run's other files are."""

    def __init__(self, directory, channel: str):
        self.writers = []
        for name, open_writer in (("frames.log", lambda path: can.CanutilsLogWriter(path, channel=channel or "can0")),
                                  ("frames.asc", can.ASCWriter)):
            try:
                self.writers.append(open_writer(str(directory / name)))
            except OSError as error:
                self.close()
                raise run_files_error(directory / name, error) from error
        self.count = 0

    def write(self, frame: can.Message, timestamp: float, is_rx: bool = False) -> None:
        """Log a frame sent (T in candump's log, Tx in ASC) or, for a bus node, received."""
        logged = can.Message(arbitration_id=frame.arbitration_id, data=frame.data, timestamp=timestamp,
                             is_extended_id=frame.is_extended_id, is_rx=is_rx)
        for writer in self.writers:  # each frame: `_each` written out, without its call
            try:
                writer.on_message_received(logged)
            except OSError as error:
                raise run_files_error(writer.file.name, error) from error
        self.count += 1

    def flush(self) -> None:
        self._each(lambda writer: writer.file.flush())

    def close(self) -> None:
        self._each(lambda writer: writer.stop())

    def _each(self, act) -> None:
        """`act(writer)` on each log file; an OSError (a full disk) as the RunFilesError naming it."""
        for writer in self.writers:
            try:
                act(writer)
            except OSError as error:
                raise run_files_error(writer.file.name, error) from error


class CanNetwork:
    """The three nodes' buses, the fault injector and the frame log."""

    def __init__(self, spec: str, codec: FrameCodec, faults=(), log: FrameLog | None = None):
        self.interface, self.channel = parse_bus(spec)
        self.codec = codec
        self.injector = FaultInjector(faults, codec)
        self.log = log
        self.buses = {}
        self._hold = None  # SIGINT and SIGTERM held while a frame is sent, logged and counted
        try:
            for node in NODES:
                self.buses[node] = can.Bus(interface=self.interface, channel=self.channel,
                                           receive_own_messages=False)
        except (can.CanError, OSError, ValueError, ImportError) as error:
            self.close()
            raise CanError(f"cannot open CAN bus {spec!r}: {error}") from error
        self.sent = {node: 0 for node in NODES}
        self.received = {node: 0 for node in NODES}  # frames of the harness's nodes
        self.foreign = {node: 0 for node in NODES}  # frames no node of the harness sent
        # per node, frames (`_key`) sent by the others, not yet arrived: plain dicts (a Counter's
        # __missing__ and __delitem__ are Python calls, two of them a frame and receiver)
        self._expected: dict[str, dict[tuple, int]] = {node: {} for node in NODES}
        self._others = {node: tuple(other for other in NODES if other != node) for node in NODES}
        self._outstanding = {node: 0 for node in NODES}
        self._hold = _SignalHold()
        self.wall_start = time.perf_counter()
        self.realtime = False  # set by a real-time master: logs then carry wall time

    def wall_time(self) -> float:
        """Seconds since the network opened (the real-time master's clock)."""
        return time.perf_counter() - self.wall_start

    def start_clock(self, realtime: bool, offset: float = 0.0) -> None:
        """Run the wall clock from now, reading `offset` seconds at this instant."""
        self.realtime = realtime
        self.wall_start = time.perf_counter() - offset

    def transmit(self, node: str, name: str, frame: can.Message, t: float) -> None:
        """Send a node's frame through the fault injector (delayed frames go out later)."""
        for out in self.injector.apply(name, frame, t, node):
            self._put(node, out, t)

    def release(self, t: float) -> None:
        """Put delayed frames whose time has come on the bus, each from the node that sent it."""
        for node, frame in self.injector.due(t):
            self._put(node, frame, t)

    def _put(self, node: str, frame: can.Message, t: float) -> None:
        self._hold.depth += 1
        try:
            try:
                self.buses[node].send(frame)
            except can.CanError as error:
                raise CanError(f"{node}: sending 0x{frame.arbitration_id:X} failed: {error}") from error
            if self.log is not None:
                self.log.write(frame, self.wall_time() if self.realtime else t)
            self.sent[node] += 1
            key = _key(frame)
            for other in self._others[node]:
                expected = self._expected[other]
                expected[key] = expected.get(key, 0) + 1
                self._outstanding[other] += 1
        finally:
            self._hold.release()

    def receive(self, node: str) -> list[can.Message]:
        """Every frame that has arrived for the node, in order: all that the other nodes put on
        the bus since it last read (waiting up to RECEIVE_TIMEOUT for them), and any foreign ones."""
        frames = []
        deadline = time.perf_counter() + RECEIVE_TIMEOUT
        while self._outstanding[node] > 0:
            frame = self.buses[node].recv(timeout=max(0.0, deadline - time.perf_counter()))
            if frame is None:
                raise CanError(f"{node}: {self._outstanding[node]} frames sent on "
                               f"{self.interface}:{self.channel} did not arrive within {RECEIVE_TIMEOUT} s")
            self._sort(node, frame)
            frames.append(frame)
        for _ in range(MAX_DRAIN):
            frame = self.buses[node].recv(timeout=0.0)
            if frame is None:
                break
            self._sort(node, frame)
            frames.append(frame)
        return frames

    def _sort(self, node: str, frame: can.Message) -> None:
        """Count an arrived frame as one of the harness's (sent by another node) or foreign."""
        expected = self._expected[node]
        key = _key(frame)
        count = expected.get(key, 0)
        if count > 0:
            if count > 1:
                expected[key] = count - 1
            else:
                del expected[key]
            self._outstanding[node] -= 1
            self.received[node] += 1
        else:
            self.foreign[node] += 1

    def close(self) -> None:
        if self._hold is not None:
            self._hold.close()
        for bus in self.buses.values():
            bus.shutdown()
        if self.log is not None:
            self.log.close()


def _key(frame: can.Message) -> tuple:
    return frame.arbitration_id, frame.is_extended_id, bytes(frame.data)


class _SignalHold:
    """Holds SIGINT and SIGTERM back while `depth` > 0, then hands them to the handlers that were
    installed before (so Ctrl-C still raises KeyboardInterrupt, just after the frame's books are
    done). Installed for the network's lifetime, in the main thread only: Python runs handlers
    nowhere else."""

    def __init__(self):
        self.depth = 0
        self.pending: list[int] = []
        self.previous = {}
        if threading.current_thread() is threading.main_thread():
            for signum in HELD_SIGNALS:
                self.previous[signum] = signal.signal(signum, self._handle)

    def _handle(self, signum, frame) -> None:
        if self.depth:
            self.pending.append(signum)
        else:
            self._forward(signum, frame)

    def _forward(self, signum, frame) -> None:
        handler = self.previous[signum]
        if callable(handler):
            handler(signum, frame)
        elif handler == signal.SIG_DFL:  # what would have happened: e.g. SIGTERM ends the process
            signal.signal(signum, signal.SIG_DFL)
            signal.raise_signal(signum)

    def release(self) -> None:
        self.depth -= 1
        while not self.depth and self.pending:
            self._forward(self.pending.pop(0), None)

    def close(self) -> None:
        """Put the previous handlers back (unless someone installed others meanwhile)."""
        for signum, handler in self.previous.items():
            if signal.getsignal(signum) == self._handle:
                signal.signal(signum, signal.SIG_DFL if handler is None else handler)  # None: set outside Python
        self.previous = {}
