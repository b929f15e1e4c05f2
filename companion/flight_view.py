"""How a flight log looks: entity paths, colours, series styles, the 3D shapes and the default blueprint.

Kept apart from companion/flight_log.py (which writes the recording and must never fail the flight) so the
look can change without touching the logging path. Nothing here does I/O.
"""
from __future__ import annotations

import math

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from companion.dependability.monitors import MONITORS
from companion.dependability.risk import CRITICAL, HAZARDS
from models.catalog import COMMANDS

UNITS = {"vx": "m/s", "vy": "m/s", "vz": "m/s", "yaw_rate": "rad/s"}

ENTITIES = {
    # the 3D world, NED
    "world": "world",
    "gates": "world/track/gates",           # static: 4 frame bars per gate
    "gate_ids": "world/track/centres",      # static: one labelled point per gate opening
    "vehicle": "world/vehicle",             # Transform3D per frame (telemetry position and attitude)
    "body": "world/vehicle/body",           # static box and heading arrow, in the body frame (FRD)
    "heading": "world/vehicle/heading",
    "pinhole": "world/vehicle/camera",      # static Pinhole at the body origin, looking along body x
    "image": "world/vehicle/camera/image",  # per frame, JPEG
    "trajectory": "world/trajectory",       # the whole path so far, re-logged every few frames
    "trajectory_tail": "world/trajectory/latest",   # per frame: the points since the last whole path
    "truth": "world/truth",                 # the bridge's true position (SITL only)
    "markers": "world/events",              # every referee event so far, where it happened
    # perception and decision
    "latent": "perception/latent",
    "gate": "perception/gate_pose",
    "std": "perception/std",                # total, aleatoric, epistemic std per command (for analysis)
    **{f"cmd_{c}": f"commands/{c}" for c in COMMANDS},   # one plot per command
    "verdict": "timeline/verdict",          # StateChange on change: pass / slow / hold / no setpoint
    "phase": "timeline/phase",              # StateChange on change: the mission pilot's phase
    # the dependability framework (only when the mission enables it)
    "behaviour": "timeline/behaviour",      # StateChange on change: the behaviour tree's active behaviour
    "risk": "dependability/risk",           # per frame, RISK_SERIES
    "monitors": "dependability/monitors",   # per frame, each monitor's p (violation probability), MONITORS order
    # telemetry
    "position": "telemetry/position_ned",
    "attitude": "telemetry/attitude_deg",
    "battery_v": "telemetry/battery/voltage_v",
    "battery_pct": "telemetry/battery/remaining_pct",
    # text, with levels: DEBUG normal non-flying frames, INFO normal, WARN interventions, ERROR failures
    "gating": "log/gating",                 # the verdict and its reasons, on change
    "status": "log/mode",                   # flight mode and armed, on change
    "dependability": "log/dependability",   # the behaviour and its decision, on change of behaviour
    "events": "log/referee",
    "companion": "log/companion",
}

# Per-command plot: one entity, six series, in this order.
SERIES = ("setpoint sent", "mean", "+2σ total", "-2σ total", "+2σ epistemic", "-2σ epistemic")
# readable on the viewer's light and dark themes: the sent setpoint red, the mixture blue, epistemic orange
_SETPOINT, _MEAN, _TOTAL, _EPI = (214, 39, 40, 255), (31, 119, 180, 255), (31, 119, 180, 90), (255, 127, 14, 170)
SERIES_COLORS = [_SETPOINT, _MEAN, _TOTAL, _TOTAL, _EPI, _EPI]
SERIES_WIDTHS = [2.0, 1.5, 1.0, 1.0, 1.0, 1.0]
STD_NAMES = [f"{c} {kind}" for kind in ("total", "aleatoric", "epistemic") for c in COMMANDS]

# Dependability plots: risk = P x severity (total: the highest), and the hazards' probabilities, in this order.
RISK_SERIES = ("total risk", f"P({CRITICAL})", *(f"P({h})" for h in HAZARDS))
MONITOR_SERIES = tuple(f"p {m}" for m in MONITORS)

NO_SETPOINT = "no setpoint"       # verdict lane while nothing is sent (take-off, held, ended)
SCRIPTED = "scripted"             # verdict lane of `companion demo`: its setpoints come from no model, no gating
VERDICT_COLORS = {"pass": 0x43A047FF, "slow": 0xFFB300FF, "hold": 0xE53935FF, NO_SETPOINT: 0x757575FF,
                  SCRIPTED: 0x1E88E5FF}
