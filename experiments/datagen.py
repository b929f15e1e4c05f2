"""Data sets D_p (gate pose) and D_c (expert commands) rendered by sim_bridge, in resumable seeded chunks.

The layout is models/datasets.py's (which reads it); sub-sets hold 200 frames each.
Chunk i is drawn from numpy.random.default_rng([seed, i]) alone, so chunks are made by a pool of processes
(one per core by default) or by Ray tasks (engine "ray", experiments/pool.py), an interrupted run resumes where
it stopped, and the files are the same for any number of workers and either engine; meta.json in each folder
refuses a resume with another config or generator version.

D_p sampling (reference sampler): drone height U[2, 3] m, yaw U[-pi, pi), roll and pitch U[-18, 18] deg; gate at
r U[0.1, 20] m, theta U[-a, a], psi U[pi/2 - a, pi/2 + a] in the body frame (x = r cos(theta) sin(psi),
y = r sin(theta) sin(psi), z = r cos(psi)), a = 0.85 * 45 deg; gate heading = drone yaw + phi_rel + pi/2 with
phi_rel U[-pi, 0] (phi_rel = -pi/2: seen head-on). A draw is kept if the gate's frame clears the ground and the
gate is in view (Renderer.visible_gates). Randomisation on.

D_c flights: the ExpertPilot flies noisy circular tracks (a new track every lap; radius noise U[-g, g) with
g U[0, grn_max], height noise U[0, h) with h U[0, ghn_max]); every frame at the camera rate is labelled with the
expert's body command. A flight starts hovering before a gate (the SITL start before gate 0, or a random gate,
distance, offset and yaw) and, after a lap, starts again from rest or flies on into a new track. Recovery: now
and then the vehicle is pushed off track by a random command for a while (frames not recorded), then the
expert's correction is recorded (recovery = 1). The vehicle is the JSBSim F450
with the Autopilot in OFFBOARD (default), or a first-order kinematic stand-in (vehicle="kinematic").
"""
from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from experiments.pool import check_settings, map_unordered
from models.datasets import DAGGER, DEFAULT_DIR, FLIGHT_PERCEPTION, SUBSETS
from models.navigation import load_model
from models.weights import DEFAULT_DIR as WEIGHTS_DIR, folder_digest
from models.networks import GATE_HIGH, GATE_LOW
from sim_bridge.autopilot import Autopilot, Mode
from sim_bridge.camera import NEAR_M, CameraConfig, Randomization, Renderer, quat_to_matrix
from sim_bridge.expert import LABEL_HIGH, LABEL_LOW, ExpertPilot, yaw_of
from sim_bridge.setpoints import VelocityBody
from sim_bridge.vehicle import F450, VehicleState, euler_to_quat
from sim_bridge.world import GATE_OUTER_M, Gate, Track, noisy_circular_track

FORMAT = 2                 # generator version, in meta.json: chunks of another version are never mixed in
_A = math.radians(90.0 * 0.85) / 2
SUBSET_SIZE = 200


@dataclass(frozen=True)
class PerceptionData:
    count: int = 30000
    chunk: int = 2000
    height_m: tuple[float, float] = (2.0, 3.0)
    tilt_deg: float = 18.0
    range_m: tuple[float, float] = (0.1, 20.0)
    randomization: bool = True


@dataclass(frozen=True)
class ControlData:
    count: int = 15000
    chunk: int = 1000
    grn_max: float = 1.5
    ghn_max: float = 3.0
    recovery_every_s: float = 6.0       # mean time between perturbations
    perturb_s: tuple[float, float] = (0.4, 1.2)
    recovery_s: float = 2.0             # frames after a push are marked as recovery
    camera_hz: float = 15.0
    vehicle: str = "jsbsim"             # or "kinematic"
    restart_p: float = 0.3              # after a lap: start again from rest (else fly on into a new track)
    exact_start_p: float = 0.3          # a start is the SITL one (4 m before gate 0, no offsets)
    start_distance_m: tuple[float, float] = (2.5, 8.0)
    start_yaw_deg: float = 20.0
    driver: str = ""                    # DAgger: a shipped model that flies some segments; the expert labels all
    driver_p: float = 0.0               # fraction of segments (driver_segment_s long) the driver flies
    driver_segment_s: float = 3.0
    round: int = 0                      # DAgger round (1, 2, ...): its flights go to control_dagger<round>
    randomization: bool = True


