"""The real EuRoC snippet in ``../shared/realdata/`` (real images, IMU and ground truth of V1_01,
almost still): reading it, and the VIO's static real start (README of that folder)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from data_gen.euroc import read_euroc
from kltnet_jax.cli import main

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"
MICRO = REALDATA / "euroc_V1_01_easy_micro"

pytestmark = [
    pytest.mark.skipif(not MICRO.is_dir(), reason=f"{MICRO} is not here (the project's shared/ folder)"),
    pytest.mark.xdist_group("realdata_vio"),
]


def _yaml(path: Path) -> dict:
    return yaml.safe_load(path.read_text().replace("%YAML:1.0", ""))


def test_reading_the_real_snippet_gives_its_calibration_and_counts():
    seq = read_euroc(MICRO)
    cam = _yaml(MICRO / "mav0/cam0/sensor.yaml")
    imu = _yaml(MICRO / "mav0/imu0/sensor.yaml")
    fu, fv, cu, cv = cam["intrinsics"]
    np.testing.assert_array_equal(seq.K, [[fu, 0, cu], [0, fv, cv], [0, 0, 1]])
    assert seq.distortion_model == "radtan"
    np.testing.assert_array_equal(seq.distortion, cam["distortion_coefficients"])
    T_BS_cam = np.array(cam["T_BS"]["data"], float).reshape(4, 4)
    T_BS_imu = np.array(imu["T_BS"]["data"], float).reshape(4, 4)
    np.testing.assert_allclose(seq.T_imu_cam, np.linalg.inv(T_BS_imu) @ T_BS_cam, atol=1e-15)
    assert seq.calib.resolution == (752, 480)
    assert seq.calib.gyro_noise_density == imu["gyroscope_noise_density"]
    assert seq.calib.accel_random_walk == imu["accelerometer_random_walk"]
    # Counts from the folder's README: 95 frames, 1,141 IMU rows; the original ground truth is
    # pose-only (8 columns), 933 rows at 200 Hz from 1.04 s after the first frame.
    assert len(seq) == 95 and seq.cam_t_ns[0] == 1403715273262142976 and seq.cam_t_ns[-1] == 1403715277962142976
    assert len(seq.imu_t_ns) == 1141
    assert len(seq.gt_t_ns) == 933 and not seq.has_full_state
    assert abs((seq.gt_t_ns[0] - seq.cam_t_ns[0]) * 1e-9 - 1.04) < 0.01
    frame = seq.frame(0)
    assert frame.shape == (480, 752) and frame.dtype == np.uint8
    refined = read_euroc(MICRO, MICRO / "mav0/state_groundtruth_estimate0_openvins_refined/data.csv")
    assert refined.has_full_state and refined.gt_t_ns[0] == seq.cam_t_ns[0]


def _vio(tmp_path: Path, tracker: str, *extra: str) -> tuple[dict, Path]:
    out = tmp_path / tracker
    main(["vio", str(MICRO), "--tracker", tracker, "--out", str(out), *extra])
    return json.loads((out / "metrics.json").read_text()), out


@pytest.fixture(scope="module")
def static_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("realvio")
    return {t: _vio(tmp, t) for t in ("klt", "kltnet")}


def test_a_still_real_camera_holds_still(static_runs):
    """Measured (SE(3)-aligned keyframe ATE over the 3.7 s the original ground truth covers):
    4.1 mm with KLT, 3.8 mm with KLTNet, where the IMU alone (zero-initialised biases) is off by
    2.6 m and the run without low-parallax landmarks by 11 mm."""
    klt, net = static_runs["klt"][0], static_runs["kltnet"][0]
    for m in (klt, net):
        assert m["landmarks"] > 20 and m["low_parallax_landmarks"] > 0 and m["projection_factors"] > 500
        assert m["warnings"] == []
        assert "biases zero" in m["initialisation"]
    assert klt["keyframes"]["ate_se3_rmse_m"] < 0.005, klt["keyframes"]
    assert net["keyframes"]["ate_se3_rmse_m"] < 0.0045, net["keyframes"]
    assert net["keyframes"]["ate_se3_rmse_m"] <= klt["keyframes"]["ate_se3_rmse_m"] + 0.001


def test_tum_files_are_in_the_sensor_clock(static_runs):
    """evo matches every estimate stamp with the dataset's own ground truth, read by evo from the
    csv (not from the files this project wrote)."""
    from evo.core import sync
    from evo.tools import file_interface

    _, out = static_runs["klt"]
    ref = file_interface.read_euroc_csv_trajectory(str(MICRO / "mav0/state_groundtruth_estimate0/data.csv"))
    for name in ("estimate.tum", "estimate_frames.tum", "groundtruth.tum"):
        est = file_interface.read_tum_trajectory_file(str(out / name))
        n = est.num_poses
        assert est.timestamps[0] > 1.4e9, name
        r, e = sync.associate_trajectories(ref, est, max_diff=0.005)
        assert e.num_poses == n, (name, e.num_poses, n)


def test_a_run_without_visual_factors_warns(tmp_path, capsys):
    m, out = _vio(tmp_path, "klt", "--vio.no-visual-factors", "--max-frames", "40")
    assert m["landmarks"] == 0 and len(m["warnings"]) == 1 and "IMU alone" in m["warnings"][0]
    assert "warning:" in capsys.readouterr().err
    assert "Warning" in (out / "metrics.md").read_text()
