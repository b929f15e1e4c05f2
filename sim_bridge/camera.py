"""OpenCV pinhole renderer of the front camera: sky, textured ground and the gates of a track.

Camera: at the body origin looking along body +x; camera x right = body y, camera y down = body z,
camera z forward = body x. Square pixels, focal length f = (W / 2) / tan(hfov / 2), principal point at the
image centre ((W - 1) / 2, (H - 1) / 2) in OpenCV's convention (pixel centres on integers), so the
horizontal field of view spans the image edges exactly.

A frame is drawn in three layers: the ground texture (a fixed 16 m tile of 2 m checker + soft noise,
warped by the ground-plane homography and wrapped, so the plane is endless), the sky above the horizon
line (the pixels whose rays point up, so it follows roll and pitch), then each gate as a square ring (one
fillPoly of the outer and inner contours), far to near, so nearer gates occlude farther ones. Gate
contours are clipped against the near plane in 3D before projection, so a gate beside or behind the
camera never smears across the image. OpenCV fills the pixels within half a pixel of a polygon, so gate
edges are that much bolder than an exact pixel-centre rule would give.

Randomisation (for data generation; drawn from the renderer's seeded Generator, per frame in this order:
11 uniforms (sky colour 3, ground colours 6, brightness 1, blur sigma 1), G x 3 normals (gate colours),
then the noise):
ground and sky colours, brightness (scales every colour), per-gate colour jitter, blur (a box filter with
the variance of a Gaussian of that sigma: much cheaper at 640x480), additive Gaussian pixel noise (drawn
fresh each frame up to 160x120, by OpenCV's generator seeded with one integer draw; for larger images a
2H x 2W tile drawn at construction and cropped at a random offset, 2 draws, each frame). Without
randomisation a frame depends on the pose only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from companion import wire
from companion.missionfile import MissionError, Section
from sim_bridge.world import GATE_INNER_M, GATE_OUTER_M, Track, track_arrays

SKY_RGB = (140, 185, 235)
GROUND_RGB = ((95, 125, 65), (75, 105, 55))   # the two checker tones
GATE_RGB = (245, 110, 20)
NEAR_M = 0.05              # near clipping plane
TEXTURE_PX = 64            # ground tile side in texels
TEXTURE_M = 16.0           # ground tile side in metres (checker cells of 2 m)
MIN_SIZE = (16, 16)
MAX_SIZE = (1280, 960)
TEXTURE_SEED = 20240601    # the ground tile is the same for every renderer
_FRESH_NOISE_PX = 160 * 120    # up to this many pixels noise is drawn fresh each frame, above from a tile
_SHIFT = 4                 # fillPoly sub-pixel bits
_SQUARE = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
_GATE_LOCAL = np.concatenate([_SQUARE * (GATE_OUTER_M / 2), _SQUARE * (GATE_INNER_M / 2)])   # (8, 2) right, up
_R_BC = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])   # camera axes in body frame


@dataclass(frozen=True)
class Randomization:
    ground_colors: bool = True
    sky_colors: bool = True
    lighting: bool = True
    gate_jitter: bool = True
    blur: bool = True
    noise: bool = True
    per_frame: bool = True            # False: one look per renderer (drawn at construction); noise stays per frame
    brightness: tuple[float, float] = (0.6, 1.4)   # U[lo, hi) factor on every colour
    gate_jitter_std: float = 30.0     # per channel, 0..255 units
    blur_sigma_max: float = 1.0       # U[0, max) pixels at 64 px width, scaled with the width
    noise_std: float = 6.0            # 0..255 units

    def __post_init__(self):
        lo, hi = self.brightness
        if not (0 < lo <= hi <= 4):
            raise ValueError(f"randomization brightness must be 0 < lo <= hi <= 4, got {self.brightness}")
        for k in ("gate_jitter_std", "blur_sigma_max", "noise_std"):
            v = getattr(self, k)
            if not (math.isfinite(v) and 0 <= v <= 100):
                raise ValueError(f"randomization {k} must be in [0, 100], got {v}")


@dataclass(frozen=True)
class CameraConfig:
    width: int = 64
    height: int = 64
    hfov_deg: float = 90.0
    rate_hz: float = wire.CAMERA_RATE_HZ
    randomization: Randomization | None = None

    def __post_init__(self):
        for k, lo, hi in (("width", MIN_SIZE[0], MAX_SIZE[0]), ("height", MIN_SIZE[1], MAX_SIZE[1])):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= hi:
                raise ValueError(f"camera {k} must be an integer in [{lo}, {hi}], got {v!r}")
        if not (isinstance(self.hfov_deg, (int, float)) and 10.0 <= self.hfov_deg <= 170.0):
            raise ValueError(f"camera hfov_deg must be in [10, 170], got {self.hfov_deg!r}")
        lo, hi = wire.CAMERA_RATE_RANGE_HZ
        if not (isinstance(self.rate_hz, (int, float)) and lo <= self.rate_hz <= hi):
            raise ValueError(f"camera rate_hz must be in [{lo:g}, {hi:g}], got {self.rate_hz!r}")

    @property
    def focal_px(self) -> float:
        return (self.width / 2) / math.tan(math.radians(self.hfov_deg) / 2)


def camera_from_mission(section) -> CameraConfig:
    """A camera table {width, height, hfov_deg, rate_hz, [randomization]}; randomisation is off unless
    the sub-table is given with enabled = true."""
    s = Section(section.path, section.name, section.table,
                ("width", "height", "hfov_deg", "rate_hz", "randomization"))
    d = CameraConfig
    width = s.integer("width", d.width, MIN_SIZE[0], MAX_SIZE[0])
    height = s.integer("height", d.height, MIN_SIZE[1], MAX_SIZE[1])
    hfov = s.number("hfov_deg", d.hfov_deg, 10.0, 170.0)
    rate = s.number("rate_hz", d.rate_hz, *wire.CAMERA_RATE_RANGE_HZ)
    rnd = None
    if "randomization" in s.table:
        flags = ("ground_colors", "sky_colors", "lighting", "gate_jitter", "blur", "noise", "per_frame")
        r = s.sub("randomization", ("enabled", "brightness", "gate_jitter_std", "blur_sigma_max", "noise_std")
                  + flags)
        if r.boolean("enabled", False):
            kw = {k: r.boolean(k, True) for k in flags}
            b = r.numbers("brightness", [0.6, 1.4], 2)
            numbers = {"gate_jitter_std": r.number("gate_jitter_std", 30.0, 0.0, 100.0),
                       "blur_sigma_max": r.number("blur_sigma_max", 1.0, 0.0, 100.0),
                       "noise_std": r.number("noise_std", 6.0, 0.0, 100.0)}      # each names its own field
            try:
                rnd = Randomization(**kw, brightness=(b[0], b[1]), **numbers)
            except ValueError as e:
                raise MissionError(r.path, r.name, str(e)) from None
    return CameraConfig(width=width, height=height, hfov_deg=hfov, rate_hz=rate, randomization=rnd)


def camera_table(camera: CameraConfig) -> dict:
    """The camera table that ``camera_from_mission`` reads back into ``camera`` (missions made by programs)."""
    table = {"width": camera.width, "height": camera.height, "hfov_deg": camera.hfov_deg, "rate_hz": camera.rate_hz}
    r = camera.randomization
    if r is not None:
        table["randomization"] = {
            "enabled": True, "ground_colors": r.ground_colors, "sky_colors": r.sky_colors, "lighting": r.lighting,
            "gate_jitter": r.gate_jitter, "blur": r.blur, "noise": r.noise, "per_frame": r.per_frame,
            "brightness": list(r.brightness), "gate_jitter_std": r.gate_jitter_std,
            "blur_sigma_max": r.blur_sigma_max, "noise_std": r.noise_std}
    return table


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix (body -> NED) of a w, x, y, z quaternion (normalised here)."""
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _pose_inputs(pos_ned, quat_wxyz) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    try:
        p = np.asarray(pos_ned, dtype=float).ravel()
        q = np.asarray(quat_wxyz, dtype=float).ravel()
    except (TypeError, ValueError):
        raise ValueError(f"pos_ned and quat_wxyz must be numbers, got {pos_ned!r}, {quat_wxyz!r}") from None
    if p.shape != (3,) or not math.isfinite(p[0] + p[1] + p[2]):
        raise ValueError(f"pos_ned must be 3 finite numbers, got {pos_ned!r}")
    if q.shape != (4,):
        raise ValueError(f"quat_wxyz must be 4 finite numbers, got {quat_wxyz!r}")
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    n2 = w * w + x * x + y * y + z * z
    if not math.isfinite(n2):
        raise ValueError(f"quat_wxyz must be 4 finite numbers, got {quat_wxyz!r}")
    if n2 < 1e-12:
        raise ValueError(f"quat_wxyz must not be zero, got {quat_wxyz!r}")
    return p, (w, x, y, z)


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (k, 3) against z >= near."""
    return _clip_plane(poly, np.array([0.0, 0.0, 1.0]), -near)


def _clip_plane(poly: np.ndarray, n: np.ndarray, d: float) -> np.ndarray:
    """Keep the part of a convex polygon with n . p + d >= 0."""
    if len(poly) == 0:
        return poly
    s = poly @ n + d
    if np.all(s >= 0):
        return poly
    if np.all(s < 0):
        return poly[:0]
    out = []
    k = len(poly)
    for i in range(k):
        j = (i + 1) % k
        if s[i] >= 0:
            out.append(poly[i])
        if (s[i] >= 0) != (s[j] >= 0):
            t = s[i] / (s[i] - s[j])
            out.append(poly[i] + t * (poly[j] - poly[i]))
    return np.array(out)


def _sky_polygon(rect: list, side: list) -> list:
    """The part of the image rectangle where side <= 0 (rays above the horizon), as (u, v) vertices."""
    out = []
    for i in range(4):
        j = (i + 1) % 4
        si, sj = side[i], side[j]
        if si <= 0:
            out.append(rect[i])
        if (si <= 0) != (sj <= 0):
            t = si / (si - sj)
            out.append([rect[i][0] + t * (rect[j][0] - rect[i][0]), rect[i][1] + t * (rect[j][1] - rect[i][1])])
    return out


@lru_cache(maxsize=4)
def _ground_pattern(px: int) -> np.ndarray:
    """Seamless tile: 2 m checker plus blurred noise drawn at the base resolution, as 3-channel uint8 codes."""
    base = np.random.default_rng(TEXTURE_SEED).standard_normal((TEXTURE_PX, TEXTURE_PX)).astype(np.float32)
    noise = cv2.GaussianBlur(np.tile(base, (3, 3)), (0, 0), 1.0)
    if px != TEXTURE_PX:
        noise = cv2.resize(noise, (3 * px, 3 * px), interpolation=cv2.INTER_CUBIC)
    noise = noise[px:2 * px, px:2 * px]
    ii = np.arange(px) // (px * 2 // int(TEXTURE_M))
    checker = ((ii[:, None] + ii[None, :]) % 2).astype(np.float32)
    v = np.clip(0.8 * checker + 0.35 * noise, -0.5, 1.5)
    code = np.rint((v + 0.5) / 2.0 * 255).astype(np.uint8)
    out = cv2.merge([code, code, code])
    out.flags.writeable = False           # shared by every renderer of this size
    return out


_CODES = np.linspace(-0.5, 1.5, 256, dtype=np.float32)[:, None]


def _color_texture(pattern: np.ndarray, tones: np.ndarray) -> np.ndarray:
    """The pattern (uint8 codes of values in [-0.5, 1.5]) through a two-tone colour table."""
    lut = tones[0] + _CODES * (tones[1] - tones[0])
    np.maximum(lut, 0.0, out=lut)
    np.minimum(lut, 255.0, out=lut)           # (np.clip costs more than both on 768 numbers)
    return cv2.LUT(pattern, lut.astype(np.uint8)[None])


@lru_cache(maxsize=4)
def _base_texture(px: int) -> np.ndarray:
    out = _color_texture(_ground_pattern(px), np.array(GROUND_RGB, np.float32))
    out.flags.writeable = False
    return out


class Renderer:
    """Renders HxWx3 uint8 RGB frames of a track; deterministic for a given seed and call sequence."""

    def __init__(self, track: Track, config: CameraConfig = CameraConfig(), seed: int = 0):
        if not isinstance(track, Track):
            raise ValueError(f"track must be a Track, got {type(track).__name__}")
        if not isinstance(config, CameraConfig):
            raise ValueError(f"config must be a CameraConfig, got {type(config).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.config = config
        self.rng = np.random.default_rng(seed)
        w, h = config.width, config.height
        self.size = (w, h)
        f = config.focal_px
        self.K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
        self.K_inv = np.array([[1 / f, 0.0, -(w - 1) / 2 / f], [0.0, 1 / f, -(h - 1) / 2 / f], [0.0, 0.0, 1.0]])
        self._tan = ((w / 2) / f, (h / 2) / f)
        s = float(1 << _SHIFT)
        self._fk = (f * s, (w - 1) / 2 * s, (h - 1) / 2 * s)          # fixed-point projection
        self._kfix = np.array([[f * s, 0.0, 0.0], [0.0, f * s, 0.0], [self._fk[1], self._fk[2], 1.0]])
        th, tv = self._tan    # frustum planes as columns (a, b, c, d): a x + b y + c z + d >= 0 inside
        self._planes = np.array([[0.0, -1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, -1.0, 1.0],
                                 [1.0, th, th, tv, tv], [-NEAR_M, 0.0, 0.0, 0.0, 0.0]])
        self._rect = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
        self._rect_list = self._rect.tolist()
        # Ground pattern: 2 m checker plus soft noise, the same for every renderer (randomisation off means
        # the frame depends on the pose only; the colours are what randomisation changes).
        # Small images sample a coarse tile bilinearly; large ones a 4x finer tile with nearest-texel
        # sampling, which is 3-4x cheaper at 640x480 and looks the same at that size.
        big = w * h > 320 * 240
        self._tex_px = TEXTURE_PX * (4 if big else 1)
        self._interp = cv2.INTER_NEAREST if big else cv2.INTER_LINEAR
        self._pattern = _ground_pattern(self._tex_px)
        self._texture = _base_texture(self._tex_px)
        self._set_gates(track)
        self._look = self._base_look()
        rnd = config.randomization
        self._noise = None
        if rnd is not None:
            if rnd.noise and rnd.noise_std > 0 and w * h > _FRESH_NOISE_PX:
                n = np.rint(self.rng.normal(0.0, rnd.noise_std, (2 * h, 2 * w, 3)))
                self._noise = (np.clip(n, 0, 255).astype(np.uint8), np.clip(-n, 0, 255).astype(np.uint8))
            if not rnd.per_frame:
                self._look = self._draw_look()
        self.last_look = self._look      # colours of the last frame (e.g. to label data)

    def set_track(self, track: Track) -> None:
        """Draw another track from now on, with the same camera and random stream (cheaper than a new
        renderer when every frame has its own gates, as in D_p). A look fixed per renderer is drawn anew."""
        if not isinstance(track, Track):
            raise ValueError(f"track must be a Track, got {type(track).__name__}")
        self._set_gates(track)
        rnd = self.config.randomization
        self._look = self._draw_look() if rnd is not None and not rnd.per_frame else self._base_look()
        self.last_look = self._look

    def _set_gates(self, track: Track) -> None:
        self.track = track
        ta = track_arrays(track)          # gates: outer contour (4) then inner contour (4) in NED, (G, 8, 3)
        self._centers = ta.centers
        self._gate_pts = (ta.centers[:, None, :] + _GATE_LOCAL[None, :, 0:1] * ta.rights[:, None, :]
                          + _GATE_LOCAL[None, :, 1:2] * ta.ups[:, None, :])

    # --- geometry ---------------------------------------------------------------------------------

    def _cam(self, pos_ned, quat_wxyz) -> tuple[np.ndarray, np.ndarray]:
        p, q = _pose_inputs(pos_ned, quat_wxyz)
        return p, quat_to_matrix(q) @ _R_BC          # camera axes in NED (columns)

    def to_camera(self, points_ned, pos_ned, quat_wxyz) -> np.ndarray:
        """Points in the camera frame (x right, y down, z forward), shape (N, 3)."""
        p, r_nc = self._cam(pos_ned, quat_wxyz)
        pts = np.asarray(points_ned, dtype=float)
        if pts.ndim == 1:
            pts = pts[None, :]
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
            raise ValueError(f"points_ned must be an (N, 3) array of finite numbers, got shape {pts.shape}")
        return (pts - p) @ r_nc

    def project(self, points_ned, pos_ned, quat_wxyz) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) as (u, v) with pixel centres on integers, and depth (N,) along the optical axis;
        pixels are NaN where depth <= 0 (behind the camera)."""
        pc = self.to_camera(points_ned, pos_ned, quat_wxyz)
        z = pc[:, 2]
        front = z > 1e-9
        uv = np.full((len(pc), 2), np.nan)
        zf = z[front]
        uv[front, 0] = self.K[0, 0] * pc[front, 0] / zf + self.K[0, 2]
        uv[front, 1] = self.K[1, 1] * pc[front, 1] / zf + self.K[1, 2]
        return uv, z.copy()

    def _gate_contours(self, p: np.ndarray, r_nc: np.ndarray) -> list[tuple[int, list[np.ndarray]]]:
        """(gate, [outer, inner] fixed-point pixel contours) for every gate possibly in view, far to near."""
        if len(self._centers) == 0:
            return []
        pc = (self._gate_pts - p) @ r_nc                                     # (G, 8, 3)
        # cull gates whose outer corners all lie outside one frustum plane (x, y, z, 1) . plane < 0
        tests = pc[:, :4] @ self._planes[:3] + self._planes[3]              # (G, 4, 5)
        idx = np.flatnonzero(~(tests < 0).all(1).any(1))
        if len(idx) == 0:
            return []
        d = self._centers[idx] - p
        idx = idx[np.argsort(-(d * d).sum(1), kind="stable")]              # far to near
        # project every corner at once; contours that cross the near plane are redone after clipping
        sub = pc[idx]
        hom = sub @ self._kfix                                             # (k, 8, 3): u z, v z, z
        zs = sub[..., 2]
        pix = np.rint(hom[..., :2] / np.maximum(zs, NEAR_M)[..., None]).astype(np.int32)
        behind = (zs < NEAR_M).any(1)
        result = []
        for k, i in enumerate(idx):
            if not behind[k]:
                result.append((int(i), [pix[k, :4], pix[k, 4:]]))
                continue
            contours = []
            for q in (_clip_near(sub[k, :4], NEAR_M), _clip_near(sub[k, 4:], NEAR_M)):
                if len(q) >= 3:
                    uv = np.stack([self._fk[0] * q[:, 0] / q[:, 2] + self._fk[1],
                                   self._fk[0] * q[:, 1] / q[:, 2] + self._fk[2]], 1)
                    contours.append(np.rint(uv).astype(np.int32))
            if contours:
                result.append((int(i), contours))
        return result

    def visible_gates(self, pos_ned, quat_wxyz) -> list[int]:
        """Gates with any part of the frame or opening inside the image, in front of the camera."""
        p, r_nc = self._cam(pos_ned, quat_wxyz)
        if len(self._centers) == 0:
            return []
        pc = (self._gate_pts[:, :4] - p) @ r_nc                             # (G, 4, 3) outer corners
        side = pc @ self._planes[:3] + self._planes[3]                       # (G, 4, 5), > 0 inside a plane
        vis = []
        for i in np.flatnonzero(~(side < 0).all(1).any(1)):    # no frustum plane has all four corners outside
            if (side[i] > 0).all(1).any():                      # a corner in view: visible without clipping
                vis.append(int(i))
                continue
            poly = pc[i]
            for k in range(5):
                poly = _clip_plane(poly, self._planes[:3, k], self._planes[3, k])
                if len(poly) < 3:
                    break
            else:
                vis.append(int(i))
        return vis

    def gate_mask(self, pos_ned, quat_wxyz) -> np.ndarray:
        """HxW bool of gate-frame pixels (all gates, occlusion aside)."""
        p, r_nc = self._cam(pos_ned, quat_wxyz)
        w, h = self.size
        mask = np.zeros((h, w), np.uint8)
        for _, contours in self._gate_contours(p, r_nc):
            cv2.fillPoly(mask, contours, 255, cv2.LINE_8, _SHIFT)
        return mask > 0

    # --- looks ------------------------------------------------------------------------------------

    def _color_texture(self, tones: np.ndarray) -> np.ndarray:
        return _color_texture(self._pattern, tones)

    def _base_look(self) -> dict:
        g = len(self._centers)
        return {"sky": SKY_RGB, "texture": self._texture,
                "gates": [GATE_RGB] * g, "blur": 0.0}

    def _draw_look(self) -> dict:
        rnd, rng = self.config.randomization, self.rng
        g = len(self._centers)
        u = rng.random(11)                    # sky 3, ground 6, brightness 1, blur 1
        jitter = rng.standard_normal((g, 3)) * rnd.gate_jitter_std
        lo, hi = rnd.brightness
        k = lo + (hi - lo) * u[9] if rnd.lighting else 1.0
        sky = (40.0 + 215.0 * u[:3] if rnd.sky_colors else np.array(SKY_RGB, float)) * k
        ground = (10.0 + 190.0 * u[3:9].reshape(2, 3) if rnd.ground_colors else np.array(GROUND_RGB, float)) * k
        gates = (np.array(GATE_RGB, float) + (jitter if rnd.gate_jitter else 0.0)) * k
        texture = self._texture if k == 1.0 and not rnd.ground_colors else self._color_texture(
            ground.astype(np.float32))
        gates = np.broadcast_to(gates, (g, 3)).tolist()
        return {"sky": tuple(min(255.0, max(0.0, c)) for c in sky.tolist()), "texture": texture,
                "gates": [tuple(min(255.0, max(0.0, c)) for c in col) for col in gates],
                "blur": u[10] * rnd.blur_sigma_max * self.size[0] / 64 if rnd.blur else 0.0}

    # --- drawing ----------------------------------------------------------------------------------

    def render(self, pos_ned, quat_wxyz) -> np.ndarray:
        """One HxWx3 uint8 RGB frame from the camera at this body pose."""
        p, r_nc = self._cam(pos_ned, quat_wxyz)
        rnd = self.config.randomization
        look = self._draw_look() if rnd is not None and rnd.per_frame else self._look
        self.last_look = look
        w, h = self.size
        img = np.empty((h, w, 3), np.uint8)
        # Horizon: l . (u, v, 1) > 0 where the pixel's ray points down (at the ground).
        line = self.K_inv.T @ r_nc[2]
        side = self._rect @ line[:2] + line[2]
        if side.max() <= 0:
            cv2.rectangle(img, (0, 0), (w, h), look["sky"], -1)
        else:
            rows = (0, h)
            if side.min() <= 0:    # warp only the rows the ground can reach
                vs = [v for _, v in _sky_polygon(self._rect_list, (-side).tolist())]
                rows = (max(0, math.floor(min(vs)) - 1), min(h, math.ceil(max(vs)) + 2))
                if rows != (0, h):
                    cv2.rectangle(img, (0, 0), (w, h), look["sky"], -1)
            self._draw_ground(img, p, r_nc, look["texture"], rows)
            if side.min() <= 0:
                # OpenCV fills pixels within half a pixel of a polygon: move the edge up by as much, so
                # the sky covers exactly the pixels whose centres look above the horizon
                sky = _sky_polygon(self._rect_list, (side + 0.5 * math.hypot(line[0], line[1])).tolist())
                if len(sky) >= 3:
                    pts = np.rint(np.array(sky) * (1 << _SHIFT)).astype(np.int32)
                    cv2.fillPoly(img, [pts], look["sky"], cv2.LINE_8, _SHIFT)
        for i, contours in self._gate_contours(p, r_nc):
            cv2.fillPoly(img, contours, look["gates"][i], cv2.LINE_8, _SHIFT)
        if look["blur"] > 0.3:
            k = int(round(math.sqrt(12 * look["blur"] ** 2 + 1))) | 1     # box of the same variance
            img = cv2.blur(img, (k, k))
        if self._noise is not None:
            oy, ox = self.rng.integers(0, h), self.rng.integers(0, w)
            pos, neg = self._noise
            img = cv2.subtract(cv2.add(img, pos[oy:oy + h, ox:ox + w]), neg[oy:oy + h, ox:ox + w])
        elif rnd is not None and rnd.noise and rnd.noise_std > 0:
            cv2.setRNGSeed(int(self.rng.integers(0, 2**31)))    # OpenCV's generator: 3x numpy's speed here
            n = np.empty((h, w, 3), np.float32)
            cv2.randn(n, 0.0, (rnd.noise_std,) * 3)
            img = cv2.add(img, n, dtype=cv2.CV_8U)                 # rounds and saturates
        return img

    def _draw_ground(self, img: np.ndarray, p: np.ndarray, r_nc: np.ndarray, texture: np.ndarray,
                     rows: tuple[int, int] | None = None) -> None:
        s = TEXTURE_M / self._tex_px
        height = max(-p[2], 0.01)
        n0 = math.floor(p[0] / TEXTURE_M) * TEXTURE_M     # tile origin near the camera keeps numbers small
        e0 = math.floor(p[1] / TEXTURE_M) * TEXTURE_M
        # ground point (n0 + s * row, e0 + s * col, 0) minus the camera, as a map of (col, row, 1)
        m = np.array([[0.0, s, n0 - p[0]], [s, 0.0, e0 - p[1]], [0.0, 0.0, height]])
        hmg = self.K @ r_nc.T @ m
        v0, v1 = rows if rows is not None else (0, self.size[1])
        if v1 <= v0:
            return
        hmg[1] -= v0 * hmg[2]                             # the same map, for the band of rows v0..v1
        cv2.warpPerspective(texture, hmg, (self.size[0], v1 - v0), dst=img[v0:v1], flags=self._interp,
                            borderMode=cv2.BORDER_WRAP)