# ---------------------------------------------------------------- files


def _check_meta(folder: Path, meta: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    differ = check_settings(folder / "meta.json", meta)
    if differ:
        raise ValueError(f"{folder / 'meta.json'}: data made with another config or seed (it differs in "
                         f"{', '.join(differ)}); use another --data-dir or delete the folder")


def _save_npz(path: Path, **arrays) -> None:
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def default_workers() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _make_chunk(job: tuple) -> tuple[Path, dict[str, np.ndarray]]:
    make_chunk, cfg, seed, i, n, path = job
    return path, make_chunk(cfg, seed, i, n)


def _generate(folder: Path, make_chunk, cfg, seed: int, desc: str, progress: bool, workers: int | None,
              engine: str = "local", address: str | None = None) -> None:
    """Every missing chunk of folder, made on the engine's processes and written here (so Ray nodes need no
    shared folder): chunk i depends on (cfg, seed, i) alone, so the files are the same for any number of
    workers and either engine, and a run cut off resumes with the chunks it lacks."""
    sizes = [min(cfg.chunk, cfg.count - i * cfg.chunk) for i in range(math.ceil(cfg.count / cfg.chunk))]
    jobs = [(make_chunk, cfg, seed, i, n, folder / f"chunk_{i:05d}.npz") for i, n in enumerate(sizes)]
    jobs = [j for j in jobs if not j[-1].is_file()]
    workers = max(1, min(default_workers() if workers is None else workers, len(jobs)))
    with tqdm(total=cfg.count, initial=cfg.count - sum(j[4] for j in jobs), desc=f"{desc} {folder.name}",
              unit="img", disable=not progress, dynamic_ncols=True) as bar:
        for path, arrays in map_unordered(_make_chunk, jobs, workers, threads=1, engine=engine, address=address):
            _save_npz(path, **arrays)
            bar.update(len(arrays["images"]))


# ---------------------------------------------------------------- geometry


def _camera(randomization: bool, hz: float = 15.0):
    return CameraConfig(64, 64, 90.0, hz, Randomization() if randomization else None)


# ---------------------------------------------------------------- D_p


def _perception_draws(cfg: PerceptionData, rng: np.random.Generator, m: int) -> dict[str, np.ndarray]:
    """m candidate D_p poses at once (the reference sampler, vectorised), with the gate centre in NED."""
    tilt = math.radians(cfg.tilt_deg)
    d = {"h": rng.uniform(*cfg.height_m, m), "yaw": rng.uniform(-math.pi, math.pi, m),
         "roll": rng.uniform(-tilt, tilt, m), "pitch": rng.uniform(-tilt, tilt, m),
         "r": rng.uniform(*cfg.range_m, m), "th": rng.uniform(-_A, _A, m),
         "ps": rng.uniform(math.pi / 2 - _A, math.pi / 2 + _A, m), "phi": rng.uniform(-math.pi, 0.0, m)}
    rel = d["r"][:, None] * np.stack([np.cos(d["th"]) * np.sin(d["ps"]), np.sin(d["th"]) * np.sin(d["ps"]),
                                      np.cos(d["ps"])], 1)                      # gate centre, body frame
    cr, sr, cp, sp = np.cos(d["roll"]), np.sin(d["roll"]), np.cos(d["pitch"]), np.sin(d["pitch"])
    cy, sy = np.cos(d["yaw"]), np.sin(d["yaw"])
    rot = np.stack([np.stack([cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy], 1),
                    np.stack([cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy], 1),
                    np.stack([-sp, sr * cp, cr * cp], 1)], 1)                   # body -> NED, (m, 3, 3)
    d["pos"] = np.stack([np.zeros(m), np.zeros(m), -d["h"]], 1)
    d["center"] = d["pos"] + np.einsum("mij,mj->mi", rot, rel)
    d["rel"] = rel
    hr, hp, hy = d["roll"] / 2, d["pitch"] / 2, d["yaw"] / 2
    cr, sr, cp, sp, cy, sy = np.cos(hr), np.sin(hr), np.cos(hp), np.sin(hp), np.cos(hy), np.sin(hy)
    d["quat"] = np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                          cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], 1)
    return d


