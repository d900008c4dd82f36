"""Every run recorded to Rerun (`run.rrd`), opening on a layout a reviewer reads without touching
anything (docs/recordings.md shows it).

Entities: `world` (static: a flip, so that Y points up as in the paper's figures, and a lateral
stretch for long thin paths; under it the road's centre line, ideal line and lane margins, the
obstacle boxes with their labels beside them, ISO 3888's gates and cones; per step the vehicle's
footprint and CoG, every FOOTPRINT_PERIOD a footprint kept in the path, and `world/follow`, the
frame of the view that follows the car), `signals/<plot>/<series>` on the `sim_time` (duration)
and `step` (sequence) timelines, each series named with its unit, bounds drawn as series of
their own, `events/<source>` (text log), `scenario` and `evaluation` (markdown). Rows are
buffered in preallocated arrays and sent as columns (about 20 times cheaper than a call per
row) when a batch has gathered and when the recording closes, which also happens after Ctrl-C
and SIGTERM; a batch's chunks go out in one `send_chunks` call. The static rows (the world, the
styles, the texts) are chunks of their own too, sent together, not logged through rerun's
batcher, which costs a static row (0.41, at the file's close) several times what its chunk
costs; the world's and the styles' are built once a process for each road and set of series
and bounds (`_world_chunks`, `_style_chunks`). Batches are large because rerun's file encoder (0.41) keeps an index entry of one to two
KiB per chunk (a batch of one entity) until the file closes, the RRD footer's manifest: a
10-minute run at 1 ms in 512-row batches grew by 30 MiB. A paced loop (a bus node, `run
--realtime`) sends smaller ones, from a thread of its own (`_Sender`), so that the loop does not
wait the 7-15 ms a batch takes to build and encode (the footprints' line strips most of it).
The layout is stored when the recording closes (also after Ctrl-C and SIGTERM; a killed process
leaves the viewer's default), framed on the region travelled, with y ranges that hold the bounds
and the data: rerun 0.41's reader does not tell which of two stored layouts came last. Its rows
are built once a process (`_layout`) and each run's values put in.
A closed recorder leaves nothing behind in a long-lived process (`close`). rerun is imported and
the file opened when the step rows go past the initial state (or at the close; a paced loop's at
once), not before the run's first step: the events until then wait in a list. Opened then and
not at the first batch, a run killed (SIGKILL) after its first steps leaves the scenario, the
world and its events in run.rrd, as it did when the file opened before the run.
"""

import functools
import importlib.util
import json
import math
import queue
import re
import threading
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from lkfmu.columns import RowBlock
from lkfmu.errors import LkfmuError
from lkfmu.geometry import vehicle_footprint
from lkfmu.scenario import Scenario
from lkfmu.trace import STEP_COLUMNS as TRACE_COLUMNS

APPLICATION_ID = "lkfmu"
BATCH_ROWS = 16384  # rows a batch: a 10-minute run at 1 ms keeps about 0.7 MiB of index
REALTIME_BATCH_ROWS = 4096  # in a paced loop, sent from a thread: every 4 s at 1 ms
FOOTPRINT_PERIOD = 0.25  # s between the footprints the path keeps
RISK_TIME_CLIP = 10.0  # s: longer (and infinite) times to lane crossing or collision plot as this
FOLLOW_SPAN = (24.0, 9.0)  # m: what the view that follows the car shows around it (X, Y)
MAX_STRETCH = 6  # the path view stretches Y by up to this to show a long, thin path
SCREENSHOT_TRIES = 8  # of the viewer's 15 s each
LEGEND_BAND = 0.1  # of a plot's height, per legend entry: the band at the top kept free of data

# colours on the viewer's dark background
MARGIN_COLOUR, CENTRE_COLOUR, IDEAL_COLOUR = (235, 235, 235), (130, 130, 130), (255, 90, 90)
VEHICLE_COLOUR, HISTORY_COLOUR, TRAIL_COLOUR = (80, 180, 255), (110, 140, 255, 120), (0, 235, 200)
OBSTACLE_COLOUR, GATE_COLOUR = (255, 170, 0), (255, 120, 40)
BOUND_COLOUR, PENALTY_COLOUR = (255, 90, 90), (255, 190, 60)
COMMANDED_COLOUR, APPLIED_COLOUR = (255, 215, 0), (80, 180, 255)
SECOND_COLOUR = (200, 120, 255)  # a plot's second series
COST_COLOURS = {"C": (240, 240, 240), "position": (80, 180, 255), "orientation": (255, 150, 50),
                "speed": (90, 210, 90), "slip": (230, 90, 200)}


@dataclass(frozen=True)
class Series:
    """A plotted series: its name with the unit, colour and whether it is held between samples."""

    name: str
    colour: tuple
    held: bool = False


