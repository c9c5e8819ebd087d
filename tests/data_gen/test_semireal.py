"""Semi-real sequences: data_gen frames along the real V1_02 trajectory with its real IMU."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import data_gen as dg
from data_gen.euroc import read_euroc
from data_gen.semireal import EUROC_CAM0_T_BS, write_semireal_dataset
from data_gen.storage import DatasetError

SOURCE = Path(__file__).resolve().parents[2].parent / "shared" / "realdata" / "euroc_V1_02_medium_imu_gt_40s"

pytestmark = pytest.mark.skipif(not SOURCE.is_dir(), reason=f"{SOURCE} is not here (the project's shared/ folder)")


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("semireal")
    cfg = dg.preset("vio", sequences=1, frames=12, width=160, height=128)
    write_semireal_dataset(root, cfg, SOURCE, preset="vio")
    return root / "seq_00000"


def _rows(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines()[1:] if ln.strip()]


def test_the_imu_is_the_source_unchanged_over_the_span(written):
    src = _rows(SOURCE / "mav0/imu0/data.csv")
    out = _rows(written / "mav0/imu0/data.csv")
    i0 = src.index(out[0])
    assert src[i0 : i0 + len(out)] == out  # the same lines, in order, none skipped
    seq = read_euroc(written)
    raw = np.loadtxt(SOURCE / "mav0/imu0/data.csv", delimiter=",", comments="#")
    np.testing.assert_array_equal(seq.imu_t_ns, [int(ln.split(",")[0]) for ln in src[i0 : i0 + len(out)]])
    np.testing.assert_array_equal(seq.gyro, raw[i0 : i0 + len(out), 1:4])  # bit-identical float64
    np.testing.assert_array_equal(seq.accel, raw[i0 : i0 + len(out), 4:7])
    # It spans the frames with 0.1 s to spare on each side.
    assert seq.imu_t_ns[0] <= seq.cam_t_ns[0] - 95_000_000 and seq.imu_t_ns[-1] >= seq.cam_t_ns[-1] + 95_000_000


def test_rendered_poses_are_the_ground_truth_at_the_frame_stamps(written):
    seq = read_euroc(written)
    assert len(seq) == 12 and seq.has_full_state
    np.testing.assert_allclose(np.diff(seq.cam_t_ns), 50_000_000, atol=1_000)
    rows = np.searchsorted(seq.gt_t_ns, seq.cam_t_ns)
    np.testing.assert_array_equal(seq.gt_t_ns[rows], seq.cam_t_ns)  # each frame is a ground-truth row
    rendered, _ = dg.load_euroc_extras(seq)
    np.testing.assert_allclose(rendered.T_world_cam, seq.gt_T_world_imu[rows] @ EUROC_CAM0_T_BS, atol=1e-9)
    np.testing.assert_allclose(seq.T_imu_cam, EUROC_CAM0_T_BS, atol=1e-12)
    # The ground truth rows are the source's own.
    assert set(_rows(written / "mav0/state_groundtruth_estimate0/data.csv")) <= set(_rows(SOURCE / "mav0/gt0/data.csv"))
    # The frames see the room (valid depth everywhere).  GT tracks are computed from it, one row per
    # frame; in these first 0.6 s the vehicle hovers, below the 0.5 deg parallax GT tracks need.
    assert np.mean(rendered.depth > 0) > 0.95
    assert dg.load_euroc_extras(seq)[1].tracks.shape[0] == 12


def test_a_semireal_imu_cannot_be_resimulated(written):
    with pytest.raises(DatasetError, match="semi-real"):
        dg.resimulate_imu(written, 1)