def perception_chunk(cfg: PerceptionData, seed: int, index: int, n: int) -> dict[str, np.ndarray]:
    """n D_p samples of chunk `index`: candidates drawn in batches, the first n kept rendered in order."""
    rng = np.random.default_rng([seed, index])
    cam = _camera(cfg.randomization)
    ren = Renderer(Track(gates=()), cam, int(rng.integers(0, 2**31)))
    th = tv = 32 / cam.focal_px          # tan of the half field of view (64 x 64, square pixels)
    images = np.empty((n, 64, 64, 3), np.uint8)
    gates = np.empty((n, 4), np.float32)
    poses = np.empty((n, 7), np.float32)
    k = 0
    while k < n:
        d = _perception_draws(cfg, rng, n - k + 16)
        x, y, z = d["rel"].T              # body frame = camera z, x, y: a centre inside the frustum is in view
        in_view = (x > NEAR_M) & (np.abs(y) < th * x) & (np.abs(z) < tv * x)
        for i in np.flatnonzero(-d["center"][:, 2] >= GATE_OUTER_M / 2 + 0.05):
            if k == n:
                break
            gyaw = math.atan2(math.sin(d["yaw"][i] + d["phi"][i] + math.pi / 2),
                              math.cos(d["yaw"][i] + d["phi"][i] + math.pi / 2))
            ren.set_track(Track(gates=(Gate(tuple(d["center"][i]), gyaw),)))
            pos, quat = d["pos"][i], d["quat"][i]
            if not in_view[i] and not ren.visible_gates(pos, quat):
                continue
            images[k] = ren.render(pos, quat)
            gates[k] = (d["r"][i], d["th"][i], d["ps"][i], d["phi"][i])
            poses[k] = (*pos, *quat)
            k += 1
    return {"images": images, "gate": gates, "pose": poses}


def generate_perception(data_dir: str | Path = DEFAULT_DIR, cfg: PerceptionData = PerceptionData(), seed: int = 0,
                        progress: bool = True, workers: int | None = None, engine: str = "local",
                        address: str | None = None) -> Path:
    """D_p in data_dir/perception, made on ``engine`` ("local" or "ray", at ``address``: experiments/pool.py)."""
    folder = Path(data_dir) / "perception"
    _check_meta(folder, {"kind": "perception", "seed": seed, "format": FORMAT, **asdict(cfg)})
    _generate(folder, perception_chunk, cfg, seed, "D_p", progress, workers, engine, address)
    return folder


# ---------------------------------------------------------------- D_c

FLIGHT_GATE_KEYS = ("gate", "gate_in_view")     # fly()'s next-gate labels: D_p's flight part, not D_c
FLIGHT_STREAM = 7                               # its tracks are drawn apart from D_c's and DAgger's


def gate_label(gate: Gate, pos_ned, quat_wxyz) -> np.ndarray:
    """D_p's label of ``gate`` seen from this pose: r, theta, psi of its centre in the body frame, phi_rel
    (its heading - yaw - pi/2, wrapped to [-pi, pi))."""
    rel = quat_to_matrix(quat_wxyz).T @ (np.asarray(gate.center_ned, float) - np.asarray(pos_ned, float))
    r = float(np.linalg.norm(rel))
    phi = (gate.yaw_rad - yaw_of(quat_wxyz) - math.pi / 2 + math.pi) % (2 * math.pi) - math.pi
    return np.array([r, math.atan2(rel[1], rel[0]), math.acos(max(-1.0, min(1.0, rel[2] / max(r, 1e-9)))), phi],
                    np.float32)


def gate_in_range(label: np.ndarray) -> bool:
    """Inside the gate head's ranges (D_p's sampling ranges): its normalised outputs stay in [-1, 1]."""
    return all(lo <= float(v) <= hi for v, lo, hi in zip(label, GATE_LOW, GATE_HIGH))