PHASE_COLORS = {"takeoff": 0x42A5F5FF, "offboard": 0x43A047FF, "uncertain": 0xFFB300FF, "held": 0xFB8C00FF,
                "ended": 0x757575FF}
BEHAVIOUR_COLORS = {"failsafe": 0xE53935FF, "blind": 0x6D4C41FF, "search": 0x8E24AAFF, "hover": 0xFB8C00FF,
                    "cautious": 0xFFB300FF, "fly": 0x43A047FF}
EVENT_COLORS = {"gate_passed": (67, 160, 71), "miss": (255, 179, 0), "crash": (229, 57, 53),
                "summary": (66, 165, 245)}
GATE_RGB = (245, 110, 20)          # the renderer's gate colour
PATH_RGB = (80, 150, 255)


def static_styles() -> list[tuple[str, list]]:
    """(entity, archetypes) logged once, static, before any data: axes, series names, state colours."""
    out: list[tuple[str, list]] = [(ENTITIES["world"], [rr.ViewCoordinates.RIGHT_HAND_Z_DOWN])]
    for c in COMMANDS:
        out.append((ENTITIES[f"cmd_{c}"], [rr.SeriesLines(names=[f"{s} ({UNITS[c]})" for s in SERIES],
                                                          colors=SERIES_COLORS, widths=SERIES_WIDTHS)]))
    out.append((ENTITIES["std"], [rr.SeriesLines(names=STD_NAMES)]))
    out.append((ENTITIES["position"], [rr.SeriesLines(names=["north", "east", "down"])]))
    out.append((ENTITIES["attitude"], [rr.SeriesLines(names=["roll", "pitch", "yaw"])]))
    out.append((ENTITIES["battery_v"], [rr.SeriesLines(names=["voltage (V)"])]))
    out.append((ENTITIES["battery_pct"], [rr.SeriesLines(names=["remaining (%)"])]))
    out.append((ENTITIES["risk"], [rr.SeriesLines(names=list(RISK_SERIES))]))
    out.append((ENTITIES["monitors"], [rr.SeriesLines(names=list(MONITOR_SERIES))]))
    for key, colors in (("verdict", VERDICT_COLORS), ("phase", PHASE_COLORS), ("behaviour", BEHAVIOUR_COLORS)):
        rgba = np.array(list(colors.values()), dtype=np.uint32)       # 0xRRGGBBAA, unambiguous as uint32
        out.append((ENTITIES[key], [rr.StateConfiguration(values=list(colors), colors=rgba)]))
    # per-frame shapes take their style from here, so each frame sends only what changes (a third of the cost)
    for key in ("trajectory", "trajectory_tail"):
        out.append((ENTITIES[key], [rr.LineStrips3D.from_fields(radii=[0.04], colors=[PATH_RGB])]))
    out.append((ENTITIES["truth"], [rr.Points3D.from_fields(radii=[0.1], colors=[(0, 200, 0)])]))
    out.append((ENTITIES["body"], [rr.Boxes3D(half_sizes=[[0.22, 0.22, 0.05]], colors=[(220, 220, 220)],
                                              fill_mode="solid")]))
    out.append((ENTITIES["heading"], [rr.Arrows3D(vectors=[[0.9, 0.0, 0.0]], colors=[(255, 220, 0)],
                                                  radii=0.03)]))
    return out


def gate_bars(centers: np.ndarray, yaws: np.ndarray, inner: np.ndarray, outer: np.ndarray,
              depth_m: float = 0.08) -> rr.Boxes3D:
    """Each gate as its four frame bars (top, bottom, left, right), rows 4i..4i+3 for gate i."""
    centres, half_sizes, angles = [], [], []
    for c, yaw, a, b in zip(centers, yaws, inner, outer):
        right = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        mid, bar = (a + b) / 4.0, (b - a) / 4.0            # bar centre offset and half width
        for offset, half in ((np.array([0, 0, -mid]), (depth_m / 2, b / 2, bar)),
                             (np.array([0, 0, mid]), (depth_m / 2, b / 2, bar)),
                             (-mid * right, (depth_m / 2, bar, a / 2)),
                             (mid * right, (depth_m / 2, bar, a / 2))):
            centres.append(np.asarray(c, float) + offset)
            half_sizes.append(half)
            angles.append(rr.RotationAxisAngle(axis=[0.0, 0.0, 1.0], radians=float(yaw)))
    n = len(centres)
    return rr.Boxes3D(centers=np.reshape(centres, (n, 3)), half_sizes=np.reshape(half_sizes, (n, 3)),
                      rotation_axis_angles=angles, colors=[GATE_RGB] * n, fill_mode="solid")


