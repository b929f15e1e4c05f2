"""Data sets D_p (gate pose) and D_c (expert commands) rendered by sim_bridge, in resumable seeded chunks.

Layout under the data dir (default ./data, never committed):
  perception/chunk_NNNNN.npz  images [n,64,64,3] uint8, gate [n,4] (r m, theta, psi, phi_rel rad), pose [n,7]
  control/chunk_NNNNN.npz     images, commands [n,4] (body vx, vy, vz m/s, yaw_rate rad/s), lap [n], recovery [n],
                              visible [n] (gates in view), pose [n,7] (pos NED, quat wxyz)
  subsets/{one,none,several}.npz   200 labelled frames each with exactly one / no / several gates in view
Chunk i is drawn from numpy.random.default_rng([seed, i]) alone, so an interrupted run resumes where it stopped
and gives the same files; meta.json in each folder refuses a resume with another config.

D_p sampling (reference sampler): drone height U[2, 3] m, yaw U[-pi, pi), roll and pitch U[-18, 18] deg; gate at
r U[0.1, 20] m, theta U[-a, a], psi U[pi/2 - a, pi/2 + a] in the body frame (x = r cos(theta) sin(psi),
y = r sin(theta) sin(psi), z = r cos(psi)), a = 0.85 * 45 deg; gate heading = drone yaw + phi_rel + pi/2 with
phi_rel U[-pi, 0] (phi_rel = -pi/2: seen head-on). A draw is kept if the gate's frame clears the ground and the
gate is in view (Renderer.visible_gates). Randomisation on.

D_c flights: the ExpertPilot flies noisy circular tracks (a new track every lap; radius noise U[-g, g) with
g U[0, grn_max], height noise U[0, h) with h U[0, ghn_max]); every frame at the camera rate is labelled with the
expert's body command. A flight starts hovering before a gate (the SITL start before gate 0, or a random gate,
distance, offset and yaw) and, after a lap, starts again from rest or flies on into a new track. Recovery: now and then the vehicle is pushed off track by a random command for a while
(frames not recorded), then the expert's correction is recorded (recovery = 1). The vehicle is the JSBSim F450
with the Autopilot in OFFBOARD (default), or a first-order kinematic stand-in (vehicle="kinematic").
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

DEFAULT_DIR = Path("data")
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
    path = folder / "meta.json"
    meta = json.loads(json.dumps(meta))
    if path.is_file():
        old = json.loads(path.read_text())
        if old != meta:
            raise ValueError(f"{path}: data made with another config or seed ({old}); "
                             "use another --data-dir or delete the folder")
    else:
        path.write_text(json.dumps(meta, indent=1) + "\n")


def _save_npz(path: Path, **arrays) -> None:
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def load_chunks(folder: str | Path) -> dict[str, np.ndarray]:
    """All chunk_*.npz of a folder concatenated, in chunk order."""
    files = sorted(Path(folder).glob("chunk_*.npz"))
    files = [f for f in files if ".tmp" not in f.name]
    if not files:
        raise FileNotFoundError(f"{folder}: no data chunks; generate them with `python -m models generate`")
    parts: dict[str, list] = {}
    for f in files:
        try:
            with np.load(f) as z:
                for k in z.files:
                    parts.setdefault(k, []).append(z[k])
        except (OSError, ValueError) as e:
            raise ValueError(f"{f}: unreadable data chunk ({e}); delete it and generate again") from None
    return {k: np.concatenate(v) for k, v in parts.items()}


def load_subsets(data_dir: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for name in ("one", "none", "several"):
        f = Path(data_dir) / "subsets" / f"{name}.npz"
        if f.is_file():
            with np.load(f) as z:
                out[name] = (z["images"], z["commands"])
    return out


# ---------------------------------------------------------------- geometry


def euler_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body -> NED rotation for ZYX Euler angles."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    return np.array([[cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
                     [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
                     [-sp, sr * cp, cr * cp]])


def _camera(randomization: bool, hz: float = 15.0):
    from sim_bridge.camera import CameraConfig, Randomization
    return CameraConfig(64, 64, 90.0, hz, Randomization() if randomization else None)


# ---------------------------------------------------------------- D_p


def perception_chunk(cfg: PerceptionData, seed: int, index: int, n: int) -> dict[str, np.ndarray]:
    """n D_p samples of chunk `index`."""
    from sim_bridge.camera import Renderer
    from sim_bridge.vehicle import euler_to_quat
    from sim_bridge.world import GATE_OUTER_M, Gate, Track
    rng = np.random.default_rng([seed, index])
    cam = _camera(cfg.randomization)
    tilt = math.radians(cfg.tilt_deg)
    images = np.empty((n, 64, 64, 3), np.uint8)
    gates = np.empty((n, 4), np.float32)
    poses = np.empty((n, 7), np.float32)
    k = 0
    while k < n:
        h = rng.uniform(*cfg.height_m)
        yaw, roll, pitch = rng.uniform(-math.pi, math.pi), rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt)
        r, th = rng.uniform(*cfg.range_m), rng.uniform(-_A, _A)
        ps, phi = rng.uniform(math.pi / 2 - _A, math.pi / 2 + _A), rng.uniform(-math.pi, 0.0)
        rs = int(rng.integers(0, 2**31))
        rel = r * np.array([math.cos(th) * math.sin(ps), math.sin(th) * math.sin(ps), math.cos(ps)])
        pos = np.array([0.0, 0.0, -h])
        center = pos + euler_matrix(roll, pitch, yaw) @ rel
        if -center[2] < GATE_OUTER_M / 2 + 0.05:
            continue
        gyaw = math.atan2(math.sin(yaw + phi + math.pi / 2), math.cos(yaw + phi + math.pi / 2))
        ren = Renderer(Track(gates=(Gate(tuple(center), gyaw),)), cam, rs)
        quat = euler_to_quat(roll, pitch, yaw)
        if 0 not in ren.visible_gates(pos, quat):
            continue
        images[k] = ren.render(pos, quat)
        gates[k] = (r, th, ps, phi)
        poses[k] = (*pos, *quat)
        k += 1
    return {"images": images, "gate": gates, "pose": poses}


def generate_perception(data_dir: str | Path = DEFAULT_DIR, cfg: PerceptionData = PerceptionData(), seed: int = 0,
                        progress: bool = True) -> Path:
    folder = Path(data_dir) / "perception"
    _check_meta(folder, {"kind": "perception", "seed": seed, **asdict(cfg)})
    chunks = math.ceil(cfg.count / cfg.chunk)
    for i in tqdm(range(chunks), desc="D_p chunks", disable=not progress):
        path = folder / f"chunk_{i:05d}.npz"
        if not path.is_file():
            _save_npz(path, **perception_chunk(cfg, seed, i, min(cfg.chunk, cfg.count - i * cfg.chunk)))
    return folder


# ---------------------------------------------------------------- D_c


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
        from sim_bridge.vehicle import VehicleState, euler_to_quat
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
        from sim_bridge.autopilot import Autopilot, Mode
        from sim_bridge.vehicle import F450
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
        ok, why = self.ap.set_offboard_setpoint(8, 1479, velocity=(vx, vy, vz), yaw_rate=yr)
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
    from sim_bridge.camera import Renderer
    from sim_bridge.expert import ExpertPilot
    from sim_bridge.world import noisy_circular_track
    cam = _camera(cfg.randomization, cfg.camera_hz)
    dt = 1.0 / cfg.camera_hz
    out: dict[str, list] = {k: [] for k in ("images", "commands", "lap", "recovery", "visible", "pose")}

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
            rec = {"images": image, "commands": label, "lap": lap,
                   "recovery": recover_left > 0, "visible": len(ren.visible_gates(st.pos_ned, st.quat_wxyz)),
                   "pose": np.concatenate([st.pos_ned, st.quat_wxyz]).astype(np.float32)}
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
    from models.navigation import load_model
    from sim_bridge.expert import LABEL_HIGH, LABEL_LOW
    model = load_model(cfg.driver)
    return lambda image: np.clip(model.predict(image).mean, LABEL_LOW, LABEL_HIGH)


DAGGER = "control_dagger"      # + round: DAgger flights beside "control": states the policy visits, expert labels


def control_chunk(cfg: ControlData, seed: int, index: int, n: int) -> dict[str, np.ndarray]:
    stream = [seed, index, cfg.round] if cfg.driver else [seed, index]  # each DAgger round draws other tracks
    rec = fly(cfg, np.random.default_rng(stream), n)
    arrays = {k: np.asarray(v[:n]) for k, v in rec.items()}
    lap_base = index * 10_000 + 5_000_000 * cfg.round                   # lap ids unique across chunks and folders
    arrays["lap"] = arrays["lap"].astype(np.int64) + lap_base
    return arrays


def load_control(data_dir: str | Path) -> dict[str, np.ndarray]:
    """D_c for training: the expert's flights, plus the DAgger flights when they exist."""
    d = load_chunks(Path(data_dir) / "control")
    for folder in sorted(Path(data_dir).glob(DAGGER + "*")):
        extra = load_chunks(folder)
        d = {k: np.concatenate([d[k], extra[k]]) for k in d}
    return d