STEP_SIGNALS = {  # trace column: entity
    "lateral_deviation": "signals/deviation/lateral_deviation",
    "heading_error": "signals/orientation/orientation_error",
    "delta": "signals/steering/applied",
    "beta": "signals/braking/applied",
    "alpha_front": "signals/slip/front",
    "alpha_rear": "signals/slip/rear",
    "speed": "signals/speed/speed",
    "tlc": "signals/risk_time/time_to_lane_crossing",
    "ttc": "signals/risk_time/time_to_collision",
    "obstacle_clearance": "signals/risk_distance/obstacle_clearance",
    "lane_clearance": "signals/risk_distance/lane_clearance",
}
SAMPLE_SIGNALS = {
    "cost": "signals/cost/C",  # first in the legend, which lists the series by name
    "cost_position": "signals/cost/position",
    "cost_orientation": "signals/cost/orientation",
    "cost_speed": "signals/cost/speed",
    "cost_slip": "signals/cost/slip",
    "delta": "signals/steering/commanded",
    "beta": "signals/braking/commanded",
    "dt": "signals/sample_length/dt",
}
RISK_TIMES = ("tlc", "ttc")
OBSTACLE_SIGNALS = ("ttc", "obstacle_clearance")  # recorded on roads with obstacles only
SERIES = {
    "signals/deviation/lateral_deviation": Series("deviation from the ideal line [m]", APPLIED_COLOUR),
    "signals/orientation/orientation_error": Series("orientation error [rad]", APPLIED_COLOUR),
    "signals/steering/applied": Series("applied δ [rad]", APPLIED_COLOUR),
    "signals/steering/commanded": Series("commanded δ [rad] (held)", COMMANDED_COLOUR, True),
    "signals/braking/applied": Series("applied β [-]", APPLIED_COLOUR),
    "signals/braking/commanded": Series("commanded β [-] (held)", COMMANDED_COLOUR, True),
    "signals/slip/front": Series("front α_f [rad]", APPLIED_COLOUR),
    "signals/slip/rear": Series("rear α_r [rad]", SECOND_COLOUR),
    "signals/speed/speed": Series("speed [m/s]", APPLIED_COLOUR),
    "signals/risk_time/time_to_lane_crossing": Series(f"time to lane crossing [s] (≤ {RISK_TIME_CLIP:g})",
                                                      APPLIED_COLOUR),
    "signals/risk_time/time_to_collision": Series(f"time to collision [s] (≤ {RISK_TIME_CLIP:g})", SECOND_COLOUR),
    "signals/risk_distance/obstacle_clearance": Series("obstacle clearance [m]", OBSTACLE_COLOUR),
    "signals/risk_distance/lane_clearance": Series("lane clearance [m]", APPLIED_COLOUR),
    "signals/sample_length/dt": Series("dt [s] (held)", APPLIED_COLOUR, True),
    **{f"signals/cost/{part}": Series(f"{part} [-] (held)", colour, True)
       for part, colour in COST_COLOURS.items()},
}
PLOTS = (  # title, origin
    ("Cost C (eq. 25) [-]", "signals/cost"),
    ("Deviation from the ideal line [m]", "signals/deviation"),
    ("Steering angle δ [rad]", "signals/steering"),
    ("Orientation error [rad]", "signals/orientation"),
    ("Braking ratio β [-]", "signals/braking"),
    ("Slip angles α [rad]", "signals/slip"),
    ("Speed [m/s]", "signals/speed"),
    ("Sample length dt [s]", "signals/sample_length"),
    (f"Risk: times [s], clipped at {RISK_TIME_CLIP:g} s", "signals/risk_time"),
    ("Risk: clearances [m]", "signals/risk_distance"),
)
DECAYING = ("signals/cost",)  # the cost falls as the controller settles: its legend goes top right
TITLED = ("signals/deviation", "signals/orientation")  # one series, named by the plot's title: no legend
TEXT_LEVELS = {"info": "INFO", "warn": "WARN", "error": "ERROR"}
STEP_COLUMNS = ("time", *STEP_SIGNALS, "X", "Y", "psi")
_FROM_TRACE = [TRACE_COLUMNS.index(name) for name in STEP_COLUMNS]  # where the trace's rows hold them
SAMPLE_COLUMNS = ("time", "step", *SAMPLE_SIGNALS)
SIDES = (("lower", -1), ("upper", 1))
UNAVAILABLE = "the recording (run.rrd) needs rerun-sdk ({}): pip install rerun-sdk, or run with --no-recording"


@dataclass(frozen=True)
class Bound:
    """A bound the verdict judges, drawn as a constant series from `start` [s] on."""

    entity: str
    name: str
    value: float
    colour: tuple = BOUND_COLOUR
    start: float = 0.0
    frames: bool = True  # the plot's y range holds it (else the title says it is off scale)


def judged_bounds(scenario: Scenario) -> list[Bound]:
    """The bounds of the plotted quantities: those the verdict and the paper's table judge, the
    slip penalty limit and vmax of the cost."""
    config, settings = scenario.controller, scenario.data["evaluation"]
    slip, penalty = scenario.slip_limit, config.cost.slip_limit
    bounds = [Bound(f"signals/steering/bound_{side}", "bounds [rad]", value)
              for side, value in zip(("lower", "upper"), config.delta_bounds)]
    bounds += [Bound(f"signals/braking/bound_{side}", "bounds [-]", value)
               for side, value in zip(("lower", "upper"), config.beta_bounds)]
    bounds += [Bound(f"signals/slip/limit_{side}", "limit ±ξ (Tables 5-6) [rad]", sign * slip, frames=False)
               for side, sign in SIDES]
    bounds += [Bound(f"signals/slip/penalty_{side}", "penalty limit ξ_t [rad]", sign * penalty, PENALTY_COLOUR)
               for side, sign in SIDES]
    bounds += [Bound("signals/speed/vmax", "vmax [m/s]", config.cost.vmax, PENALTY_COLOUR),
               Bound("signals/sample_length/dt_max", "dt_max [s]", config.dt_max, PENALTY_COLOUR)]
    criterion = settings["criterion"]
    if criterion != "iso3888":  # iso3888 judges the gates, drawn on the road
        tolerance = 0.3 if criterion == "ncap_lss" else settings["lane_tolerance"]
        bounds.append(Bound("signals/risk_distance/lane_limit", "lane limit [m]", -tolerance))
    if scenario.road.obstacles:
        bounds.append(Bound("signals/risk_distance/contact", "contact [m]", 0.0, OBSTACLE_COLOUR))
    if "max_deviation" in settings:
        bounds += [Bound(f"signals/deviation/max_{side}", "max deviation [m]", sign * settings["max_deviation"])
                   for side, sign in SIDES]
    if "settling_time" in settings:
        settled, start = settings["settled_deviation"], settings["settling_time"]
        bounds += [Bound(f"signals/deviation/settled_{side}", f"settled after {start:g} s [m]", sign * settled,
                         PENALTY_COLOUR, start) for side, sign in SIDES]
    return bounds


