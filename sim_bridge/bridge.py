"""The bridge loop: the world's clock and its vehicles (sim_bridge/sim_vehicle.py: airframe, autopilot,
MAVLink endpoint, camera, referee), stepped together; vehicle-vehicle collisions are crashes for both.

Real time: sim time follows wall time; a slow subscriber never stalls the loop (Zenoh drops, we do not wait).
Lockstep: after publishing frame k the loop waits for every vehicle's companion to ack frame k and, when an ack
names a setpoint, for that setpoint to have arrived over MAVLink (or a timeout, logged and counted), then steps
at once: it sleeps in one select() on the MAVLink sockets and the acks' wake-up pipes, so no arrival waits for
a poll interval. A vehicle in offboard whose new setpoint has come over MAVLink needs no ack to step on: that
setpoint is frame k's decision (its ack, mostly a little later, must name it; sim_vehicle.py ack_done).
MAVLink is served while waiting (heartbeats and commands stay on wall time) and, with companions acking, only
then: a command lands at a frame boundary, not at whichever physics tick it reached.
Until every vehicle's companion has acked once, the world waits at t = 0.
A lockstep companion holds a Zenoh liveliness token (``wire.lockstep_token_key``); when a MAVLink client arms
a vehicle before the first acks while none of its own is present (a plain MAVSDK script, a ground station), the
clock leaves lockstep for real time and says so, since nobody would ever ack that vehicle's frames.
The mission's [faults] (sim_bridge/faults.py: camera, wind, moved gates, MAVLink link) act on each vehicle by
sim time from arming (sim_vehicle.py); each start and end is a "fault" event on the referee topic (so in the
companion's .rrd too). A frame slot without a frame (dropped, or delayed and not out yet) is a no_frame message
in lockstep, acked as a frame: the companion counts the gap on sim time.
Zenoh carries, per vehicle, the camera, the pose, the referee's events and the bridge's status: "ready" once
the links are open, then the autopilot's events ("armed", "mode OFFBOARD", ...), which the console shows too.
"""
from __future__ import annotations

import math
import select
import time
from typing import Callable

from companion import wire
from sim_bridge.mission import BridgeMission
from sim_bridge.referee import VEHICLE_RADIUS_M
from sim_bridge.sim_vehicle import SimVehicle

Log = Callable[[str], None]
WAIT_SLICE_S = 0.005        # longest sleep while waiting: stop requests, MAVLink streams on wall time, timeouts
COLLISION_M = 2 * VEHICLE_RADIUS_M      # centres this close: the two airframes touch


