"""The EuRoC ASL layout: synthetic round trip, hand-written EuRoC / TUM-VI fixtures, clear errors."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from data_gen import storage
from data_gen.__main__ import main as cli_main
from data_gen.config import ImuConfig
from data_gen.distortion import distort_points
from data_gen.euroc import EurocError, load_extras, read_euroc
from data_gen.euroc_write import write_euroc_sequence
from data_gen.gt import compute_tracks
from data_gen.presets import preset
from data_gen.readers import quaternion_to_rotation
from data_gen.visual_inertial import generate_vi_sequence

W, H = 64, 48


def _cfg(frames: int = 5):
    return preset("vio", frames=frames, width=W, height=H)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """One written sequence, plus the same scene with another IMU noise seed (rendered here, in the
    same JAX context, so the renderer compiles once)."""
    root = tmp_path_factory.mktemp("euroc") / "seq"
    vi = write_euroc_sequence(root, _cfg(), seed=3)
    return root, vi, generate_vi_sequence(_cfg().sequence, 3, noise_seed=1)


def test_round_trip_is_exact(synthetic):
    root, vi, _ = synthetic
    eu = read_euroc(root)
    assert eu.cam_t_ns.dtype == np.int64 and eu.imu_t_ns.dtype == np.int64
    np.testing.assert_array_equal(eu.cam_t_ns, vi.cam_t_ns)
    np.testing.assert_array_equal(eu.imu_t_ns, vi.imu.t_ns)
    assert eu.cam_t_ns[1] - eu.cam_t_ns[0] == 50_000_000 and eu.imu_t_ns[1] - eu.imu_t_ns[0] == 5_000_000
    np.testing.assert_array_equal(eu.gyro, vi.imu.gyro)
    np.testing.assert_array_equal(eu.accel, vi.imu.accel)
    np.testing.assert_array_equal(eu.gt_t_ns, vi.imu.t_ns)
    np.testing.assert_allclose(eu.gt_T_world_imu, vi.T_world_imu, rtol=0, atol=1e-14)  # via a quaternion
    np.testing.assert_array_equal(eu.gt_v_world, vi.v_world)
    np.testing.assert_array_equal(eu.gt_bias_gyro, vi.imu.bias_gyro)
    np.testing.assert_array_equal(eu.gt_bias_accel, vi.imu.bias_accel)
    np.testing.assert_array_equal(eu.K, vi.sequence.K)
    np.testing.assert_array_equal(eu.T_imu_cam, vi.T_imu_cam)
    assert eu.distortion_model == "radtan" and not eu.distortion.any()
    c, cfg = eu.calib, vi.imu_config
    assert (c.gyro_noise_density, c.gyro_random_walk, c.accel_noise_density, c.accel_random_walk) == (
        cfg.gyro_noise_density,
        cfg.gyro_random_walk,
        cfg.accel_noise_density,
        cfg.accel_random_walk,
    )
    assert c.resolution == (W, H) and c.camera_rate_hz == 20.0 and c.imu_rate_hz == 200.0
    np.testing.assert_array_equal(eu.frames(), vi.sequence.frames)
    seq, tracks = load_extras(eu)
    np.testing.assert_array_equal(seq.depth, vi.sequence.depth)
    np.testing.assert_array_equal(seq.T_world_cam, vi.sequence.T_world_cam)
    expected = compute_tracks(vi.sequence, _cfg().tracks)
    np.testing.assert_array_equal(tracks.tracks, expected.tracks)
    np.testing.assert_array_equal(tracks.visible, expected.visible)
    assert json.loads((root / "sequence.json").read_text())["frames"] == 5
    # An outside reader agrees on the ground truth (evo: timestamps in seconds, quaternion w first).
    from evo.tools import file_interface

    traj = file_interface.read_euroc_csv_trajectory(str(root / "mav0/state_groundtruth_estimate0/data.csv"))
    np.testing.assert_allclose(traj.positions_xyz, vi.T_world_imu[:, :3, 3], rtol=0, atol=1e-12)


def test_frames_depth_and_imu_describe_one_motion(synthetic):
    """Every 10th IMU sample is at a frame time; the rendered camera pose is the IMU pose times T_imu_cam."""
    _, vi, _ = synthetic
    np.testing.assert_array_equal(vi.imu.t_ns[::10], vi.cam_t_ns)
    np.testing.assert_allclose(vi.sequence.T_world_cam, vi.T_world_imu[::10] @ vi.T_imu_cam, rtol=0, atol=1e-12)
    assert not np.allclose(vi.T_imu_cam, np.eye(4))


def test_noise_seed_redraws_the_imu_and_keeps_the_images(synthetic):
    _, vi, other = synthetic
    np.testing.assert_array_equal(other.sequence.frames, vi.sequence.frames)
    np.testing.assert_array_equal(other.T_world_imu, vi.T_world_imu)
    assert not np.allclose(other.imu.gyro, vi.imu.gyro) and not np.allclose(other.imu.bias_accel, vi.imu.bias_accel)


def test_cli_writes_resumes_and_verifies_euroc(tmp_path):
    args = [
        "--out",
        str(tmp_path),
        "--preset",
        "debug",
        "--sequences",
        "2",
        "--frames",
        "3",
        "--width",
        str(W),
        "--height",
        str(H),
        "--format",
        "euroc",
    ]
    assert cli_main(args) == 0
    assert storage.verify_dataset(tmp_path) == []
    man = json.loads((tmp_path / "manifest.json").read_text())
    assert man["layout"] == "euroc" and man["config"]["sequence"]["imu"]["rate_hz"] == 200.0  # default IMU added
    eu = read_euroc(tmp_path / "seq_00001")
    assert len(eu) == 3 and eu.frame(0).shape == (H, W, 3) and eu.frame(0, gray=True).shape == (H, W)
    mtime = (tmp_path / "seq_00000/mav0/imu0/data.csv").stat().st_mtime_ns
    assert cli_main(args) == 0  # finished sequences are skipped
    assert (tmp_path / "seq_00000/mav0/imu0/data.csv").stat().st_mtime_ns == mtime
    victim = tmp_path / "seq_00001/mav0/imu0/data.csv"
    victim.write_bytes(victim.read_bytes()[:-30])
    assert any(str(victim) in p for p in storage.verify_dataset(tmp_path))
    with pytest.raises(storage.DatasetError, match="layout"):
        storage.Dataset(tmp_path)
    same = preset("debug", sequences=2, frames=3, width=W, height=H)
    same = dataclasses.replace(same, sequence=dataclasses.replace(same.sequence, imu=ImuConfig()))
    with pytest.raises(storage.DatasetError, match="layout 'euroc'"):
        storage.write_dataset(tmp_path, same)  # the same config in the native layout is refused


# ---------------------------------------------------------------------------------------------
# Hand-written fixtures in the real formats (values in the style of EuRoC V1_01_easy and TUM-VI).

EUROC_CAM_YAML = """# General sensor definitions.
sensor_type: camera
comment: VI-Sensor cam0 (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]

