"""The simulated battery, as PX4 SITL's battery simulator (the SIM_BAT_DRAIN one): a linear drain while armed,
floored, full again whenever disarmed; no physics.

PX4 SITL drains its battery from full to ``SIM_BAT_MIN_PCT`` over ``SIM_BAT_DRAIN`` seconds while armed and
then holds it there (so a long SITL flight never trips a low-battery failsafe); the voltage is the cells'
linear interpolation between ``BAT1_V_EMPTY`` and ``BAT1_V_CHARGED``. Times are sim time. The parameters are
read on every call, so a PARAM_SET takes effect at once. Nothing here knows MAVLink.
"""
from __future__ import annotations

from sim_bridge.params import Params


class Battery:
    """Remaining charge as a fraction in [SIM_BAT_MIN_PCT / 100, 1]; ``update()`` once per physics tick."""

    def __init__(self, params: Params):
        self.params = params
        self.armed_s = 0.0                 # sim seconds armed since the last disarm

    def update(self, dt_s: float, armed: bool) -> None:
        self.armed_s = self.armed_s + dt_s if armed else 0.0

    @property
    def remaining(self) -> float:
        p = self.params
        floor = p.get("SIM_BAT_MIN_PCT") / 100.0
        return max(floor, 1.0 - self.armed_s / p.get("SIM_BAT_DRAIN"))

    @property
    def voltage_v(self) -> float:
        p = self.params
        empty, full = p.get("BAT1_V_EMPTY"), p.get("BAT1_V_CHARGED")
        return p.get("BAT1_N_CELLS") * (empty + self.remaining * (full - empty))