class KinematicVehicle:
    """First-order velocity tracking (tau 0.25 s) with tilt from acceleration: a fast stand-in for the F450."""

    def __init__(self, pos_ned, yaw: float, tau: float = 0.25):
        self.pos, self.vel, self.yaw, self.yaw_rate, self.tau, self.t = (np.array(pos_ned, float), np.zeros(3),
                                                                         float(yaw), 0.0, tau, 0.0)
        self.acc = np.zeros(3)
        self.crashed = False

    def command(self, body: np.ndarray) -> None:
        self._cmd = np.asarray(body, float)

    def advance(self, dt: float) -> None:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        vx, vy, vz, yr = self._cmd
        target = np.array([c * vx - s * vy, s * vx + c * vy, vz])
        self.acc = (target - self.vel) / self.tau
        self.vel = self.vel + self.acc * dt
        self.pos = self.pos + self.vel * dt
        self.yaw_rate = yr
        self.yaw = math.atan2(math.sin(self.yaw + yr * dt), math.cos(self.yaw + yr * dt))
        self.t += dt
        self.crashed = self.pos[2] > -0.2

    def state(self):
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        fwd = c * self.acc[0] + s * self.acc[1]
        right = -s * self.acc[0] + c * self.acc[1]
        pitch, roll = -math.atan2(fwd, 9.81), math.atan2(right, 9.81)
        return VehicleState(self.t, self.pos.copy(), self.vel.copy(), np.array(euler_to_quat(roll, pitch, self.yaw)),
                            np.array([roll, pitch, self.yaw]), np.array([0.0, 0.0, self.yaw_rate]),
                            0.0, 0.0, 0.0, False)


class JsbsimVehicle:
    """The F450 under the Autopilot in OFFBOARD, body-velocity setpoints (as the companion sends them)."""

    def __init__(self, pos_ned, yaw: float):
        self.ap = Autopilot(F450(rate_hz=250.0, start_ned=tuple(pos_ned), start_yaw_rad=yaw))
        self.ap.reset(tuple(pos_ned), yaw, armed=True)
        self.command(np.zeros(4))
        for _ in range(5):
            self.ap.step()
        ok, why = self.ap.set_mode(int(Mode.OFFBOARD))
        if not ok:
            raise RuntimeError(f"data generation: autopilot refused OFFBOARD: {why}")

    @property
    def crashed(self) -> bool:
        return bool(self.ap.crashed)

    def command(self, body: np.ndarray) -> None:
        vx, vy, vz, yr = (float(x) for x in body)
        ok, why = self.ap.set_offboard_setpoint(VelocityBody(vx, vy, vz, yr))
        if not ok:
            raise RuntimeError(f"data generation: setpoint refused: {why}")

    def advance(self, dt: float) -> None:
        for _ in range(max(1, round(dt * self.ap.vehicle.rate_hz))):
            self.ap.step()

    def state(self):
        return self.ap.state()


def _start_pose(track, rng: np.random.Generator, cfg: "ControlData") -> tuple[np.ndarray, float, int]:
    """Where a D_c flight (re)starts, hovering: (position, yaw, the gate to fly through first).

    A flight in SITL starts hovering 4 m before gate 0 after take-off; D_c starts there with probability
    cfg.exact_start_p, otherwise before a random gate with a random distance, offset and yaw, so the policy
    learns to set off from rest towards a gate from where it may find itself."""
    if rng.random() < cfg.exact_start_p:
        g, dist, right, up, dyaw = 0, 4.0, 0.0, 0.0, 0.0
    else:
        g = int(rng.integers(len(track.gates)))
        dist, right, up = rng.uniform(*cfg.start_distance_m), rng.uniform(-1.0, 1.0), rng.uniform(-0.6, 0.6)
        dyaw = math.radians(rng.uniform(-cfg.start_yaw_deg, cfg.start_yaw_deg))
    gate = track.gates[g]
    pos = np.array(gate.center_ned) - dist * gate.normal + right * gate.right + np.array([0.0, 0.0, -up])
    pos[2] = min(pos[2], -0.8)
    return pos, gate.yaw_rad + dyaw, g


