"""models.datasets.load_control: which frames of D_c and of the DAgger rounds reach the control training."""
import numpy as np
import pytest

from models import datasets


def _chunk(folder, visible, first_lap):
    folder.mkdir(parents=True)
    n = len(visible)
    np.savez(folder / "chunk_00000.npz", images=np.zeros((n, 64, 64, 3), np.uint8),
             commands=np.tile(np.float32([2.0, 0.5, 0.0, 0.3]), (n, 1)), lap=np.arange(first_lap, first_lap + n),
             recovery=np.zeros(n, bool), visible=np.asarray(visible), pose=np.zeros((n, 7), np.float32))


def test_dagger_frames_without_a_gate_are_left_out_and_the_experts_own_stay(tmp_path):
    _chunk(tmp_path / "control", [0, 1, 2], 0)
    _chunk(tmp_path / f"{datasets.DAGGER}1", [2, 0, 1, 0], 10)
    d = datasets.load_control(tmp_path)
    assert d["lap"].tolist() == [0, 1, 2, 10, 12]           # D_c whole, then round 1's frames with a gate
    assert d["visible"].tolist() == [0, 1, 2, 2, 1]
    assert all(len(v) == 5 for v in d.values())
    everything = datasets.load_control(tmp_path, dagger_without_gate=True)
    assert everything["lap"].tolist() == [0, 1, 2, 10, 11, 12, 13]


def test_without_d_c_the_error_names_the_folder_and_the_command(tmp_path):
    with pytest.raises(FileNotFoundError, match="control: no data chunks.*models generate"):
        datasets.load_control(tmp_path)
