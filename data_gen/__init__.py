"""Synthetic RGB-D + pose sequences and ground-truth tracks / flow from depth + pose.

Conventions (DESIGN.md): pixel centres at integer ``(x, y)`` = (column, row); camera x right,
y down, z forward; ``T_world_cam`` camera-to-world; z-depth metres float32 (0 = invalid).

Typical use::

    import data_gen as dg
    cfg = dg.preset("train", sequences=4)
    seq = dg.generate_sequence(cfg.sequence, seed=0)        # Sequence: frames, depth, K, T_world_cam
    tracks = dg.compute_tracks(seq, cfg.tracks)             # Tracks: (T, P, 2), visible, parallax
    flow, valid = dg.sequence_flow(seq, 0)                  # frame 0 -> 1, full-resolution pixels
    dg.write_dataset("out/", cfg)                           # or: python -m data_gen --out out/ ...
    ds = dg.Dataset("out/"); ds.flow_pair(0); ds.tracks(0)
    for pair in dg.flow_pairs(ds, dg.select_pairs(ds.num_flow_pairs, 60)): ...  # FlowPair

Visual-inertial sequences (a simulated IMU on a C2 spline trajectory) in the EuRoC ASL layout::

    cfg = dg.preset("vio", frames=100)
    dg.write_euroc_sequence("out/seq", cfg, seed=0)          # or: python -m data_gen ... --format euroc
    eu = dg.read_euroc("out/seq")                           # also real EuRoC / TUM-VI sequences
    eu.imu_t_ns, eu.gyro, eu.accel, eu.gt_T_world_imu, eu.calib.T_imu_cam, eu.frame(0)
"""

from .camera_path import CameraPath as CameraPath
from .camera_path import intrinsics_for as intrinsics_for
from .camera_path import random_path as random_path
from .config import CameraConfig as CameraConfig
from .config import DatasetConfig as DatasetConfig
from .config import ImuConfig as ImuConfig
from .config import PhotometricConfig as PhotometricConfig
from .config import RenderConfig as RenderConfig
from .config import SceneConfig as SceneConfig
from .config import SensorConfig as SensorConfig
from .config import SequenceConfig as SequenceConfig
from .config import TrackConfig as TrackConfig
from .config import config_from_dict as config_from_dict
from .distortion import distort_points as distort_points
from .distortion import undistort_points as undistort_points
from .euroc import EurocCalibration as EurocCalibration
from .euroc import EurocError as EurocError
from .euroc import EurocSequence as EurocSequence
from .euroc import load_extras as load_euroc_extras  # noqa: F401 (re-exported under a longer name)
from .euroc import read_euroc as read_euroc
from .euroc_write import write_euroc as write_euroc
from .euroc_write import write_euroc_dataset as write_euroc_dataset
from .euroc_write import write_euroc_sequence as write_euroc_sequence
from .flow_pairs import flow_pairs as flow_pairs
from .flow_pairs import motorcycle_pair as motorcycle_pair
from .flow_pairs import select_pairs as select_pairs
from .gt import FrontEndOutput as FrontEndOutput
from .gt import GroundTruthFrontEnd as GroundTruthFrontEnd
from .gt import Tracks as Tracks
from .gt import compute_tracks as compute_tracks
from .gt import detect_features as detect_features
from .gt import gt_flow as gt_flow
from .gt import sequence_flow as sequence_flow
from .gt import track_points as track_points
from .gt import visible_in as visible_in
from .imu import ImuData as ImuData
from .imu import simulate_imu as simulate_imu
from .presets import PRESETS as PRESETS
from .presets import preset as preset
from .readers import read_replica as read_replica
from .readers import read_tartanair as read_tartanair
from .readers import tartanair_pose_to_T_world_cam as tartanair_pose_to_T_world_cam
from .render import Renderer as Renderer
from .scene import Scene as Scene
from .scene import build_scene as build_scene
from .scene import merge_scenes as merge_scenes
from .scene import single_quad_scene as single_quad_scene
from .sequence import Sequence as Sequence
from .sequence import generate_motion as generate_motion
from .sequence import generate_sequence as generate_sequence
from .sequence import render_sequence as render_sequence
from .storage import Dataset as Dataset
from .storage import DatasetError as DatasetError
from .storage import FlowPair as FlowPair
from .storage import load_sequence as load_sequence
from .storage import load_tracks as load_tracks
from .storage import verify_dataset as verify_dataset
from .storage import write_dataset as write_dataset
from .trajectory import RigTrajectory as RigTrajectory
from .trajectory import rig_trajectory as rig_trajectory
from .visual_inertial import VISequence as VISequence
from .visual_inertial import generate_vi_sequence as generate_vi_sequence
from .visual_inertial import resimulate_imu as resimulate_imu
