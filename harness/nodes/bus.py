"""One bus node's connection: a python-can bus, and the log of every frame it sent and received.

The log (`frames.log` in candump's format with T/R marks, `frames.asc`, harness/can/network.py's
FrameLog) carries wall-clock (epoch) timestamps, the clock candump uses, so two nodes' logs and a
capture of the bus can be laid side by side. A received frame keeps the timestamp the interface
gave it (SocketCAN: the kernel's receive time). `udp_multicast` delivers a node's own frames back
to it; they are recognised (same ID and payload as one sent and not yet seen) and dropped, as
SocketCAN drops them. The node classes of harness/can/nodes.py send through `transmit`. Frames
are written to the log by `write_log`, which a node's loop calls once its urgent work is done,
so that logging is never between a frame's arrival and the answer to it; `flush` and `close`
write what is left.
"""

import time
from collections import Counter

import can

from harness.can.network import CanError, FrameLog, parse_bus

ECHOING_INTERFACES = ("udp_multicast",)  # interfaces that deliver a node's own frames to it


def _key(frame: can.Message) -> tuple:
    return frame.arbitration_id, bytes(frame.data)


class NodeBus:
    """A bus node's single connection; `wall_time()` and `realtime` serve ControllerNode.tick."""

    def __init__(self, spec: str, directory, clock):
        self.interface, self.channel = parse_bus(spec)
        if self.interface == "virtual":
            raise CanError("--can virtual is python-can's in-process bus: two processes cannot meet on it; "
                           "use socketcan:vcan0, udp_multicast:239.74.163.2 (in a network namespace) or an adapter")
        kwargs = {"fd": False} if self.interface == "udp_multicast" else {}
        try:
            self.bus = can.Bus(interface=self.interface, channel=self.channel, receive_own_messages=False,
                               **kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as error:
            raise CanError(f"cannot open CAN bus {spec!r}: {error}") from error
        self.spec = spec
        self.clock = clock
        self.realtime = True
        self.log = FrameLog(directory, self.channel)
        self._unlogged = []  # (frame, epoch timestamp, received) not yet written to the log
        self.sent = 0
        self.received = 0
        self._echoes = Counter() if self.interface in ECHOING_INTERFACES else None

    def wall_time(self) -> float:
        return self.clock.now()

    def transmit(self, node: str, name: str, frame: can.Message, t: float) -> None:
        try:
            self.bus.send(frame)
        except can.CanError as error:
            raise CanError(f"{node}: sending {name} (0x{frame.arbitration_id:X}) failed: {error}") from error
        self._unlogged.append((frame, time.time(), False))
        self.sent += 1
        if self._echoes is not None:
            self._echoes[_key(frame)] += 1

    def recv(self, timeout: float) -> can.Message | None:
        """The next frame of another node within `timeout` wall seconds (0: only one already
        there); None when none came."""
        deadline = time.perf_counter() + timeout
        while True:
            frame = self.bus.recv(timeout=max(0.0, deadline - time.perf_counter()))
            if frame is None:
                return None
            if self._echoes is not None and self._echoes[_key(frame)] > 0:
                self._echoes[_key(frame)] -= 1
                continue
            self._unlogged.append((frame, frame.timestamp or time.time(), True))
            self.received += 1
            return frame

    def write_log(self) -> None:
        """Log the frames sent and received since the last call, in their order."""
        for frame, timestamp, received in self._unlogged:
            self.log.write(frame, timestamp, is_rx=received)
        self._unlogged.clear()

    def flush(self) -> None:
        self.write_log()
        self.log.flush()

    def close(self) -> None:
        self.bus.shutdown()
        self.write_log()
        self.log.close()