@dataclass
class Extents:
    """What the layout frames: the travelled region and the plotted ranges (min, max)."""

    ranges: dict = field(default_factory=dict)

    def add(self, name: str, values: np.ndarray) -> None:
        values = values[np.isfinite(values)]
        if len(values):
            low, high = self.ranges.get(name, (math.inf, -math.inf))
            self.ranges[name] = (min(low, float(values.min())), max(high, float(values.max())))


def _padded(low: float, high: float, fraction: float = 0.1, least: float = 1e-3) -> tuple[float, float]:
    pad = max((high - low) * fraction, least)
    return low - pad, high + pad


def _path_frame(scenario: Scenario, extents: Extents) -> tuple[tuple, tuple, int]:
    """X and Y range of the path view and the stretch of Y: the region travelled (or, before the
    first step, the road ahead at the initial speed) with the lane around it."""
    x0, y0, _, vx = scenario.initial_state[:4]
    x = extents.ranges.get("X", (x0, x0 + max(vx, 1.0) * scenario.t_end))
    y = extents.ranges.get("Y", (y0, y0))
    half = scenario.road.lane_width / 2
    gates = _gates(scenario)
    low_y = min([y[0] - half] + [g.y - g.width for g in gates if g.x_end >= x[0] and g.x_start <= x[1]])
    high_y = max([y[1] + half] + [g.y + g.width for g in gates if g.x_end >= x[0] and g.x_start <= x[1]])
    x_range, y_range = _padded(*x, 0.05, 2.0), _padded(low_y, high_y, 0.1, 0.5)
    stretch = int(min(MAX_STRETCH, max(1, (x_range[1] - x_range[0]) / (4 * (y_range[1] - y_range[0])))))
    return x_range, y_range, stretch


def _gates(scenario: Scenario) -> list:
    from lkfmu.evaluation import scenario_gates

    return scenario_gates(scenario)


def step_signals(scenario: Scenario) -> dict:
    """The step signals recorded for a scenario (trace column: entity)."""
    return {column: entity for column, entity in STEP_SIGNALS.items()
            if scenario.road.obstacles or column not in OBSTACLE_SIGNALS}


def recorded_series(scenario: Scenario) -> dict:
    """The series recorded for a scenario (entity: Series), bounds apart."""
    recorded = {*step_signals(scenario).values(), *SAMPLE_SIGNALS.values()}
    return {entity: series for entity, series in SERIES.items() if entity in recorded}


def _legend(origin: str, scenario: Scenario, bounds: list[Bound]) -> int:
    """How many entries the legend of a plot has (one per series name)."""
    names = {series.name for entity, series in recorded_series(scenario).items() if entity.startswith(origin + "/")}
    limits = {b.name for b in bounds if b.entity.startswith(origin + "/")}
    return 0 if origin in TITLED and not limits else len(names | limits)


def _plot_range(origin: str, extents: Extents, bounds: list[Bound], entries: int) -> tuple | None:
    """The y range of a plot: its series' extents and bounds with some room, and at the top a band
    for the legend (none without data yet)."""
    spans = [span for entity, span in extents.ranges.items() if entity.startswith(origin + "/")]
    spans += [(b.value, b.value) for b in bounds if b.entity.startswith(origin + "/") and b.frames]
    if origin == "signals/risk_time":
        spans.append((0.0, RISK_TIME_CLIP))
    if not spans:
        return None
    low, high = min(s[0] for s in spans), max(s[1] for s in spans)
    low, high = _padded(low, high, 0.06, 1e-3 * max(1.0, abs(high), abs(low)))
    band = min(0.25 if origin in DECAYING else 0.5, LEGEND_BAND * entries)
    return low, low + (high - low) / (1.0 - band)


class _LayoutRows:
    """What rrb's `_log_to_stream` logs, kept instead of sent: each entity's row, its components
    (descriptor: arrow array) by (blueprint path, static), in the order logged."""

    def __init__(self):
        self.rows: dict[tuple[str, bool], dict] = {}

    def log(self, path: str, entity, static: bool = False) -> None:
        self.rows[path, static] = {batch.component_descriptor(): batch.as_arrow_array()
                                   for batch in entity.as_component_batches()}


@dataclass(frozen=True)
class _Layout:
    """The stored layout's rows as rrb builds them, and where the run's values go: the plots'
    views by origin and the X-Y path's view (blueprint paths)."""

    rows: dict
    plots: dict
    path_view: str


