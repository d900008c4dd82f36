"""Every run recorded to Rerun (`run.rrd`), opening on a layout that pairs signals as the
paper's figures do.

Entities: `world/...` (static road: centre line, ideal line, lane margins, obstacle boxes; per
step: the vehicle's footprint and CoG), `signals/...` on the `sim_time` (duration) and `step`
(sequence) timelines, `events` (text log), `scenario` and `evaluation` (static text). Rows are
buffered in preallocated arrays and sent as columns (about 20 times cheaper than a call per
row) when a batch has gathered and when the recording closes, which also happens after Ctrl-C
and SIGTERM. Batches are large because rerun's file encoder (0.41) keeps an index entry of one
to two KiB per chunk (a batch of one entity) until the file closes, the RRD footer's manifest: a
10-minute run at 1 ms in 512-row batches grew by 30 MiB. A paced loop (a bus node, `run
--realtime`) sends smaller ones, from a thread of its own (`_Sender`), so that the loop does not
wait the 7-15 ms a batch takes to build and encode (the footprints' line strips most of it).
A closed recorder leaves nothing behind in a long-lived process (`close`).
"""

import json
import queue
import threading
import uuid
from pathlib import Path

import numpy as np

from lkfmu.columns import RowBlock
from lkfmu.geometry import vehicle_footprint
from lkfmu.scenario import Scenario

APPLICATION_ID = "lkfmu"
BATCH_ROWS = 16384  # rows a batch: a 10-minute run at 1 ms keeps about 0.7 MiB of index
REALTIME_BATCH_ROWS = 4096  # in a paced loop, sent from a thread: every 4 s at 1 ms
ROAD_COLOUR, IDEAL_COLOUR, LANE_COLOUR = (150, 150, 150), (220, 40, 40), (20, 20, 20)
OBSTACLE_COLOUR, VEHICLE_COLOUR = (250, 160, 0), (30, 110, 230)

STEP_SIGNALS = {  # trace column: entity
    "lateral_deviation": "signals/errors/lateral_deviation",
    "heading_error": "signals/errors/orientation_error",
    "delta": "signals/commands/steering/applied",
    "beta": "signals/commands/braking/applied",
    "alpha_front": "signals/slip/front",
    "alpha_rear": "signals/slip/rear",
    "speed": "signals/speed/speed",
    "tlc": "signals/risk/time_to_lane_crossing",
    "ttc": "signals/risk/time_to_collision",
    "obstacle_clearance": "signals/risk/obstacle_clearance",
    "lane_clearance": "signals/risk/lane_clearance",
}
SAMPLE_SIGNALS = {
    "cost": "signals/cost/total",
    "cost_position": "signals/cost/position",
    "cost_orientation": "signals/cost/orientation",
    "cost_speed": "signals/cost/speed",
    "cost_slip": "signals/cost/slip",
    "delta": "signals/commands/steering/commanded",
    "beta": "signals/commands/braking/commanded",
    "dt": "signals/sample_length/dt",
}
TEXT_LEVELS = {"info": "INFO", "warn": "WARN", "error": "ERROR"}
STEP_COLUMNS = ("time", *STEP_SIGNALS, "X", "Y", "psi")
SAMPLE_COLUMNS = ("time", "step", *SAMPLE_SIGNALS)


def blueprint():
    """The layout stored in every recording."""
    import rerun.blueprint as rrb

    trail = rrb.VisibleTimeRange("sim_time", start=rrb.TimeRangeBoundary.infinite(),
                                 end=rrb.TimeRangeBoundary.cursor_relative())
    plots = [
        ("Cost (eq. 25)", "signals/cost"),
        ("Orientation error and deviation", "signals/errors"),
        ("Steering angle", "signals/commands/steering"),
        ("Braking ratio", "signals/commands/braking"),
        ("Front and rear slip angles", "signals/slip"),
        ("Sample length dt", "signals/sample_length"),
        ("Speed and vmax", "signals/speed"),
        ("Risk", "signals/risk"),
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(name="X-Y path", origin="world", time_ranges=trail,
                                  contents=["+ $origin/**", "- /world/vehicle/footprint"]),
                rrb.Spatial2DView(name="Vehicle", origin="world"),
                rrb.TextLogView(name="Events", origin="events"),
                row_shares=[3, 2, 1],
            ),
            rrb.Grid(*(rrb.TimeSeriesView(name=name, origin=origin) for name, origin in plots),
                     grid_columns=2),
            rrb.Tabs(rrb.TextDocumentView(name="Scenario", origin="scenario"),
                     rrb.TextDocumentView(name="Evaluation", origin="evaluation")),
            column_shares=[3, 4, 1],
        ),
        collapse_panels=True,
    )