# Camera specific definitions.
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"""

EUROC_IMU_YAML = """#Default imu sensor yaml file
sensor_type: imu
comment: VI-Sensor IMU (ADIS16448)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [1.0, 0.0, 0.0, 0.0,
         0.0, 1.0, 0.0, 0.0,
         0.0, 0.0, 1.0, 0.0,
         0.0, 0.0, 0.0, 1.0]
rate_hz: 200

# inertial sensor noise model parameters (static)
gyroscope_noise_density: 1.6968e-04     # [ rad / s / sqrt(Hz) ]   ( gyro "white noise" )
gyroscope_random_walk: 1.9393e-05       # [ rad / s^2 / sqrt(Hz) ] ( gyro bias diffusion )
accelerometer_noise_density: 2.0000e-3  # [ m / s^2 / sqrt(Hz) ]   ( accel "white noise" )
accelerometer_random_walk: 3.0000e-3    # [ m / s^3 / sqrt(Hz) ].  ( accel bias diffusion )
"""

CAM_T = [1403715273262142976, 1403715273312143104, 1403715273362142976]
# IMU periods in the real files wobble by tens of nanoseconds around 5 ms.
IMU_T = [1403715273262142976 + 5_000_000 * k + (64 if k % 3 == 1 else 0) for k in range(21)]
GT_ROW = (
    "0.878612,2.142470,0.947262,0.060514,-0.828459,-0.058956,-0.553641,0.009474,-0.014009,-0.002145,"
    "-0.002229,0.020700,0.076350,-0.012492,0.547666,0.069073"
)
GT_HEADER = (
    "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
    "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], "
    "b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]"
)
IMU_HEADER = (
    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
)


def _imu_row(k: int) -> str:
    gyro = f"-0.099134701513277898,0.14730578886832138,{0.0272 + 0.001 * k!r}"
    return f"{IMU_T[k]},{gyro},8.1476917083333333,-0.37592158333333331,-2.4026292499999999"


def _write_euroc_fixture(root: Path, cam_yaml: str = EUROC_CAM_YAML) -> Path:
    mav0 = root / "mav0"
    (mav0 / "cam0" / "data").mkdir(parents=True)
    for t in CAM_T:
        cv2.imwrite(str(mav0 / "cam0" / "data" / f"{t}.png"), np.full((480, 752), 90, np.uint8))
    (mav0 / "cam0" / "data.csv").write_text("#timestamp [ns],filename\n" + "".join(f"{t},{t}.png\n" for t in CAM_T))
    (mav0 / "cam0" / "sensor.yaml").write_text(cam_yaml)
    (mav0 / "imu0").mkdir()
    (mav0 / "imu0" / "data.csv").write_text(IMU_HEADER + "\n" + "".join(_imu_row(k) + "\n" for k in range(len(IMU_T))))
    (mav0 / "imu0" / "sensor.yaml").write_text(EUROC_IMU_YAML)
    (mav0 / "state_groundtruth_estimate0").mkdir()
    (mav0 / "state_groundtruth_estimate0" / "data.csv").write_text(
        GT_HEADER + "\n" + "".join(f"{t},{GT_ROW}\n" for t in IMU_T[::5])
    )
    return root


def test_reads_a_euroc_sequence(tmp_path):
    eu = read_euroc(_write_euroc_fixture(tmp_path) / "mav0")  # mav0 itself works as well as its parent
    assert eu.root == tmp_path / "mav0" and len(eu) == 3 and eu.cam_t_ns[1] == 1403715273312143104
    np.testing.assert_array_equal(eu.imu_t_ns, IMU_T)
    assert eu.gyro.shape == (21, 3) and eu.accel[0, 0] == 8.1476917083333333 and eu.gyro[4, 2] == 0.0272 + 0.004
    np.testing.assert_array_equal(eu.K, [[458.654, 0, 367.215], [0, 457.296, 248.375], [0, 0, 1]])
    assert eu.distortion_model == "radtan" and eu.distortion[3] == 1.76187114e-05
    assert eu.calib.resolution == (752, 480) and eu.calib.gyro_noise_density == 1.6968e-04
    assert eu.calib.accel_random_walk == 3.0e-3 and eu.calib.imu_rate_hz == 200.0
    np.testing.assert_allclose(eu.T_imu_cam[0], [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975])
    assert eu.frame(2).shape == (480, 752) and eu.frame(2).dtype == np.uint8  # mono PNGs stay mono
    np.testing.assert_array_equal(eu.gt_t_ns, IMU_T[::5])
    q = [0.060514, -0.828459, -0.058956, -0.553641]  # w, x, y, z in the file
    np.testing.assert_allclose(eu.gt_T_world_imu[0, :3, :3], quaternion_to_rotation(np.array(q[1:] + q[:1])))
    np.testing.assert_allclose(eu.gt_T_world_imu[1, :3, 3], [0.878612, 2.142470, 0.947262])
    np.testing.assert_allclose(eu.gt_v_world[0], [0.009474, -0.014009, -0.002145])
    np.testing.assert_allclose(eu.gt_bias_accel[0], [-0.012492, 0.547666, 0.069073])
    # Undistorting points (not images) inverts the radial-tangential projection.
    x = np.random.default_rng(0).uniform(-0.6, 0.6, (50, 2))
    pix = distort_points(x, eu.K, eu.distortion, eu.distortion_model)
    assert np.abs(pix - (x @ eu.K[:2, :2].T + eu.K[:2, 2])).max() > 5  # the distortion is strong
    np.testing.assert_allclose(eu.calib.undistort(pix, normalized=True), x, atol=1e-10)
    np.testing.assert_allclose(eu.calib.undistort(pix), x @ eu.K[:2, :2].T + eu.K[:2, 2], atol=1e-7)
    with pytest.raises(EurocError, match="depth and GT tracks"):
        load_extras(eu)


TUMVI_CAM_YAML = """sensor_type: camera
comment: TUM-VI cam0 (512x512, 16-bit exposures exported as 8 bit)
T_BS:
  cols: 4
  rows: 4
  data: [-0.9995250378696743, 0.0075019185074052044, -0.02989013031643309, 0.045574835649698026,
         0.029615343885863205, -0.03439736061393144, -0.998969345370175, -0.071161801837997044,
         -0.008522328211654736, -0.9993800792498829, 0.03415885127385616, -0.044681254117144367,
         0.0, 0.0, 0.0, 1.0]