@functools.cache
def _layout() -> _Layout:
    """The layout built once a process (its containers' and views' ids with it, as random as
    rrb's), with placeholders where `layout_rows` puts a run's values: the plots' titles, legends
    and y ranges, the path view's name and bounds. Built and logged through rrb at every close,
    it took a run about 9 ms of CPU (table3, one core); the run's values put in, 0.5 ms."""
    import rerun.blueprint as rrb

    trail = [rrb.VisibleTimeRange(timeline, start=rrb.TimeRangeBoundary.infinite(),
                                  end=rrb.TimeRangeBoundary.cursor_relative()) for timeline in ("sim_time", "step")]
    whole_run = rrb.TimeAxis(link="LinkToGlobal", view_range=rrb.TimeRange(
        start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite()))
    plots = {origin: rrb.TimeSeriesView(
        name=title, origin=origin, axis_x=whole_run, axis_y=rrb.ScalarAxis(range=(0.0, 1.0), zoom_lock=False),
        plot_legend=rrb.PlotLegend(corner="RightTop" if origin in DECAYING else "LeftTop", visible=True))
        for title, origin in PLOTS}
    path_view = rrb.Spatial2DView(name="X-Y path", origin="/", time_ranges=trail,
                                  contents=["+ /world/**", "- /world/vehicle/footprint"],
                                  visual_bounds=rrb.VisualBounds2D(x_range=(0.0, 1.0), y_range=(0.0, 1.0)))
    half_x, half_y = FOLLOW_SPAN[0] / 2, FOLLOW_SPAN[1] / 2
    columns = rrb.TextLogColumns(
        timeline_columns=[rrb.encodings.TimelineColumn("sim_time"), rrb.encodings.TimelineColumn("step", visible=False)],
        text_log_columns=["LogLevel", "EntityPath", "Body"])
    layout = rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                path_view,
                rrb.Spatial2DView(name="Following the car", origin="world/follow", contents=["+ /world/**"],
                                  visual_bounds=rrb.VisualBounds2D(x_range=(-half_x, half_x), y_range=(-half_y, half_y))),
                row_shares=[5, 3],
            ),
            rrb.Vertical(rrb.Grid(*plots.values(), grid_columns=2),
                         rrb.TextLogView(name="Events", origin="events", columns=columns), row_shares=[6, 1]),
            rrb.Vertical(rrb.TextDocumentView(name="Evaluation", origin="evaluation"),
                         rrb.TextDocumentView(name="Scenario", origin="scenario"), row_shares=[3, 2]),
            column_shares=[3.6, 6.4, 3],
        ),
        rrb.TimePanel(timeline="sim_time", play_state="following", state="collapsed"),
        collapse_panels=True,
    )
    rows = _LayoutRows()
    layout._log_to_stream(rows)
    return _Layout(rows.rows, {origin: view.blueprint_path() for origin, view in plots.items()},
                   path_view.blueprint_path())


def layout_rows(scenario: Scenario, extents: Extents | None = None) -> dict:
    """The rows of the layout stored in every recording ((blueprint path, static): components):
    framed on `extents` (the run so far) or, without them, on the road ahead and the bounds."""
    import pyarrow as pa

    layout, extents, bounds = _layout(), extents or Extents(), judged_bounds(scenario)
    rows = dict(layout.rows)

    def put(path: str, component: str, value) -> None:  # the value as the placeholder's arrow type
        rows[path, False] = {descriptor: pa.array([value], array.type) if descriptor.component == component else array
                             for descriptor, array in rows[path, False].items()}

    for title, origin in PLOTS:
        path, entries = layout.plots[origin], _legend(origin, scenario, bounds)
        y = _plot_range(origin, extents, bounds, entries)
        off_scale = {abs(b.value) for b in bounds if b.entity.startswith(origin + "/") and y
                     and not y[0] <= b.value <= y[1]}
        put(path, "ViewBlueprint:display_name",
            title + "".join(f", limit ±{value:.3g} off scale" for value in sorted(off_scale)))
        put(f"{path}/PlotLegend", "PlotLegend:visible", bool(entries))
        if y:
            put(f"{path}/ScalarAxis", "ScalarAxis:range", y)
        else:  # no data yet: the viewer's own range
            del rows[f"{path}/ScalarAxis", False]
    # the world is drawn under `world`, which flips Y (the viewer's 2D Y points down) and
    # stretches it: the path view's bounds are in that frame
    x_range, y_range, stretch = _path_frame(scenario, extents)
    put(layout.path_view, "ViewBlueprint:display_name", "X-Y path" + (f" (Y stretched ×{stretch})" if stretch > 1 else ""))
    put(f"{layout.path_view}/VisualBounds2D", "VisualBounds2D:range",
        {"x_range": x_range, "y_range": (-y_range[1] * stretch, -y_range[0] * stretch)})
    return rows


@functools.lru_cache(maxsize=16)
def _style_chunks(series: tuple, bounds: tuple) -> tuple:
    """Each series' style and each bound's ((entity, Series) and Bound pairs): static chunks built
    once a process for each set, which runs of a scenario and most of a sweep's share (about 3 ms
    of a run's CPU built each time); two batches of SeriesLines, a row of them to each entity."""
    import rerun as rr

    def rows(entities: list[str], columns) -> list:  # row k of the columns to entities[k]
        arrays = [(column.component_descriptor(), column.as_arrow_array()) for column in columns]
        return [rr.chunk.Chunk.from_columns(entity, [], [_Column(descriptor, array[k:k + 1])
                                                         for descriptor, array in arrays])
                for k, entity in enumerate(entities)]

    styles = [style for _, style in series]
    return (*rows([entity for entity, _ in series], rr.SeriesLines.columns(
                names=[style.name for style in styles], colors=[style.colour for style in styles],
                widths=[1.25 if style.held else 2.0 for style in styles],
                interpolation_mode=["StepAfter" if style.held else "Linear" for style in styles])),
            *rows([bound.entity for bound in bounds], rr.SeriesLines.columns(
                names=[bound.name for bound in bounds], colors=[bound.colour for bound in bounds],
                widths=[1.0] * len(bounds))))


