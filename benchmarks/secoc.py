"""What SecOC authentication costs per command frame: signing at the sender, verifying at the
actuator, and the whole encode / receive with and without it.

    taskset -c 1 python benchmarks/secoc.py [--frames N] [--repeat R]

Each figure is the best of R rounds of N frames (microseconds per frame); the rounds of all
figures alternate, so that a loaded machine slows them alike and the best round of each is one
with the core to itself. The CMAC is one AES-128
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


def _best(rounds: int, frames: int, works: dict) -> dict:
    """Microseconds per frame of each `work(k)` for k in range(frames), best of `rounds`; a round
    runs every work once (a work may set itself up in `work(None)`, untimed)."""
    best = dict.fromkeys(works, float("inf"))
    for _ in range(rounds):
        for label, work in works.items():
            work(None)
            start = time.perf_counter()
            for k in range(frames):
                work(k)
            best[label] = min(best[label], time.perf_counter() - start)
    return {label: value / frames * 1e6 for label, value in best.items()}


def _signals(k: int) -> dict:
    return {"SteeringAngle": 1e-5 * (k % 6000) - 0.03, "SteerRequest": 1}


class _Receiving:
    """An actuator receiving a fresh stream of frames (set up anew each round)."""

    def __init__(self, codec, frames: int, secoc: bool):
        self.codec, self.frames, self.secoc = codec, frames, secoc

    def __call__(self, k):
        if k is None:
            sender = SecOcSender(KEY, self.codec) if self.secoc else None
            self.stream = [self.codec.encode(NAME, _signals(j), j, sender) for j in range(self.frames)]
            self.actuator = ActuatorNode(self.codec, LIMITS,
                                         secoc=SecOcReceiver(KEY, self.codec) if self.secoc else None)
        else:
            assert self.actuator.receive(self.stream[k], k * 0.01)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=500)
    parser.add_argument("--repeat", type=int, default=40)
    args = parser.parse_args()
    codec = FrameCodec()
    sender, receiver = SecOcSender(KEY, codec), SecOcReceiver(KEY, codec)
    payload = bytes(codec.encode(NAME, _signals(0), 0).data)
    authentic = bytes(codec.encode(NAME, _signals(0), 0, SecOcSender(KEY, codec)).data)
    forged = bytes(codec.encode(NAME, _signals(1), 1).data)  # a valid CRC, no MAC
    works = {
        "sign (freshness value, CMAC, fields)": lambda k: k is None or sender.secure(NAME, payload),
        "verify (reconstruct, CMAC, compare)": lambda k: k is None or receiver.verify(NAME, authentic),
        "verify a forged frame (rejected)": lambda k: k is None or receiver.verify(NAME, forged),
        "encode without SecOC": lambda k: k is None or codec.encode(NAME, _signals(k), k),
        "encode with SecOC": lambda k: k is None or codec.encode(NAME, _signals(k), k, sender),
        "actuator receive without SecOC": _Receiving(codec, args.frames, False),
        "actuator receive with SecOC": _Receiving(codec, args.frames, True),
    }
    best = _best(args.repeat, args.frames, works)
    print(f"{'per frame':44s}{'us':>8s}")
    for label, value in best.items():
        print(f"{label:44s}{value:8.2f}")
    print(f"SecOC adds {best['encode with SecOC'] - best['encode without SecOC']:.2f} us per frame sent and "
          f"{best['actuator receive with SecOC'] - best['actuator receive without SecOC']:.2f} us per frame "
          f"received ({args.frames} frames, best of {args.repeat} rounds)")


if __name__ == "__main__":
    main()
