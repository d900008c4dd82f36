"""Every run recorded to Rerun (`run.rrd`), opening on a layout that pairs signals as the
paper's figures do.

Entities: `world/...` (static road: centre line, ideal line, lane margins, obstacle boxes; per
step: the vehicle's footprint and CoG), `signals/...` on the `sim_time` (duration) and `step`
(sequence) timelines, `events` (text log), `scenario` and `evaluation` (static text). Rows are
buffered and sent as columns (about 20 times cheaper than a call per row), at least every
`FLUSH_ROWS` rows and when the recording closes, which also happens after Ctrl-C and SIGTERM.
A closed recorder leaves nothing behind in a long-lived process (`close`).
"""

import json
import uuid
from pathlib import Path

import numpy as np

from lkfmu.geometry import vehicle_footprint
from lkfmu.scenario import Scenario

APPLICATION_ID = "lkfmu"
FLUSH_ROWS = 512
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


class RerunRecorder:
    """A trace sink writing one recording per run."""

    def __init__(self, path: Path, scenario: Scenario, scenario_text: str):
        import rerun as rr

        self.rr = rr
        self.path = Path(path)
        self.recording_id = str(uuid.uuid4())
        self.scenario = scenario
        self.stream = rr.RecordingStream(APPLICATION_ID, recording_id=self.recording_id)
        self.stream.save(str(self.path))
        _send_blueprint(rr, self.stream)
        self.step_rows: list[dict] = []  # rows not yet sent
        self.sample_rows: list[tuple[int, dict]] = []  # (step index, row)
        self.steps = 0  # step rows sent
        self.closed = False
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
        self.step_rows.append(row)
        if len(self.step_rows) >= FLUSH_ROWS:
            self.flush()

    def add_sample(self, row: dict) -> None:
        self.sample_rows.append((max(self.steps + len(self.step_rows) - 1, 0), row))

    def event(self, time: float, level: str, text: str) -> None:
        self.stream.set_time("sim_time", duration=time)
        self.stream.set_time("step", sequence=max(self.steps + len(self.step_rows) - 1, 0))
        self.stream.log("events", self.rr.TextLog(text, level=TEXT_LEVELS.get(level, "INFO")))

    def _send(self, entity: str, times, steps, columns) -> None:
        rr = self.rr
        self.stream.send_columns(entity, indexes=[rr.TimeColumn("sim_time", duration=times),
                                                  rr.TimeColumn("step", sequence=steps)], columns=columns)

    def flush(self) -> None:
        """Send the buffered rows as columns, built with numpy."""
        rr = self.rr
        if self.step_rows:
            rows, self.step_rows = self.step_rows, []
            times = np.array([row["time"] for row in rows])
            steps = np.arange(self.steps, self.steps + len(rows))
            self.steps += len(rows)
            for column, entity in STEP_SIGNALS.items():
                values = np.array([row[column] for row in rows], dtype=float)
                values[~np.isfinite(values)] = np.nan  # a gap in the plot rather than inf
                self._send(entity, times, steps, rr.Scalars.columns(scalars=values))
            pose = np.array([(row["X"], row["Y"], row["psi"]) for row in rows])
            self._send("world/vehicle/footprint", times, steps,
                       rr.LineStrips2D.columns(strips=self._footprints(pose)).partition([1] * len(rows)))
            self._send("world/vehicle/cog", times, steps, rr.Points2D.columns(positions=pose[:, :2]))
        if self.sample_rows:
            rows, self.sample_rows = self.sample_rows, []
            times = np.array([row["time"] for _, row in rows])
            steps = np.array([step for step, _ in rows])
            cost = self.scenario.controller.cost
            for column, entity in SAMPLE_SIGNALS.items():
                values = np.array([row[column] for _, row in rows], dtype=float)
                self._send(entity, times, steps, rr.Scalars.columns(scalars=values))
            for entity, value in (("signals/speed/vmax", cost.vmax), ("signals/slip/limit_upper", cost.slip_limit),
                                  ("signals/slip/limit_lower", -cost.slip_limit)):
                self._send(entity, times, steps, rr.Scalars.columns(scalars=np.full(len(rows), value)))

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
            self.flush()
            self.stream.disconnect()
            self.stream = None
            # rerun keeps every stream (its batcher and sink threads, about 0.35 MiB) until
            # swept once it has no Python reference left
            self.rr.bindings.flush_and_cleanup_orphaned_recordings()
            self.closed = True