def _static(rr, entity: str, archetype):
    """The chunk of `log(entity, archetype, static=True)`'s row: sent with others at once, without
    the batcher, which costs a static row several times what its chunk costs."""
    return rr.chunk.Chunk.from_columns(entity, [], [
        rr.ComponentColumn(batch.component_descriptor(), batch, lengths=[len(batch.as_arrow_array())])
        for batch in archetype.as_component_batches()])


class _Drawn(NamedTuple):
    """What the world draws of a scenario: the road's lines (centre, ideal line, lane edges),
    the obstacles' names and closed outlines, the gates; equal to another with the same values."""

    lines: tuple
    names: tuple
    boxes: tuple
    gates: tuple

    def _key(self) -> tuple:
        arrays = (*self.lines, *self.boxes)
        return self.names, self.gates, tuple(a.shape for a in arrays), b"".join(a.tobytes() for a in arrays)

    def __hash__(self):
        return hash(self._key())

    def __eq__(self, other):
        return self._key() == other._key()


@functools.lru_cache(maxsize=16)
def _world_chunks(drawn: _Drawn) -> tuple:
    """The world's static chunks but its transform: the vehicle's styles, the road, the obstacles
    with their labels, the gates with their cones; built once a process for each world drawn
    (runs of a scenario and a sweep's on one road share them), which took a run 4-6 ms of CPU."""
    import rerun as rr

    static, points = functools.partial(_static, rr), rr.Radius.ui_points
    centre, ideal, left, right = drawn.lines
    chunks = [
        static("world/vehicle/footprint", rr.LineStrips2D.from_fields(colors=VEHICLE_COLOUR, radii=points(1.5),
                                                                     draw_order=40)),
        static("world/vehicle/footprints", rr.LineStrips2D.from_fields(colors=HISTORY_COLOUR, radii=points(0.75),
                                                                      draw_order=35)),
        static("world/vehicle/cog", rr.Points2D.from_fields(colors=TRAIL_COLOUR, radii=points(1.5), draw_order=50)),
        static("world/road/centre", rr.LineStrips2D([centre], colors=CENTRE_COLOUR, radii=points(0.75), draw_order=10)),
        static("world/road/lane_margins", rr.LineStrips2D([left, right], colors=MARGIN_COLOUR, radii=points(1.25),
                                                          draw_order=20)),
        static("world/road/ideal_line", rr.LineStrips2D([ideal], colors=IDEAL_COLOUR, radii=points(1.0), draw_order=30)),
    ]
    if drawn.boxes:
        chunks.append(static("world/obstacles", rr.LineStrips2D(list(drawn.boxes), colors=OBSTACLE_COLOUR,
                                                                radii=points(1.5), draw_order=25)))
        # labels beside the boxes, not over the path: 1 m beyond the box's side away from the centre line
        anchors = []
        for box in drawn.boxes:
            x, y = box[:-1].mean(axis=0)
            outward = y >= centre[np.argmin(np.abs(centre[:, 0] - x)), 1]
            anchors.append([x, box[:, 1].max() + 1.0 if outward else box[:, 1].min() - 1.0])
        chunks.append(static("world/obstacles/labels", rr.Points2D(
            anchors, radii=points(0.1), colors=OBSTACLE_COLOUR, labels=list(drawn.names), show_labels=True)))
    gates = drawn.gates
    if gates:
        lines = [[[g.x_start, g.y + side * g.width / 2], [g.x_end, g.y + side * g.width / 2]]
                 for g in gates for side in (-1, 1)]
        cones = [point for line in lines for point in _cones(*line)]
        chunks += [
            static("world/gates/cone_lines", rr.LineStrips2D(lines, colors=GATE_COLOUR, radii=points(1.0),
                                                             draw_order=26)),
            static("world/gates/cones", rr.Points2D(cones, colors=GATE_COLOUR, radii=points(3.0), draw_order=27)),
            static("world/gates/labels", rr.Points2D([[g.x_start, g.y + g.width / 2 + 1.0] for g in gates],
                                                     radii=points(0.1), colors=GATE_COLOUR, show_labels=True,
                                                     labels=[f"gate {k + 1}" for k in range(len(gates))])),
        ]
    return tuple(chunks)


def _send_layout(rr, stream, rows: dict) -> None:
    """Store the layout's rows in the recording, as `stream.send_blueprint(layout)` does, but
    releasing the blueprint's own stream afterwards: rerun's (0.41) in-memory blueprint stream
    and its storage refer to each other, so that stream and its two threads (about 1 MiB) would
    stay for the life of the process. Disconnecting it breaks the cycle."""
    from rerun.recording_stream import RecordingStream

    stream_of_layout = RecordingStream._from_native(rr.bindings.new_blueprint(
        application_id=APPLICATION_ID, make_default=False, make_thread_default=False, default_enabled=True))
    stream_of_layout.set_time("blueprint", sequence=0)
    native = stream_of_layout.to_native()
    for (path, static), components in rows.items():
        rr.bindings.log_arrow_msg(path, components=components, static_=static, recording=native)
    memory = stream_of_layout.memory_recording()
    rr.bindings.send_blueprint(memory.storage, True, True, recording=stream.to_native())
    stream_of_layout.disconnect()


