"""Physics speed and step-response quality of the F450 + autopilot.

Prints sim-seconds per wall-second for bare JSBSim (the baseline, measured in this run) and for JSBSim plus
the autopilot (hovering, and flying offboard), their ratio to the baseline, the target check (>= 50x real
time at 250 Hz), and the step-response errors of takeoff altitude, forward speed and yaw rate.

Run: .venv/bin/python bench/bench_physics.py
"""
from __future__ import annotations

import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_bridge.autopilot import Autopilot, Mode  # noqa: E402
from sim_bridge.setpoints import PositionNed, VelocityBody  # noqa: E402
from sim_bridge.vehicle import F450  # noqa: E402

TARGET_X_REALTIME = 50.0
SIM_S = 20.0


def speed(fn, sim_s: float) -> float:
    """Sim-seconds per wall-second of fn(sim_s)."""
    t0 = time.perf_counter()
    fn(sim_s)
    return sim_s / (time.perf_counter() - t0)


def fly(ap: Autopilot, seconds: float, setpoint=None, every: float = 0.05) -> None:
    n, k = int(round(seconds / ap.vehicle.dt)), int(round(every / ap.vehicle.dt))
    for i in range(n):
        if setpoint is not None and i % k == 0:
            setpoint()
        ap.step()


def hovering_autopilot() -> Autopilot:
    ap = Autopilot(F450())
    ap.arm()
    ap.takeoff()
    fly(ap, 8.0)
    return ap


def main() -> None:
    bare = F450()
    bare.reset((0.0, 0.0, -1000.0))
    bare.set_controls(0.0, 0.0, 0.0, 0.418)
    x_bare = speed(lambda s: bare.step(int(s / bare.dt)), SIM_S)

    ap = hovering_autopilot()
    x_hover = speed(lambda s: fly(ap, s), SIM_S)

    body = lambda: ap.set_offboard_setpoint(VelocityBody(1.5, 0.0, 0.0, 0.3))  # noqa: E731
    for _ in range(3):
        body()
        fly(ap, 0.05)
    ap.set_mode(Mode.OFFBOARD)
    x_fly = speed(lambda s: fly(ap, s, body), SIM_S)

    # step responses
    ap = Autopilot(F450())
    ap.arm()
    ap.takeoff()
    fly(ap, 10.0)
    alt_err = abs(-ap.state().pos_ned[2] - 2.5)
    yaw60 = math.radians(60)
    turn = lambda: ap.set_offboard_setpoint(PositionNed(0.0, 0.0, -2.5, yaw60))  # noqa: E731
    for _ in range(3):
        turn()
        fly(ap, 0.05)
    ap.set_mode(Mode.OFFBOARD)
    fly(ap, 3.0, turn)
    fly(ap, 3.0, lambda: ap.set_offboard_setpoint(VelocityBody(1.5, 0.0, 0.0, 0.0)))
    s = ap.state()
    y = s.euler_rpy[2]
    fwd = math.cos(y) * s.vel_ned[0] + math.sin(y) * s.vel_ned[1]
    rate = math.radians(30)
    spin = lambda: ap.set_offboard_setpoint(VelocityBody(0.0, 0.0, 0.0, rate))  # noqa: E731
    fly(ap, 2.0, spin)
    y0, t0 = ap.state().euler_rpy[2], ap.state().time_s
    fly(ap, 2.0, spin)
    s = ap.state()
    measured = ((s.euler_rpy[2] - y0 + math.pi) % (2 * math.pi) - math.pi) / (s.time_s - t0)

    print(f"bare JSBSim F450 @250 Hz      : {x_bare:7.1f} sim-s/wall-s (baseline)")
    print(f"F450 + autopilot, hovering    : {x_hover:7.1f} sim-s/wall-s  ratio {x_hover / x_bare:.2f}"
          f"  ({1e6 / (x_hover * 250):.1f} us/tick)")
    print(f"F450 + autopilot, offboard    : {x_fly:7.1f} sim-s/wall-s  ratio {x_fly / x_bare:.2f}"
          f"  ({1e6 / (x_fly * 250):.1f} us/tick)")
    worst = min(x_hover, x_fly)
    print(f"target >= {TARGET_X_REALTIME:.0f}x real time     : {'met' if worst >= TARGET_X_REALTIME else 'MISSED'}"
          f" ({worst:.1f}x)")
    print(f"takeoff altitude error (10 s) : {alt_err:.3f} m")
    print(f"forward speed error (3 s)     : {abs(fwd - 1.5) / 1.5 * 100:.1f} % of 1.5 m/s")
    print(f"yaw rate error                : {abs(measured - rate) / rate * 100:.1f} % of 30 deg/s")


if __name__ == "__main__":
    main()
