"""The simulated battery (PX4 SITL's battery simulator): a linear drain in armed sim time, floored, full again once
disarmed, the voltage by cell."""
import pytest

from sim_bridge.autopilot import Autopilot
from sim_bridge.battery import Battery
from sim_bridge.params import Params
from sim_bridge.vehicle import F450


def test_drains_linearly_while_armed_only_down_to_the_floor():
    p = Params({"SIM_BAT_DRAIN": 10.0, "SIM_BAT_MIN_PCT": 20.0, "BAT1_N_CELLS": 3})
    b = Battery(p)
    assert b.remaining == 1.0 and b.voltage_v == pytest.approx(3 * 4.05)
    b.update(5.0, armed=False)
    assert b.remaining == 1.0, "no drain while disarmed"
    b.update(2.5, armed=True)
    assert b.remaining == pytest.approx(0.75)
    assert b.voltage_v == pytest.approx(3 * (3.6 + 0.75 * 0.45))
    b.update(100.0, armed=True)
    assert b.remaining == pytest.approx(0.2) and b.voltage_v == pytest.approx(3 * (3.6 + 0.2 * 0.45))
    p.set("SIM_BAT_MIN_PCT", 0.0)                        # a PARAM_SET takes effect at once
    assert b.remaining == 0.0 and b.voltage_v == pytest.approx(3 * 3.6)
    b.update(0.01, armed=False)
    assert b.remaining == 1.0, "full again once disarmed, as PX4 SITL"


def test_the_autopilot_drains_it_in_sim_time_while_armed_and_reset_refills_it():
    ap = Autopilot(F450(), Params({"SIM_BAT_DRAIN": 4.0}))
    for _ in range(int(1.0 / ap.vehicle.dt)):
        ap.step()
    assert ap.battery.remaining == 1.0
    assert ap.arm()[0]
    for _ in range(int(1.0 / ap.vehicle.dt)):
        ap.step()
    assert ap.battery.remaining == pytest.approx(0.75, abs=0.01)
    ap.reset()
    assert ap.battery.remaining == 1.0