def _closed(points: np.ndarray) -> np.ndarray:
    return np.vstack([points, points[:1]])


def event_source(text: str) -> str:
    """The part of the run an event comes from: the word(s) before its first colon (`ecu`, `lane
    departure`, `constraint`), else `run`."""
    match = re.match(r"([a-z][a-z ]{0,24}):", text)
    return match.group(1).replace(" ", "_") if match else "run"


def _cell(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list):
        return "[" + ", ".join(_cell(v) for v in value) + "]"
    return "-" if value is None else str(value)


def evaluation_markdown(evaluation: dict) -> str:
    """The evaluation as a panel: the verdict and its checks, the paper's table, the figures,
    then the whole evaluation.json."""
    def mark(success):
        return "pass" if success else "**FAIL**"

    verdict = evaluation.get("verdict")
    lines = [f"# Verdict: {'Success' if evaluation.get('success') else 'Failure'}",
             f"**{evaluation.get('scenario')}** ({evaluation.get('kind')}): {evaluation.get('status')}, "
             f"{evaluation.get('message')}", ""]
    if verdict:
        lines += [f"## Checks (criterion {verdict['criterion']})", "", "| check | value | limit | |",
                  "|---|---|---|---|"]
        lines += [f"| {c['check']} | {_cell(c['value'])} | {_cell(c['limit'])} | {mark(c['success'])} |"
                  for c in verdict["checks"]]
    lines += ["", f"## The paper's table: {'Success' if evaluation.get('paper_table_success') else 'Failure'}", "",
              "| test | range | |", "|---|---|---|"]
    lines += [f"| {row['test']} | {_cell(row['value'])} | {mark(row['success'])} |"
              for row in evaluation.get("paper_table", [])]
    metrics = evaluation.get("metrics")
    if metrics:
        timing = metrics["controller_time_ms"] or {}
        lines += ["", "## Figures", "",
                  f"- lateral deviation: RMS {_cell(metrics['rms_lateral_deviation'])} m, "
                  f"max {_cell(metrics['max_lateral_deviation'])} m, final {_cell(metrics['final_lateral_deviation'])} m",
                  f"- lane: max footprint exceedance {_cell(metrics['max_lane_exceedance'])} m",
                  f"- obstacle clearance: {_cell(metrics['min_obstacle_clearance'])} m",
                  f"- final speed {_cell(metrics['final_speed'])} m/s (vmax {_cell(metrics['vmax'])} m/s)",
                  f"- {metrics['samples']} samples, controller time median {_cell(timing.get('median'))} ms, "
                  f"p99 {_cell(timing.get('p99'))} ms",
                  f"- {_cell(metrics['simulated_time'])} s simulated in {_cell(metrics['wall_time'])} s"]
    text = json.dumps(evaluation, indent=2, allow_nan=False)
    return "\n".join(lines + ["", "## evaluation.json", "", f"```json\n{text}\n```"])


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