def _send_blueprint(rr, stream) -> None:
    """Store the layout in the recording, as `stream.send_blueprint(blueprint())` does, but
    releasing the blueprint's own stream afterwards: rerun's (0.41) in-memory blueprint stream
    and its storage refer to each other, so that stream and its two threads (about 1 MiB) would
    stay for the life of the process. Disconnecting it breaks the cycle."""
    from rerun.recording_stream import RecordingStream

    layout = RecordingStream._from_native(rr.bindings.new_blueprint(
        application_id=APPLICATION_ID, make_default=False, make_thread_default=False, default_enabled=True))
    layout.set_time("blueprint", sequence=0)
    blueprint()._log_to_stream(layout)
    memory = layout.memory_recording()
    rr.bindings.send_blueprint(memory.storage, True, True, recording=stream.to_native())
    layout.disconnect()


def _closed(points: np.ndarray) -> np.ndarray:
    return np.vstack([points, points[:1]])


class _Rows(RowBlock):
    """Rows of named floats (values in the order of the names) gathered until they are sent as
    columns."""

    def __init__(self, names: tuple[str, ...], capacity: int):
        super().__init__(len(names), capacity)
        self.index = {name: k for k, name in enumerate(names)}

    def take(self) -> dict[str, np.ndarray]:
        """The stored rows as columns, leaving the block empty."""
        rows = self.filled
        columns = {name: rows[k].copy() for name, k in self.index.items()}
        self.count = 0
        return columns


class _Sender:
    """Runs the recorder's sends in a thread of its own, in order (rerun's encoder releases the
    GIL); `close` waits for the last one and re-raises a send that failed."""

    def __init__(self):
        self._queue = queue.Queue(maxsize=2)  # a loop that outruns the thread waits for it: nothing is dropped
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="lkfmu-recording", daemon=True)
        self._thread.start()

    def put(self, send, *args) -> None:
        self._queue.put((send, args))

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            send, args = item
            if self._error is None:
                try:
                    send(*args)
                except BaseException as error:  # handed to the caller by close()
                    self._error = error

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join()
        if self._error is not None:
            raise self._error


