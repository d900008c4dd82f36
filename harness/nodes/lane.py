"""The ECU's lane input (`lkfmu ecu --lane-from bus`): the camera's lane set as feedback, the
road rebuilt from it (lkfmu/lane_road.py).

The five messages of the lane set (harness/can/camera.py LANE_SET) are checked frame by frame with
the feedback's rules (harness/can/feedback.py `FeedbackInput`: length, E2E CRC, counter; stale
after FEEDBACK_TIMEOUT_CYCLES of their 50 ms cycle, their GenMsgTimeoutTime; MaxBadFrames rejected
in a row). The messages with one E2E counter form a lane set; the camera sends it right after a
feedback set, with the state of that set's instant, so a complete lane set belongs to the feedback
set whose bus time is nearest its arrival (it must complete within half a feedback cycle, 5 ms, of
that set's bus time: the eleven frames take about 3 ms at 500 kbit/s), and the road is rebuilt (`LaneMap.update`) once that set
is in, placed by its pose. A lane set completed before bus time started is dropped (its instant
is unknown), and so is one whose feedback set never came (it is looked for HISTORY sets long).
A lane set that describes no road (lkfmu/lane_road.py REJECTIONS) is counted under its reason
with an event, and the ECU goes on with the road it has (or waits for a first one), for as long as
a lane frame's timeout: with no road from a lane set for that long, it drops its request
(stale_feedback), as it does when the frames stop.
"""

import math

from harness.can.camera import LANE_SET, lane_set
from harness.can.codec import COUNTER_MODULUS
from harness.can.feedback import FEEDBACK_TIMEOUT_CYCLES, FeedbackInput
from lkfmu.lane_road import REJECTIONS, LaneMap, LaneSetRejected
from lkfmu.vehicle import PSI, X, Y


class LaneInput:
    """`take(frame, tau)` a lane frame at bus time tau (None before bus time starts); `match(sets)`
    rebuilds the road from a complete lane set once its feedback set is among `sets`; `road` and
    `instant` (its lane set's bus time) are the latest."""

    def __init__(self, codec, limits, events, cycle: float):
        self.input = FeedbackInput(codec, limits, events, start=0.0, messages=LANE_SET, what="lane set")
        self.ids = {codec.message(name).frame_id for name in LANE_SET}
        self.events = events
        self.cycle = cycle  # the feedback's: a lane set's instant is on its grid
        self.lane_cycle = codec.cycle_time(LANE_SET[0])
        self.timeout = FEEDBACK_TIMEOUT_CYCLES * self.lane_cycle
        self.pending: dict[int, dict] = {}  # E2E counter: {message: signals}
        self.complete: list[tuple[int, dict]] = []  # (feedback set index, signals) awaiting their set
        self.map = LaneMap()
        self.road = None
        self.instant = -math.inf
        self.sets_used = 0
        self.sets_dropped = 0  # complete, but no feedback set of their instant
        self.sets_rejected = dict.fromkeys(REJECTIONS, 0)  # complete and matched, but no road

    def takes(self, frame) -> bool:
        """Whether a frame is one of the lane set's (by ID; the input checks the rest)."""
        return frame.arbitration_id in self.ids and not frame.is_extended_id

    def take(self, frame, tau: float | None) -> None:
        name = self.input.take(frame, 0.0 if tau is None else tau)
        if name is None:
            return
        modulus = COUNTER_MODULUS["P02"]
        counter = int(self.input.signals[name]["Counter"])
        parts = self.pending.setdefault(counter, {})
        parts[name] = self.input.signals[name]
        if len(parts) < len(LANE_SET):
            return
        self.pending = {c: v for c, v in self.pending.items() if 0 < (c - counter) % modulus < modulus // 2}
        if tau is None:
            self.sets_dropped += 1
        else:
            self.complete.append((round(tau / self.cycle), parts))

    def match(self, sets) -> bool:
        """Rebuild the road from the complete lane sets whose feedback sets are in (`sets`: the
        ECU's FeedbackSet list); True when the road changed."""
        changed = False
        by_index = {s.index: s for s in sets}
        waiting = []
        for index, signals in self.complete:
            if index in by_index:
                state = by_index[index].state
                try:
                    road = self.map.update(lane_set(signals), (state[X], state[Y], state[PSI]))
                except LaneSetRejected as rejected:
                    self.sets_rejected[rejected.reason] += 1
                    self.events(index * self.cycle, "warn", f"ecu: lane set rejected ({rejected.reason}: {rejected}); "
                                f"{'no road yet' if self.road is None else 'steering on the road it has'}")
                    continue
                if self.road is None:
                    self.events(index * self.cycle, "info", "ecu: first lane set; the road is rebuilt from the bus")
                self.road = road
                self.instant = index * self.cycle
                self.sets_used += 1
                changed = True
            elif not by_index or index > max(by_index):  # its feedback set may still come
                waiting.append((index, signals))
            else:
                self.sets_dropped += 1
        self.complete = waiting
        return changed

    def ready(self, when: float) -> bool:
        """A road is there and no newer lane set is due by bus time `when`."""
        return self.road is not None and when < self.instant + self.lane_cycle - 1e-9

    def problem(self, tau: float, recovering: bool):
        """Why the lane input is not valid at bus time tau (`FeedbackInput.problem`), or None; also
        stale where its frames come valid but no lane set gave a road for as long as the frames'
        timeout (each rejected, or without its feedback set): the road it has is then too old."""
        problem = self.input.problem(tau, self.timeout, recovering)
        if problem is None and self.road is not None and tau - self.instant > self.timeout:
            return "stale_feedback", f"no lane set that gives a road for {FEEDBACK_TIMEOUT_CYCLES} cycles"
        return problem

    def report(self) -> dict:
        report = self.input.report
        return {"lane_accepted": report.accepted, "lane_lost": report.lost_frames,
                "lane_rejected": {**report.rejected, **self.sets_rejected}, "lane_sets_used": self.sets_used,
                "lane_sets_dropped": self.sets_dropped}