class _Column(NamedTuple):
    """A component column as `send_columns` takes it: its descriptor and its arrow array."""

    descriptor: object
    array: object

    def component_descriptor(self):
        return self.descriptor

    def as_arrow_array(self):
        return self.array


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
        self.path = Path(path)
        self.recording_id = str(uuid.uuid4())
        self.scenario = scenario
        self.scenario_text = scenario_text
        self.rr = self.stream = None  # rerun and the file: at the first batch (see `_open`)
        self._early_events = []  # (time, step, level, text) logged before the file is open
        self.step_rows = _Rows(STEP_COLUMNS, batch_rows)  # rows not yet sent
        self.sample_rows = _Rows(SAMPLE_COLUMNS, batch_rows)  # with the index of the step they came at
        self.steps = 0  # step rows sent
        self.extents = Extents()  # of the rows sent, for the layout stored at the end
        self.bounds = judged_bounds(scenario)
        self.step_signals = step_signals(scenario)
        self._last_period = -1  # the FOOTPRINT_PERIOD of the last footprint kept
        self._events = set()  # event sources seen
        self.closed = False
        if importlib.util.find_spec("rerun") is None:  # before the run, not at its first steps
            raise LkfmuError(UNAVAILABLE.format("not installed"))
        self._sender = _Sender() if paced else None
        if paced:  # a paced loop must not wait for rerun's import at its first batch
            self._open()

    def _open(self) -> None:
        """Import rerun, open the file and log the static entities and the events so far: when
        the run has stepped (`add_steps`) or at the close, so that rerun's import (about a third
        of a run's start) is not in the time to the first step; the recording's content and order
        are the same (no row is sent before the first batch)."""
        if self.stream is not None:
            return
        try:
            import rerun as rr
        except ImportError as error:  # installed but broken
            self.closed = True  # nothing to close: no file
            raise LkfmuError(UNAVAILABLE.format(f"it cannot be imported: {error}")) from None

        self.rr = rr
        stream = rr.RecordingStream(APPLICATION_ID, recording_id=self.recording_id)
        try:
            stream.save(str(self.path))
        except RuntimeError as error:  # rerun's "Failed to create file: ...": the folder gone, full, read-only
            stream.disconnect()
            self.closed = True  # nothing to close: no file
            raise LkfmuError(f"{self.path}: cannot write the recording: {error}") from None
        self.stream = stream
        styles = _style_chunks(tuple(recorded_series(self.scenario).items()), tuple(self.bounds))
        self._send([*self._static_world(self.scenario), *styles,
                    _static(rr, "scenario", rr.TextDocument(f"```toml\n{self.scenario_text}\n```",
                                                            media_type="text/markdown"))])
        for event in self._early_events:
            self._log_event(*event)
        self._early_events.clear()

    def _static_world(self, scenario: Scenario) -> list:
        road = scenario.road
        _, centre = road.centre.sample(0.25)
        _, ideal = road.ideal_line.sample(0.25)
        return [self._world_transform(1), *_world_chunks(_Drawn(
            (centre, ideal, *road.lane_edges(0.25)), tuple(o.name for o in road.obstacles),
            tuple(_closed(o.box.corners()) for o in road.obstacles), tuple(_gates(scenario))))]

    def add_steps(self, rows: np.ndarray) -> None:
        if self.stream is None and self.step_rows.count + len(rows) > 1:
            self._open()  # a row past the initial state's: the run has taken its first step
        self.step_rows.extend(rows[:, _FROM_TRACE], self._send_steps)

    def add_samples(self, rows: list[dict]) -> None:
        values = np.array([[row["time"], row["step"], *(row[name] for name in SAMPLE_SIGNALS)] for row in rows])
        self.sample_rows.extend(values, self._send_samples)

    def _current_step(self) -> int:
        return max(self.steps + self.step_rows.count - 1, 0)

    def event(self, time: float, level: str, text: str) -> None:
        if self.stream is None:
            self._early_events.append((time, self._current_step(), level, text))
        else:
            self._log_event(time, self._current_step(), level, text)

    def _log_event(self, time: float, step: int, level: str, text: str) -> None:
        self.stream.set_time("sim_time", duration=time)
        self.stream.set_time("step", sequence=step)
        self.stream.log(f"events/{event_source(text)}", self.rr.TextLog(text, level=TEXT_LEVELS.get(level, "INFO")))

    def _send(self, chunks: list) -> None:
        """Send chunks to the file in one call (a call a chunk costs more)."""
        self.rr.send_chunks(chunks, recording=self.stream)

    def _indexes(self, times: np.ndarray, steps: np.ndarray) -> list:
        """The rows' places on both timelines, as `send_columns` takes them (built once a batch)."""
        rr = self.rr
        return [rr.TimeColumn("sim_time", duration=times), rr.TimeColumn("step", sequence=steps)]

    def _scalars(self, values: np.ndarray) -> list:
        """`Scalars.columns(scalars=values)`, one value a row, without its shape inference."""
        rr = self.rr
        return [rr.ComponentColumn(rr.Scalars.descriptor_scalars(), rr.components.ScalarBatch(values))]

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
        self._open()
        rows = self.step_rows.take()
        count = len(rows["time"])
        for name in ("X", "Y"):
            self.extents.add(name, rows[name])
        for column, entity in self.step_signals.items():
            self.extents.add(entity, np.minimum(rows[column], RISK_TIME_CLIP) if column in RISK_TIMES else rows[column])
        periods = np.floor(rows["time"] / FOOTPRINT_PERIOD + 1e-9).astype(np.int64)
        kept = np.flatnonzero(periods != np.concatenate([[self._last_period], periods[:-1]]))
        self._last_period = int(periods[-1])
        self._dispatch(self._send_step_columns, rows, np.arange(self.steps, self.steps + count), kept)
        self.steps += count

    def _send_step_columns(self, rows: dict, steps: np.ndarray, kept: np.ndarray) -> None:
        rr, chunk, count = self.rr, self.rr.chunk.Chunk.from_columns, len(steps)
        indexes = self._indexes(rows["time"], steps)
        chunks = []
        for column, entity in self.step_signals.items():
            values = rows[column]
            if column in RISK_TIMES:
                values = np.minimum(values, RISK_TIME_CLIP)  # inf (no crossing ahead) too
            values[~np.isfinite(values)] = np.nan  # a gap in the plot rather than inf
            chunks.append(chunk(entity, indexes, self._scalars(values)))
        pose = np.column_stack([rows["X"], rows["Y"], rows["psi"]])
        footprints = self._footprints(pose)
        chunks.append(chunk("world/vehicle/footprint", indexes, self._strips(footprints)))
        if len(kept):
            chunks.append(chunk("world/vehicle/footprints", self._indexes(rows["time"][kept], steps[kept]),
                                self._strips(footprints[kept])))
        chunks.append(chunk("world/vehicle/cog", indexes, rr.Points2D.columns(positions=pose[:, :2])))
        translation = np.column_stack([pose[:, :2], np.zeros(count)])
        chunks.append(chunk("world/follow", indexes, rr.Transform3D.columns(  # the car's frame, Y up
            translation=translation, scale=np.tile([1.0, -1.0, 1.0], (count, 1)))))
        self._send(chunks)

    def _strips(self, outlines: np.ndarray) -> list:
        """`LineStrips2D.columns(strips=outlines).partition(ones)`, a strip a row, for closed
        outlines (N, 5, 2): the strips' offsets made at once where rerun counts them one by one."""
        import pyarrow as pa
        from rerun.encodings import Vec2DBatch

        rr, points = self.rr, outlines.shape[1]
        strips = pa.ListArray.from_arrays(np.arange(0, points * len(outlines) + 1, points, dtype=np.int32),
                                          Vec2DBatch(outlines.reshape(-1)).as_arrow_array(),
                                          type=rr.components.LineStrip2DBatch._ARROW_DATATYPE)
        return [rr.ComponentColumn(rr.LineStrips2D.descriptor_strips(), rr.components.LineStrip2DBatch(strips))]

    def _send_samples(self) -> None:
        self._open()
        rows = self.sample_rows.take()
        for column, entity in SAMPLE_SIGNALS.items():
            self.extents.add(entity, rows[column])
        self._dispatch(self._send_sample_columns, rows)

    def _send_sample_columns(self, rows: dict) -> None:
        rr, chunk, times, steps = self.rr, self.rr.chunk.Chunk.from_columns, rows["time"], rows["step"].astype(np.int64)
        indexes = self._indexes(times, steps)
        chunks = [chunk(entity, indexes, self._scalars(rows[column])) for column, entity in SAMPLE_SIGNALS.items()]
        for bound in self.bounds:  # a line over the batch: its first and last sample
            at = np.flatnonzero(times >= bound.start)
            if len(at):
                ends = at[[0, -1]]
                span = np.array([max(times[ends[0]], bound.start), times[ends[1]]])
                chunks.append(chunk(bound.entity, self._indexes(span, steps[ends]), self._scalars(np.full(2, bound.value))))
        self._send(chunks)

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
        self._open()
        self._send([_static(self.rr, "evaluation", self.rr.TextDocument(evaluation_markdown(evaluation),
                                                                        media_type="text/markdown"))])
        self.close()

    def close(self) -> None:
        """Send what is buffered, store the layout framed on the run and close the file; the
        SDK's stream is released entirely."""
        if not self.closed:
            self.closed = True
            self._open()
            self.flush()
            try:
                if self._sender is not None:
                    self._sender.close()
            finally:
                try:
                    stretch = _path_frame(self.scenario, self.extents)[2]
                    self._send([self._world_transform(stretch)])
                    _send_layout(self.rr, self.stream, layout_rows(self.scenario, self.extents))
                finally:
                    self.stream.disconnect()
                    self.stream = None
                    # rerun keeps every stream (its batcher and sink threads, about 0.35 MiB) until
                    # swept once it has no Python reference left
                    self.rr.bindings.flush_and_cleanup_orphaned_recordings()

    def _world_transform(self, stretch: int):
        return _static(self.rr, "world", self.rr.Transform3D(scale=[1.0, -float(stretch), 1.0]))