class RerunRecorder:
    """A trace sink writing one recording per run; `paced`: batches are sent from a thread."""

    def __init__(self, path: Path, scenario: Scenario, scenario_text: str, batch_rows: int = BATCH_ROWS,
                 paced: bool = False):
        import rerun as rr

        self.rr = rr
        self.path = Path(path)
        self.recording_id = str(uuid.uuid4())
        self.scenario = scenario
        self.stream = rr.RecordingStream(APPLICATION_ID, recording_id=self.recording_id)
        self.stream.save(str(self.path))
        _send_blueprint(rr, self.stream)
        self.step_rows = _Rows(STEP_COLUMNS, batch_rows)  # rows not yet sent
        self.sample_rows = _Rows(SAMPLE_COLUMNS, batch_rows)  # with the index of the step they came at
        self.steps = 0  # step rows sent
        self.closed = False
        self._sender = _Sender() if paced else None
        self._static_world(scenario)
        self.stream.log("scenario", rr.TextDocument(f"```toml\n{scenario_text}\n```", media_type="text/markdown"),
                        static=True)

    def _static_world(self, scenario: Scenario) -> None:
        rr, road = self.rr, scenario.road
        _, centre = road.centre.sample(0.25)
        _, ideal = road.ideal_line.sample(0.25)
        left, right = road.lane_edges(0.25)
        log = self.stream.log
        log("world/vehicle/footprint", rr.LineStrips2D.from_fields(colors=VEHICLE_COLOUR), static=True)
        log("world/vehicle/cog", rr.Points2D.from_fields(colors=VEHICLE_COLOUR, radii=0.05), static=True)
        log("world/road/centre", rr.LineStrips2D([centre], colors=ROAD_COLOUR), static=True)
        log("world/road/ideal_line", rr.LineStrips2D([ideal], colors=IDEAL_COLOUR), static=True)
        log("world/road/lane_margins", rr.LineStrips2D([left, right], colors=LANE_COLOUR), static=True)
        if road.obstacles:
            log("world/obstacles", rr.LineStrips2D([_closed(o.box.corners()) for o in road.obstacles],
                                                   colors=OBSTACLE_COLOUR,
                                                   labels=[o.name for o in road.obstacles]), static=True)

    def add_step(self, row: dict) -> None:
        if self.step_rows.append([row[name] for name in STEP_COLUMNS]):
            self._send_steps()

    def add_sample(self, row: dict) -> None:
        if self.sample_rows.append([row["time"], self._current_step(), *(row[name] for name in SAMPLE_SIGNALS)]):
            self._send_samples()

    def _current_step(self) -> int:
        return max(self.steps + self.step_rows.count - 1, 0)

    def event(self, time: float, level: str, text: str) -> None:
        self.stream.set_time("sim_time", duration=time)
        self.stream.set_time("step", sequence=self._current_step())
        self.stream.log("events", self.rr.TextLog(text, level=TEXT_LEVELS.get(level, "INFO")))

    def _send(self, entity: str, times, steps, columns) -> None:
        rr = self.rr
        self.stream.send_columns(entity, indexes=[rr.TimeColumn("sim_time", duration=times),
                                                  rr.TimeColumn("step", sequence=steps)], columns=columns)

    def flush(self) -> None:
        """Send every buffered row."""
        if self.step_rows.count:
            self._send_steps()
        if self.sample_rows.count:
            self._send_samples()

    def _dispatch(self, send, *args) -> None:
        if self._sender is None:
            send(*args)
        else:
            self._sender.put(send, *args)

    def _send_steps(self) -> None:
        rows = self.step_rows.take()
        count = len(rows["time"])
        self._dispatch(self._send_step_columns, rows, np.arange(self.steps, self.steps + count))
        self.steps += count

    def _send_step_columns(self, rows: dict, steps: np.ndarray) -> None:
        rr, times, count = self.rr, rows["time"], len(steps)
        for column, entity in STEP_SIGNALS.items():
            values = rows[column]
            values[~np.isfinite(values)] = np.nan  # a gap in the plot rather than inf
            self._send(entity, times, steps, rr.Scalars.columns(scalars=values))
        pose = np.column_stack([rows["X"], rows["Y"], rows["psi"]])
        self._send("world/vehicle/footprint", times, steps,
                   rr.LineStrips2D.columns(strips=self._footprints(pose)).partition([1] * count))
        self._send("world/vehicle/cog", times, steps, rr.Points2D.columns(positions=pose[:, :2]))

    def _send_samples(self) -> None:
        self._dispatch(self._send_sample_columns, self.sample_rows.take())

    def _send_sample_columns(self, rows: dict) -> None:
        rr, times, steps = self.rr, rows["time"], rows["step"].astype(np.int64)
        for column, entity in SAMPLE_SIGNALS.items():
            self._send(entity, times, steps, rr.Scalars.columns(scalars=rows[column]))
        cost = self.scenario.controller.cost
        for entity, value in (("signals/speed/vmax", cost.vmax), ("signals/slip/limit_upper", cost.slip_limit),
                              ("signals/slip/limit_lower", -cost.slip_limit)):
            self._send(entity, times, steps, rr.Scalars.columns(scalars=np.full(len(times), value)))

    def _footprints(self, pose: np.ndarray) -> np.ndarray:
        """Closed footprint outlines (N, 5, 2) for poses (N, 3), as geometry.vehicle_footprint."""
        box = vehicle_footprint(0.0, 0.0, 0.0, self.scenario.vehicle)
        local = _closed(box.corners())  # at the origin, heading 0
        cos, sin = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]
        x = pose[:, :1] + cos * local[:, 0] - sin * local[:, 1]
        y = pose[:, 1:2] + sin * local[:, 0] + cos * local[:, 1]
        return np.stack([x, y], axis=-1)

    def finish(self, evaluation: dict) -> None:
        """Store the evaluation and close the file."""
        self.flush()
        text = json.dumps(evaluation, indent=2, allow_nan=False)
        self.stream.log("evaluation", self.rr.TextDocument(f"```json\n{text}\n```", media_type="text/markdown"),
                        static=True)
        self.close()

    def close(self) -> None:
        """Send what is buffered and close the file; the SDK's stream is released entirely."""
        if not self.closed:
            self.closed = True
            self.flush()
            try:
                if self._sender is not None:
                    self._sender.close()
            finally:
                self.stream.disconnect()
                self.stream = None
                # rerun keeps every stream (its batcher and sink threads, about 0.35 MiB) until
                # swept once it has no Python reference left
                self.rr.bindings.flush_and_cleanup_orphaned_recordings()
