"""What SecOC authentication costs per command frame: signing at the sender, verifying at the
actuator, and the whole encode / receive with and without it.

    taskset -c 1 python benchmarks/secoc.py [--frames N] [--repeat R]

Each figure is the best of R rounds of N frames (microseconds per frame). The CMAC is one AES-128
CMAC of 18 bytes (two AES blocks) with the cryptography package; the rest is the codec's and the
actuator's Python. A forged frame costs the actuator one CMAC, a replayed one two.
"""

import argparse
import time

from harness.can.actuator import ActuatorLimits, ActuatorNode
from harness.can.codec import FrameCodec
from harness.can.secoc import SecOcReceiver, SecOcSender

KEY = bytes(range(16))
NAME = "SteeringCommand"
LIMITS = ActuatorLimits(max_steering_rate=1e6, max_braking_rate=1e6)


def _best(rounds: int, frames: int, work) -> float:
    """Microseconds per frame of `work(k)` for k in range(frames), best of `rounds`."""
    best = float("inf")
    for _ in range(rounds):
        start = time.perf_counter()
        for k in range(frames):
            work(k)
        best = min(best, time.perf_counter() - start)
    return best / frames * 1e6


def _signals(k: int) -> dict:
    return {"SteeringAngle": 1e-5 * (k % 6000) - 0.03, "SteerRequest": 1}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20000)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    codec = FrameCodec()
    n, rounds = args.frames, args.repeat

    sender = SecOcSender(KEY, codec)
    payload = bytes(codec.encode(NAME, _signals(0), 0).data)
    sign = _best(rounds, n, lambda k: sender.secure(NAME, payload))
    encode_plain = _best(rounds, n, lambda k: codec.encode(NAME, _signals(k), k))
    encode_secured = _best(rounds, n, lambda k: codec.encode(NAME, _signals(k), k, sender))

    def receive_all(secoc):
        """Receive time per frame of a fresh stream (a new sender and actuator per round)."""
        best = float("inf")
        for _ in range(rounds):
            stream_sender = SecOcSender(KEY, codec) if secoc else None
            frames = [codec.encode(NAME, _signals(k), k, stream_sender) for k in range(n)]
            actuator = ActuatorNode(codec, LIMITS, secoc=SecOcReceiver(KEY, codec) if secoc else None)
            start = time.perf_counter()
            for k, frame in enumerate(frames):
                actuator.receive(frame, k * 0.01)
            best = min(best, time.perf_counter() - start)
            assert actuator.report.accepted == n, actuator.report
        return best / n * 1e6

    receive_plain, receive_secured = receive_all(False), receive_all(True)
    receiver = SecOcReceiver(KEY, codec)
    authentic = bytes(codec.encode(NAME, _signals(0), 0, SecOcSender(KEY, codec)).data)
    verify = _best(rounds, n, lambda k: receiver.verify(NAME, authentic))  # nothing accepted: the same work
    forged = bytes(codec.encode(NAME, _signals(1), 1).data)  # a valid CRC, no MAC
    reject = _best(rounds, n, lambda k: receiver.verify(NAME, forged))

    print(f"{'per frame':44s}{'us':>8s}")
    for label, value in (("sign (freshness value, CMAC, fields)", sign),
                         ("verify (reconstruct, CMAC, compare)", verify),
                         ("verify a forged frame (rejected)", reject),
                         ("encode without SecOC", encode_plain),
                         ("encode with SecOC", encode_secured),
                         ("actuator receive without SecOC", receive_plain),
                         ("actuator receive with SecOC", receive_secured)):
        print(f"{label:44s}{value:8.2f}")
    print(f"SecOC adds {encode_secured - encode_plain:.2f} us per frame sent and "
          f"{receive_secured - receive_plain:.2f} us per frame received ({n} frames, best of {rounds})")


if __name__ == "__main__":
    main()