def _cones(start, end, spacing: float = 5.0) -> list:
    """Cone positions along a cone line: its ends and about every `spacing` metres between."""
    n = max(1, round(abs(end[0] - start[0]) / spacing))
    return [[start[0] + (end[0] - start[0]) * k / n, start[1]] for k in range(n + 1)]


def screenshot(recording: Path, out: Path, views: tuple[str, ...] = (), settle: float = 8.0) -> dict[str, Path]:
    """Render a recording in rerun's headless viewer (software Vulkan, e.g. Mesa's lavapipe, is
    enough) as it opens, listening on loopback only: the whole viewer to `out` and the view whose
    name starts with each of `views` to OUT_STEM-VIEW.png; returns {name: path} (the whole viewer
    under "")."""
    import os
    import shutil
    import signal
    import socket
    import subprocess
    import time

    from rerun.experimental import ViewerClient

    rerun = shutil.which("rerun")
    if rerun is None:
        raise LkfmuError("rerun not found: the rerun-sdk package brings it")
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    # a session of its own: `rerun` may be a launcher (a pyenv shim, rerun-sdk's wrapper) whose
    # child is the viewer, and the whole group goes at the end
    viewer = subprocess.Popen([rerun, "--headless", "--bind", "127.0.0.1", "--port", str(port),
                               "--hide-welcome-screen"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
                client.get_state()
                break
            except Exception as error:  # not listening yet
                if viewer.poll() is not None or time.monotonic() > deadline:
                    raise LkfmuError(f"the headless viewer did not start: {viewer.stderr.read()[-500:]!r}") from error
                time.sleep(0.5)
        client.open(str(Path(recording).resolve()))
        time.sleep(settle)  # loaded, laid out, and its start-up notices gone
        ids = {view.name: view.view_id for view in client.get_state().views}
        def take(view_id=None) -> bytes:
            for attempt in range(SCREENSHOT_TRIES):  # software rendering on a busy host can take over 15 s
                try:
                    return client.take_screenshot(view_id)
                except TimeoutError:
                    if attempt == SCREENSHOT_TRIES - 1:
                        raise

        written = {"": Path(out)}
        written[""].write_bytes(take())
        for name in views:
            found = [view for view in sorted(ids) if view.startswith(name)]
            if not found:
                raise LkfmuError(f"{recording}: no view named {name!r}... (views: {', '.join(sorted(ids))})")
            written[name] = Path(out).with_name(f"{Path(out).stem}-{re.sub(r'[^a-z0-9]+', '-', name.lower())}.png")
            written[name].write_bytes(take(ids[found[0]]))
        return written
    finally:
        os.killpg(viewer.pid, signal.SIGTERM)
        try:
            viewer.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(viewer.pid, signal.SIGKILL)
            viewer.wait()