rate_hz: 20
resolution: [512, 512]
camera_model: pinhole
intrinsics: [190.97847715128717, 190.9733070521226, 254.93170605935475, 256.8974428996504]
distortion_model: equidistant
distortion_coefficients: [0.0034823894022493434, 0.0007150348452162257, -0.0020532361418706202, 0.00020293673591811182]
"""


def test_reads_a_tumvi_sequence_with_equidistant_distortion_and_mocap(tmp_path):
    root = _write_euroc_fixture(tmp_path, TUMVI_CAM_YAML)
    gt = root / "mav0" / "state_groundtruth_estimate0"
    (gt / "data.csv").unlink()
    gt.rmdir()
    (root / "mav0" / "mocap0").mkdir()
    (root / "mav0" / "mocap0" / "data.csv").write_text(
        "#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []\n"
        "1403715273262142976,0.8,2.1,0.9,1.0,0.0,0.0,0.0\n1403715273270476309,0.81,2.1,0.9,0.0,1.0,0.0,0.0\n"
    )
    # TUM-VI's "_16" exports hold 16-bit mono PNGs.
    raw = np.random.default_rng(2).integers(0, 65536, (6, 8), dtype=np.uint16)
    for t in CAM_T:
        cv2.imwrite(str(root / "mav0" / "cam0" / "data" / f"{t}.png"), raw)
    eu = read_euroc(root)
    np.testing.assert_array_equal(eu.frame(0), np.round(raw / 257.0).astype(np.uint8))
    assert eu.distortion_model == "equidistant" and eu.calib.resolution == (512, 512)
    np.testing.assert_allclose(eu.gt_T_world_imu[1, :3, :3], np.diag([1.0, -1.0, -1.0]))
    assert np.isnan(eu.gt_v_world).all() and np.isnan(eu.gt_bias_gyro).all()  # pose-only ground truth
    x = np.random.default_rng(1).uniform(-1.2, 1.2, (50, 2))  # up to ~60 degrees off-axis
    pix = distort_points(x, eu.K, eu.distortion, eu.distortion_model)
    np.testing.assert_allclose(eu.calib.undistort(pix, normalized=True), x, atol=1e-10)


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


BAD_INPUTS = {
    "missing imu0": (lambda m: shutil.rmtree(m / "imu0"), r"mav0/imu0: missing"),
    "non-monotonic imu": (
        lambda m: _edit(m / "imu0/data.csv", str(IMU_T[3]) + ",", str(IMU_T[1]) + ","),
        r"imu0/data.csv:5: timestamp 1403715273267143040 is not after",
    ),
    "non-monotonic camera": (
        lambda m: _edit(m / "cam0/data.csv", f"{CAM_T[2]},", f"{CAM_T[0]},"),
        r"cam0/data.csv:4: timestamp .* is not after",
    ),
    "camera rate": (
        lambda m: _edit(m / "cam0/sensor.yaml", "rate_hz: 20", "rate_hz: 30"),
        r"cam0/sensor.yaml:15: rate_hz 30 disagrees with .*cam0/data.csv: median timestamp spacing "
        r"50000000 ns \(20.000 Hz\)",
    ),
    "imu rate": (
        lambda m: _edit(m / "imu0/sensor.yaml", "rate_hz: 200", "rate_hz: 100"),
        r"imu0/sensor.yaml:\d+: rate_hz 100 disagrees",
    ),
    "short imu row": (
        lambda m: _edit(m / "imu0/data.csv", ",-0.37592158333333331,-2.4026292499999999\n", "\n"),
        r"imu0/data.csv:2: expected 7 columns .*, got 5",
    ),
    "header without columns": (
        lambda m: _edit(m / "imu0/data.csv", ",a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]", ""),
        r"imu0/data.csv:1: header has 5 columns, expected 7: missing a_RS_S_y",
    ),
    "short ground truth": (
        lambda m: _edit(m / "state_groundtruth_estimate0/data.csv", ",0.069073\n", "\n"),
        r"state_groundtruth_estimate0/data.csv:2: expected 17 columns",
    ),
    "not a number": (
        lambda m: _edit(m / "imu0/data.csv", "8.1476917083333333", "8.14x"),
        r"imu0/data.csv:2: '8.14x' is not a number",
    ),
    "missing image": (
        lambda m: (m / f"cam0/data/{CAM_T[1]}.png").unlink(),
        rf"cam0/data.csv:3: image .*{CAM_T[1]}.png is missing",
    ),
    "missing key": (
        lambda m: _edit(m / "cam0/sensor.yaml", "intrinsics:", "intrinsix:"),
        r"cam0/sensor.yaml: missing key 'intrinsics'",
    ),
    "fisheye camera model": (
        lambda m: _edit(m / "cam0/sensor.yaml", "camera_model: pinhole", "camera_model: omni"),
        r"cam0/sensor.yaml:17: camera_model 'omni' is not supported",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_names_the_file_and_line(tmp_path, case):
    mutate, message = BAD_INPUTS[case]
    mutate(_write_euroc_fixture(tmp_path) / "mav0")
    with pytest.raises(EurocError, match=message):
        read_euroc(tmp_path)
