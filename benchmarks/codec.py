"""What the CAN frame codec costs per frame: `FrameCodec.encode` and `decode` of every DBC message,
and the ECU's work per feedback cycle (decode the 3 feedback frames, encode the 2 commands).

    taskset -c 1 python benchmarks/codec.py [--frames N] [--rounds R]

Each frame is timed on its own (perf_counter_ns; the timer's own cost, printed, is included):
median and p99 in microseconds over R rounds of N frames per message, the messages' rounds
interleaved so that a loaded machine slows them alike. The signal values sweep each signal's
DBC range and 10 % beyond it (saturated), the counters run on. Targets: encode <= 12 us,
decode <= 6 us per frame on a quiet core. The process pins itself to the first core it may use.
"""

import argparse
import gc
import os
import time

import numpy as np

from harness.can.codec import PROTECTION_SIGNALS, FrameCodec

FEEDBACK = ("VehicleMotion", "VehiclePose", "VehicleYaw")
COMMANDS = ("SteeringCommand", "BrakeCommand")


def _signals(message, k: int, frames: int) -> dict:
    """The k-th of `frames` values sweeping each payload signal's range, 10 % beyond each end."""
    values = {}
    for signal in message.signals:
        if signal.name not in ("Counter", *PROTECTION_SIGNALS):
            span = signal.maximum - signal.minimum
            values[signal.name] = signal.minimum - 0.1 * span + 1.2 * span * ((k * 7919) % frames) / frames
    return values


def _timed(work, items) -> list[float]:
    """Microseconds of `work(item)` for each item."""
    clock, out = time.perf_counter_ns, []
    for item in items:
        start = clock()
        work(item)
        out.append((clock() - start) / 1e3)
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    codec = FrameCodec()
    names = [m.name for m in codec.db.messages]
    inputs = {name: [(_signals(codec.message(name), k, args.frames), k) for k in range(args.frames)] for name in names}
    frames = {name: [codec.encode(name, values, k) for values, k in inputs[name]] for name in names}
    cycles = [([frames[name][k] for name in FEEDBACK], [inputs[name][k] for name in COMMANDS])
              for k in range(args.frames)]

    def cycle(work):
        feedback, commands = work
        for frame in feedback:
            codec.decode(frame)
        for name, (values, counter) in zip(COMMANDS, commands):
            codec.encode(name, values, counter)

    encode, decode, per_cycle = {name: [] for name in names}, {name: [] for name in names}, []
    timer = _timed(lambda item: None, range(args.frames))
    gc.collect()
    for _ in range(args.rounds):
        for name in names:
            encode[name] += _timed(lambda item, name=name: codec.encode(name, *item), inputs[name])
            decode[name] += _timed(codec.decode, frames[name])
        per_cycle += _timed(cycle, cycles)
    print(f"per frame [us], {args.rounds} x {args.frames} frames per message (timer {np.median(timer):.2f} us "
          "included)")
    print(f"{'message':20s}{'encode median':>15s}{'p99':>8s}{'decode median':>15s}{'p99':>8s}")
    for name in names:
        print(f"{name:20s}{np.median(encode[name]):15.2f}{np.percentile(encode[name], 99):8.2f}"
              f"{np.median(decode[name]):15.2f}{np.percentile(decode[name], 99):8.2f}")
    every_encode, every_decode = sum(encode.values(), []), sum(decode.values(), [])
    print(f"{'all':20s}{np.median(every_encode):15.2f}{np.percentile(every_encode, 99):8.2f}"
          f"{np.median(every_decode):15.2f}{np.percentile(every_decode, 99):8.2f}")
    print(f"ECU cycle (decode {len(FEEDBACK)} feedback frames, encode {len(COMMANDS)} commands): median "
          f"{np.median(per_cycle):.2f} us, p99 {np.percentile(per_cycle, 99):.2f} us")
    print("targets on a quiet core: encode <= 12 us, decode <= 6 us per frame")


if __name__ == "__main__":
    main()