def fly(cfg: ControlData, rng: np.random.Generator, frames: int, keep=lambda rec: True,
        stop=lambda: False) -> dict[str, list]:
    """Fly the expert until `frames` frames were kept (or stop()); returns lists of per-frame records."""
    cam = _camera(cfg.randomization, cfg.camera_hz)
    dt = 1.0 / cfg.camera_hz
    out: dict[str, list] = {k: [] for k in ("images", "commands", "lap", "recovery", "visible", "pose", "gate",
                                            "gate_in_view")}

    def new_track():
        g, h = rng.uniform(0, cfg.grn_max), rng.uniform(0, cfg.ghn_max)
        tr = noisy_circular_track(int(rng.integers(0, 2**31)), (-g, g), h)
        return tr, ExpertPilot(tr), Renderer(tr, cam, int(rng.integers(0, 2**31)))

    driver = _driver(cfg)
    lap, vehicle, by_driver, segment_left = 0, None, False, 0.0
    while len(out["images"]) < frames and not stop():
        if vehicle is None or vehicle.crashed:          # (re)start, hovering before a gate of a fresh track
            track, expert, ren = new_track()
            pos, yaw, first_gate = _start_pose(track, rng, cfg)
            expert.reset(first_gate)
            vehicle = (JsbsimVehicle if cfg.vehicle == "jsbsim" else KinematicVehicle)(pos, yaw)
            push_left, recover_left, prev_gate, lap = 0.0, 0.0, first_gate, lap + 1
        st = vehicle.state()
        label = np.asarray(expert.command(st), np.float32)
        if expert.next_gate < prev_gate or expert.next_gate >= len(track.gates):   # lap done
            if rng.random() < cfg.restart_p:
                vehicle = None                           # set off from rest again
                continue
            track, expert, ren = new_track()             # fly on into a new track
            label, lap = np.asarray(expert.command(st), np.float32), lap + 1
        prev_gate = expert.next_gate
        if np.linalg.norm(st.pos_ned[:2]) > 25.0 or -st.pos_ned[2] > 12.0:
            vehicle = None                               # lost: start again
            continue
        if push_left > 0:
            push_left -= dt
            vehicle.command(push)
        else:
            if rng.random() < dt / cfg.recovery_every_s:
                push_left, recover_left = rng.uniform(*cfg.perturb_s), cfg.recovery_s
                push = np.array([rng.uniform(-1, 3), rng.uniform(-2.5, 2.5), rng.uniform(-1, 1),
                                 rng.uniform(-1, 1)], np.float32)
            image = ren.render(st.pos_ned, st.quat_wxyz)
            visible = ren.visible_gates(st.pos_ned, st.quat_wxyz)
            gate = gate_label(track.gates[expert.next_gate], st.pos_ned, st.quat_wxyz)
            rec = {"images": image, "commands": label, "lap": lap,
                   "recovery": recover_left > 0, "visible": len(visible),
                   "pose": np.concatenate([st.pos_ned, st.quat_wxyz]).astype(np.float32),
                   "gate": gate, "gate_in_view": expert.next_gate in visible and gate_in_range(gate)}
            if keep(rec):
                for k, v in rec.items():
                    out[k].append(v)
            recover_left -= dt
            segment_left -= dt
            if segment_left <= 0:
                by_driver = driver is not None and rng.random() < cfg.driver_p
                segment_left = cfg.driver_segment_s
            vehicle.command(driver(image) if by_driver else label)
        vehicle.advance(dt)
    return out


def _driver(cfg: ControlData):
    """DAgger's driver: image -> the model's mixture-mean body command, or None without one."""
    if not cfg.driver or cfg.driver_p <= 0:
        return None
    model = load_model(cfg.driver)
    return lambda image: np.clip(model.predict(image).mean, LABEL_LOW, LABEL_HIGH)


def control_chunk(cfg: ControlData, seed: int, index: int, n: int) -> dict[str, np.ndarray]:
    stream = [seed, index, cfg.round] if cfg.driver else [seed, index]  # each DAgger round draws other tracks
    rec = fly(cfg, np.random.default_rng(stream), n)
    arrays = {k: np.asarray(v[:n]) for k, v in rec.items() if k not in FLIGHT_GATE_KEYS}
    lap_base = index * 10_000 + 5_000_000 * cfg.round                   # lap ids unique across chunks and folders
    arrays["lap"] = arrays["lap"].astype(np.int64) + lap_base
    return arrays