class Bridge:
    def __init__(self, mission: BridgeMission, log: Log = print):
        self.mission, self.log = mission, log
        self.zenoh = None
        self.lockstep = mission.clock.mode == "lockstep"
        self.frame_period = 1.0 / mission.camera.rate_hz
        self.next_frame_t = 0.0
        self.seq = 0
        self.lockstep_timeouts = 0
        self._acked_once = False            # every vehicle's companion has acked a frame
        self._collided: set[tuple[int, int]] = set()
        self._left: set[str] = set()        # vehicles whose lockstep companion has gone
        several = len(mission.vehicles) > 1
        self.vehicles: list[SimVehicle] = []
        try:
            if mission.zenoh.enabled:
                self.zenoh = wire.open_session(mission.zenoh.connect, mission.zenoh.listen, mission.zenoh.mode)
            for i, entry in enumerate(mission.vehicles):
                self.vehicles.append(SimVehicle(mission, entry, i, self.zenoh, log,
                                                tag=f"[{entry.name}] " if several else ""))
        except Exception:
            self.close()
            raise
        self._waiting = self.lockstep and self.zenoh is not None     # acks to wait for
        for v in self.vehicles:
            if self._waiting:
                v.listen_for_lockstep()
            if self.zenoh is not None:
                # Peers we connect to are known once the session is open, so they hear this (a recorder waits).
                v.announce()

    @property
    def time_s(self) -> float:
        return self.vehicles[0].vehicle.time_s          # every vehicle steps together

    # --- one physics tick ----------------------------------------------------------------------
    def tick(self) -> int | None:
        """Advance every vehicle one physics step; returns the frame seq if camera frames were published."""
        ticks = [v.step() for v in self.vehicles]
        collisions = self._collisions([pos for _, pos in ticks])
        now = time.monotonic()
        for v, (t, pos), hit in zip(self.vehicles, ticks, collisions):
            v.record(t, pos, hit)
            if not self._waiting:          # with companions acking, both happen while waiting for them
                v.score()
            v.serve(now, poll=not self._waiting)
        if ticks[0][0] + 1e-9 >= self.next_frame_t:
            self.next_frame_t += self.frame_period
            seq = self.seq
            self.seq += 1
            for v in self.vehicles:
                v.publish_frame(seq)
            return seq
        return None

    def _collisions(self, positions: list) -> list[str | None]:
        """Per vehicle, the vehicle it touched this tick (first contact of each pair only), else None."""
        out: list[str | None] = [None] * len(positions)
        for i in range(len(positions)):
            for j in range(i + 1, len(positions)):
                if (i, j) not in self._collided and math.dist(positions[i], positions[j]) < COLLISION_M:
                    self._collided.add((i, j))
                    out[i] = out[i] or f"collision with {self.vehicles[j].name}"
                    out[j] = out[j] or f"collision with {self.vehicles[i].name}"
        return out

    def clock_line(self) -> str:
        """Which clock the loop runs on, and why (printed at start)."""
        if not self.lockstep:
            return "clock: real time ([clock] mode or --realtime)"
        if not self._waiting:
            return "clock: lockstep without Zenoh: physics runs as fast as it can, nothing to wait for"
        tokens = ", ".join(wire.lockstep_token_key(v.name) for v in self.vehicles)
        return (f"clock: lockstep: after each frame sim time waits for each vehicle's lockstep companion's ack (it "
                f"holds {tokens}); until they have acked, the vehicles wait at t = 0; a MAVLink client that "
                "arms a vehicle before the first acks with no lockstep companion of it present switches the clock to "
                "real time")

    def _leave_lockstep(self, why: str) -> None:
        self.log(f"clock: lockstep -> real time: {why}")
        for v in self.vehicles:
            v.vehicle_event(self.time_s, f"clock: real time ({why})")
            v.stop_lockstep()
            v.score()
        self._waiting, self.lockstep = False, False

    def _score(self) -> None:
        for v in self.vehicles:
            v.score()

    # --- clocks ----------------------------------------------------------------------------------
    def _serve_mavlink(self, timeout_s: float, *wake_fds: int) -> None:
        select.select([v.endpoint.fileno() for v in self.vehicles] + list(wake_fds), [], [], max(0.0, timeout_s))
        now = time.monotonic()
        for v in self.vehicles:
            v.endpoint.poll()
            v.endpoint.update(now)

    def _wait_for_acks(self, seq: int, should_stop: Callable[[], bool]) -> None:
        timeout = self.mission.clock.lockstep_timeout_s
        deadline = time.monotonic() + timeout
        republish_at = time.monotonic() + 0.5
        for v in self.vehicles:
            v.expect_ack(seq)
        pending = list(self.vehicles)
        self._score()
        while not should_stop():
            for v in pending:
                v.take_acks(seq)
            pending = self._not_gone([v for v in pending if not v.ack_done()])
            if not pending:
                self._acked_once = True
                return
            now = time.monotonic()
            if not self._acked_once:
                alone = next((v for v in self.vehicles if v.companions == 0 and v.autopilot.armed), None)
                if alone is not None:
                    what = "the vehicle" if len(self.vehicles) == 1 else alone.name
                    self._leave_lockstep(f"a MAVLink client armed {what} and no lockstep companion of it is "
                                         "present")
                    return
            # Until the companions' first acks the vehicles wait on the ground, so the flight starts at sim time
            # 0; the waiting frame is re-sent for a companion that subscribes late (same seq: a duplicate to skip).
            if not self._acked_once and now > republish_at:
                republish_at += 0.5
                for v in pending:
                    v.republish_frame()
            if self._acked_once and now > deadline:
                self.lockstep_timeouts += 1
                if len(self._left) < len(self.vehicles):     # all gone: expected, said once when the last left
                    what = "; ".join(v.ack_missing() for v in pending)
                    self.log(f"lockstep: timeout on frame {seq} after {timeout:.2f} s: {what} "
                             f"({self.lockstep_timeouts} timeouts)")
                return
            left = deadline - now if self._acked_once else WAIT_SLICE_S
            self._serve_mavlink(min(WAIT_SLICE_S, left), *(v.acks.fileno() for v in pending))

    def _not_gone(self, pending: list[SimVehicle]) -> list[SimVehicle]:
        """Once the flight runs, a vehicle whose companion left is no longer waited for while others fly on;
        when every companion has gone, frames wait (and time out) as ever, so the clock never races ahead."""
        if not self._acked_once:
            return pending
        left = {v.name: v for v in self.vehicles if v.companion_left}
        for name in sorted(left.keys() - self._left):
            after = ", the vehicle on the ground" if left[name].autopilot.landed else ""     # as after a landing
            self.log(f"lockstep: {name}'s companion left (its token is gone){after}")
        if len(left) == len(self.vehicles) > len(self._left):
            self.log(f"lockstep: no companion left: each frame waits {self.mission.clock.lockstep_timeout_s:g} s "
                     "for one ([clock] lockstep_timeout_s)")
        for name in sorted(self._left - left.keys()):
            self.log(f"lockstep: {name}'s companion is back")
        self._left = set(left)
        if len(left) == len(self.vehicles):
            return pending
        return [v for v in pending if v.name not in self._left]

    def run(self, should_stop: Callable[[], bool]) -> None:
        if self.lockstep:
            self._run_lockstep(should_stop)
        if not self.lockstep:               # from the start, or after leaving lockstep
            self._run_realtime(should_stop)

    def _run_realtime(self, should_stop: Callable[[], bool]) -> None:
        dt = self.vehicles[0].vehicle.dt
        t0 = time.monotonic() - self.time_s
        behind_logged = False
        while not should_stop():
            now = time.monotonic() - t0
            steps = 0
            while self.time_s + dt <= now and steps < 50:
                self.tick()
                steps += 1
            if steps == 50 and not behind_logged:
                behind_logged = True
                self.log("realtime: physics falls behind wall time")
            self._serve_mavlink(t0 + self.time_s + dt - time.monotonic())

    def _run_lockstep(self, should_stop: Callable[[], bool]) -> None:
        try:
            while self.lockstep and not should_stop():
                seq = self.tick()
                if seq is not None and self._waiting:
                    self._wait_for_acks(seq, should_stop)
        finally:
            self._score()

    def close(self) -> None:
        for v in self.vehicles:
            v.close()
        if self.zenoh is not None:
            self.zenoh.close()
            self.zenoh = None
