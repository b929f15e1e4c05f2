"""Reading the data sets D_p, D_c and the validation sub-sets that experiments/datagen.py writes.

Layout under the data dir (default ./data, never committed):
  perception/chunk_NNNNN.npz  images [n,64,64,3] uint8, gate [n,4] (r m, theta, psi, phi_rel rad), pose [n,7]
  perception_flight/          the same from the expert's D_c-style flights: gate = the pose of the gate it flies to
  control/chunk_NNNNN.npz     images, commands [n,4] (body vx, vy, vz m/s, yaw_rate rad/s), lap [n], recovery [n],
                              visible [n] (gates in view), pose [n,7] (pos NED, quat wxyz)
  control_dagger<N>/          the same for DAgger round N (a model flies, the expert labels)
  subsets/{one,none,several}.npz   labelled frames with exactly one / no / several gates in view
"""
from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

DEFAULT_DIR = Path("data")
SUBSETS = ("one", "none", "several")

FLIGHT_PERCEPTION = "perception_flight"     # D_p's flight part: frames of the expert's flights, next gate's pose
DAGGER = "control_dagger"      # + round: DAgger flights beside "control": states the policy visits, expert labels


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
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:        # damaged, or cut short
            raise ValueError(f"{f}: unreadable data chunk ({e}); delete it and generate again") from None
    return {k: np.concatenate(v) for k, v in parts.items()}


def load_subsets(data_dir: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for name in SUBSETS:
        f = Path(data_dir) / "subsets" / f"{name}.npz"
        if f.is_file():
            with np.load(f) as z:
                out[name] = (z["images"], z["commands"])
    return out


def load_control(data_dir: str | Path, dagger_without_gate: bool = False) -> dict[str, np.ndarray]:
    """D_c for training: the expert's flights, plus the DAgger flights when they exist.

    A DAgger frame with no gate in view is left out unless ``dagger_without_gate``: the expert's label there turns
    toward a gate the frame does not show (left or right, wherever the learned driver left it), so a policy that
    sees one frame learns their average, a weak turn (README "Training recipe", H: more gates, fewer crashes).
    The expert's own such frames stay: it meets them just after a gate, turning on toward the next."""
    d = load_chunks(Path(data_dir) / "control")
    for folder in sorted(Path(data_dir).glob(DAGGER + "*")):
        extra = load_chunks(folder)
        if not dagger_without_gate:
            extra = {k: v[extra["visible"] > 0] for k, v in extra.items()}
        d = {k: np.concatenate([d[k], extra[k]]) for k in d}
    return d