def gate_labels(centers: np.ndarray) -> rr.Points3D:
    return rr.Points3D(np.asarray(centers, float).reshape(-1, 3), radii=0.05, colors=[GATE_RGB],
                       labels=[f"gate {i}" for i in range(len(centers))], show_labels=True)


def pinhole(width: int, height: int, hfov_deg: float) -> rr.Pinhole:
    """The renderer's camera: at the body origin along body x, square pixels, hfov across the width."""
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return rr.Pinhole(focal_length=f, width=width, height=height, camera_xyz=rr.ViewCoordinates.FRD,
                      image_plane_distance=0.8, color=(255, 220, 0), line_width=0.01)


def quat_xyzw(roll_deg: float, pitch_deg: float, yaw_deg: float) -> list[float]:
    """Body (FRD) -> NED rotation of the Euler angles (ZYX), as Rerun's x, y, z, w."""
    r, p, y = (math.radians(a) / 2.0 for a in (roll_deg, pitch_deg, yaw_deg))
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return [sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy]


def default_blueprint(dependability: bool = True, model: bool = True) -> rrb.Blueprint:
    """World and camera on the left; the verdict / phase / behaviour lanes, one plot per command, telemetry and
    (when the flight runs the dependability framework, so that no view stands empty) its risk and monitors on the
    right. Without a model (the scripted demo square) no latent samples and no mixture in the plots' titles."""
    world = rrb.Spatial3DView(
        origin="world", name="world (NED)",
        line_grid=rrb.LineGrid3D(visible=True, spacing=2.0, color=(120, 120, 120, 90)),
        # the preset tracks are 8 m circles around the origin; double-click the view to fit another track
        eye_controls=rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=(-13.0, -13.0, -11.0),
                                       look_target=(0.0, 0.0, -1.5), eye_up=(0.0, 0.0, -1.0)))
    views = [rrb.Spatial2DView(origin=ENTITIES["pinhole"], name="camera")]
    if model:
        views.append(rrb.Spatial2DView(origin=ENTITIES["latent"], name="latent samples (rows) x dims"))
    camera = rrb.Tabs(*views, active_tab=0)
    events = rrb.TextLogView(origin="log", name="events",
                             rows=rrb.TextLogRows(filter_by_log_level=["INFO", "WARN", "ERROR", "CRITICAL"]))
    whole = rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
    lanes = rrb.StateTimelineView(origin="timeline", name="verdict, phase and behaviour" if dependability else
                                  "verdict and phase", time_view=rrb.TimeAxis(view_range=whole))
    key = (": sent red, mixture mean ±2σ blue, epistemic ±2σ orange" if model     # legends would hide the plots
           else ": sent red")
    axis = rrb.TimeAxis(link="Independent", view_range=whole)             # the whole flight, not the last seconds
    plots = [rrb.TimeSeriesView(origin=ENTITIES[f"cmd_{c}"], name=f"{c} ({UNITS[c]}){key if i == 0 else ''}",
                                axis_x=axis, plot_legend=rrb.PlotLegend(visible=False))
             for i, c in enumerate(COMMANDS)]
    telemetry = rrb.Tabs(rrb.TimeSeriesView(origin=ENTITIES["position"], name="position NED (m)", axis_x=axis),
                         rrb.TimeSeriesView(origin=ENTITIES["attitude"], name="attitude (deg)", axis_x=axis),
                         rrb.TimeSeriesView(origin=ENTITIES["battery_v"], name="battery (V)", axis_x=axis),
                         rrb.TimeSeriesView(origin=ENTITIES["battery_pct"], name="battery remaining (%)", axis_x=axis),
                         active_tab=0)
    right = [lanes, *plots, telemetry]
    if dependability:
        unit = rrb.ScalarAxis(range=(0.0, 1.0))                           # probabilities and risks
        right.append(rrb.Tabs(
            rrb.TimeSeriesView(origin=ENTITIES["risk"], name="risk and P(hazard)", axis_x=axis, axis_y=unit),
            rrb.TimeSeriesView(origin=ENTITIES["monitors"], name="monitors p(violated)", axis_x=axis, axis_y=unit),
            active_tab=0))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(world, rrb.Horizontal(camera, events, column_shares=[2, 3]), row_shares=[3, 2]),
            rrb.Vertical(*right, row_shares=[3] * len(right)),
            column_shares=[3, 2],
        ),
        # a file opens at its end (the whole path), a live flight follows the newest frame
        rrb.TimePanel(state="collapsed", timeline="sim_time", play_state="following"),
        collapse_panels=True,
    )