def generate_control(data_dir: str | Path = DEFAULT_DIR, cfg: ControlData = ControlData(), seed: int = 0,
                     progress: bool = True) -> Path:
    """D_c in data_dir/control; with a driver in cfg, that round's DAgger flights in control_dagger<round>."""
    if cfg.driver and cfg.round < 1:
        raise ValueError(f"a DAgger round must be >= 1, got {cfg.round}")
    folder = Path(data_dir) / (f"{DAGGER}{cfg.round}" if cfg.driver else "control")
    _check_meta(folder, {"kind": "control", "seed": seed, **asdict(cfg)})
    chunks = math.ceil(cfg.count / cfg.chunk)
    for i in tqdm(range(chunks), desc=f"D_c {folder.name} chunks", disable=not progress):
        path = folder / f"chunk_{i:05d}.npz"
        if not path.is_file():
            _save_npz(path, **control_chunk(cfg, seed, i, min(cfg.chunk, cfg.count - i * cfg.chunk)))
    return folder


def generate_subsets(data_dir: str | Path = DEFAULT_DIR, cfg: ControlData = ControlData(), seed: int = 0,
                     size: int = SUBSET_SIZE, progress: bool = True, max_frames: int = 200_000) -> Path:
    """Validation sub-sets from separate flights (seed stream [seed, 'subsets']), more pushes, 1 in 5 frames."""
    folder = Path(data_dir) / "subsets"
    if all((folder / f"{n}.npz").is_file() for n in ("one", "none", "several")):
        return folder
    folder.mkdir(parents=True, exist_ok=True)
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