def flight_perception_chunk(cfg: ControlData, seed: int, index: int, n: int) -> dict[str, np.ndarray]:
    """n frames of the expert's D_c-style flights whose next gate is in view, labelled with its pose (D_p's
    label): the gate pose as the pilot meets it, other gates in view, at the heights and angles of a track."""
    rec = fly(cfg, np.random.default_rng([seed, index, FLIGHT_STREAM]), n, keep=lambda r: r["gate_in_view"])
    return {"images": np.asarray(rec["images"][:n]), "gate": np.asarray(rec["gate"][:n], np.float32),
            "pose": np.asarray(rec["pose"][:n])}


def generate_flight_perception(data_dir: str | Path = DEFAULT_DIR, cfg: ControlData = ControlData(), seed: int = 0,
                               progress: bool = True, workers: int | None = None, engine: str = "local",
                               address: str | None = None) -> Path:
    """D_p's flight part in data_dir/perception_flight (``cfg.count`` frames): the expert flies as for D_c,
    on other tracks (its own random stream), and only frames with the next gate in view are kept."""
    if cfg.driver:
        raise ValueError("flight perception frames are flown by the expert alone (no driver)")
    folder = Path(data_dir) / FLIGHT_PERCEPTION
    _check_meta(folder, {"kind": "perception_flight", "seed": seed, "format": FORMAT, **asdict(cfg)})
    _generate(folder, flight_perception_chunk, cfg, seed, "D_p flight", progress, workers, engine, address)
    return folder


def generate_control(data_dir: str | Path = DEFAULT_DIR, cfg: ControlData = ControlData(), seed: int = 0,
                     progress: bool = True, workers: int | None = None, engine: str = "local",
                     address: str | None = None) -> Path:
    """D_c in data_dir/control; with a driver in cfg, that round's DAgger flights in control_dagger<round>;
    made on ``engine`` as generate_perception's."""
    if cfg.driver and cfg.round < 1:
        raise ValueError(f"a DAgger round must be >= 1, got {cfg.round}")
    if cfg.driver:
        _driver(cfg)        # an unknown, missing or corrupt model fails here, in one line, before the folder's meta
    folder = Path(data_dir) / (f"{DAGGER}{cfg.round}" if cfg.driver else "control")
    meta = {"kind": "control", "seed": seed, "format": FORMAT, **asdict(cfg)}
    if cfg.driver:                       # the shipped weights fly it: a round is resumed only with the same ones
        meta["driver_weights"] = folder_digest(WEIGHTS_DIR)
    _check_meta(folder, meta)
    _generate(folder, control_chunk, cfg, seed, "D_c", progress, workers, engine, address)
    return folder


def generate_subsets(data_dir: str | Path = DEFAULT_DIR, cfg: ControlData = ControlData(), seed: int = 0,
                     size: int = SUBSET_SIZE, progress: bool = True, max_frames: int = 200_000) -> Path:
    """Validation sub-sets from separate flights (seed stream [seed, 'subsets']), more pushes, 1 in 5 frames."""
    folder = Path(data_dir) / "subsets"
    flights = {k: v for k, v in asdict(cfg).items() if k not in ("count", "chunk")}     # D_c's size is not theirs
    _check_meta(folder, {"kind": "subsets", "seed": seed, "format": FORMAT, "size": size, **flights})
    if all((folder / f"{n}.npz").is_file() for n in SUBSETS):
        return folder
    cfg = ControlData(**{**asdict(cfg), "recovery_every_s": 2.0, "perturb_s": (0.5, 2.5)})
    rng = np.random.default_rng([seed, 0x5B5E7])
    sets: dict[str, list] = {"one": [], "none": [], "several": []}
    seen = [0]
    bar = tqdm(total=3 * size, desc="sub-sets", disable=not progress)

    def keep(rec):
        seen[0] += 1
        name = "none" if rec["visible"] == 0 else "one" if rec["visible"] == 1 else "several"
        if len(sets[name]) < size and rng.random() < 0.2:
            sets[name].append(rec)
            bar.update(1)
        return False

    fly(cfg, rng, 1, keep, stop=lambda: all(len(v) >= size for v in sets.values()) or seen[0] > max_frames)
    bar.close()
    for name, recs in sets.items():
        if len(recs) < size:
            raise RuntimeError(f"sub-set '{name}': only {len(recs)} of {size} frames in {max_frames} flown")
        _save_npz(folder / f"{name}.npz", **{k: np.asarray([r[k] for r in recs]) for k in recs[0]})
    return folder
