"""The rerun recording: written to an .rrd, read back with rerun's own reader (rerun.chunk.RrdReader)."""

from __future__ import annotations

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from kltnet_jax._track_result import TrackResult
from kltnet_jax.geometry import intrinsics, make_pose, rotation_from_axis_angle
from kltnet_jax.viz import recording as viz_rec

T, P, H, W = 5, 6, 48, 64
K = intrinsics(50.0, 50.0, (W - 1) / 2, (H - 1) / 2)


def _inputs(rng):
    frames = rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8)
    start = rng.uniform([10, 10], [W - 10, H - 10], (P, 2))
    gt = start[None] + np.arange(T)[:, None, None] * np.array([1.0, 0.5])
    pred = gt + rng.normal(0, 0.3, gt.shape)
    valid = np.ones((T, P), bool)
    valid[3:, 2] = False  # track 2 lost from frame 3 on
    weights = np.broadcast_to(np.eye(2), (T, P, 2, 2)).copy()
    tracks = TrackResult(pred.astype(np.float32), valid, weights.astype(np.float32))
    gt_visible = np.ones((T, P), bool)
    gt_visible[4, 5] = False
    centres = np.stack([np.array([0.1 * t, 0.0, 0.0]) for t in range(T)])
    T_world_cam = make_pose(rotation_from_axis_angle(rng.normal(0, 0.1, (T, 3))), centres)
    points = rng.normal(0, 1, (P, 3)) + np.array([0.0, 0.0, 4.0])
    return frames, tracks, gt, gt_visible, T_world_cam, points


def _rows(path, entity, column):
    """``{frame: list of values}`` of one component column of one entity."""
    out = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        if chunk.entity_path != entity:
            continue
        rb = chunk.to_record_batch()
        frames = rb.column("frame").to_pylist() if "frame" in rb.schema.names else [None] * rb.num_rows
        for f, v in zip(frames, rb.column(column).to_pylist()):
            out[f] = v
    return out


def test_full_recording_round_trip(tmp_path, rng):
    """Every layer of the layout (module docstring) is in the file, frame by frame."""
    frames, tracks, gt, gt_visible, T_world_cam, points = _inputs(rng)
    path = viz_rec.write_recording(
        tmp_path / "rec" / "seq.rrd",
        frames,
        tracks,
        gt=gt,
        gt_visible=gt_visible,
        K=K,
        T_world_cam=T_world_cam,
        points_world=points,
        name="kltnet",
        trail=3,
    )
    ents = viz_rec.logged_entities(path)
    expect = {
        "/kltnet/camera/image/rgb": "Image:buffer",
        "/kltnet/camera/image": "Pinhole:image_from_camera",
        "/kltnet/camera": "Transform3D:translation",
        "/kltnet/camera/image/tracks": "Points2D:positions",
        "/kltnet/camera/image/trails": "LineStrips2D:strips",
        "/kltnet/camera/image/weights": "LineStrips2D:strips",
        "/kltnet/camera/image/gt": "Points2D:positions",
        "/kltnet/camera/image/errors": "LineStrips2D:strips",
        "/kltnet/trajectory": "LineStrips3D:strips",
        "/kltnet/points": "Points3D:positions",
        "/kltnet/error/median_px": "Scalars:scalars",
    }
    for entity, component in expect.items():
        assert component in ents.get(entity, set()), (entity, sorted(ents))

    # Points: only valid tracks, shifted by rerun's half-pixel centre convention.
    pts = _rows(path, "/kltnet/camera/image/tracks", "Points2D:positions")
    assert sorted(pts) == list(range(T))
    for t in range(T):
        live = np.flatnonzero(tracks.valid[t])
        np.testing.assert_allclose(np.array(pts[t]), tracks.tracks[t, live] + 0.5, atol=1e-5)
    # Trails: a strip per valid track with >= 2 points; at most trail + 1 points long.
    trails = _rows(path, "/kltnet/camera/image/trails", "LineStrips2D:strips")
    assert trails[0] == [] and len(trails[1]) == P and len(trails[4]) == P - 1
    assert max(len(s) for s in trails[4]) == 4
    # Ellipses: a closed polygon per valid track; W = I draws a circle of radius ellipse_scale_px.
    ell = _rows(path, "/kltnet/camera/image/weights", "LineStrips2D:strips")
    poly = np.array(ell[0][0])
    np.testing.assert_allclose(poly[0], poly[-1], atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(poly - (tracks.tracks[0, 0] + 0.5), axis=1), 4.0, rtol=1e-5)
    # GT honours visibility; error segments need a valid prediction and a visible GT.
    assert len(_rows(path, "/kltnet/camera/image/gt", "Points2D:positions")[4]) == P - 1
    assert len(_rows(path, "/kltnet/camera/image/errors", "LineStrips2D:strips")[4]) == P - 2
    # Static 3-D content: the whole trajectory, every point; pinhole with the half-pixel shift.
    traj = _rows(path, "/kltnet/trajectory", "LineStrips3D:strips")[None]
    np.testing.assert_allclose(np.array(traj[0]), T_world_cam[:, :3, 3], atol=1e-6)
    assert len(_rows(path, "/kltnet/points", "Points3D:positions")[None]) == P
    # Camera poses: camera-to-world, rotation given row-major and stored column-major by rerun.
    rot = _rows(path, "/kltnet/camera", "Transform3D:mat3x3")
    np.testing.assert_allclose(np.array(rot[2]).reshape(3, 3).T, T_world_cam[2, :3, :3], atol=1e-6)
    K_rr = np.array(_rows(path, "/kltnet/camera/image", "Pinhole:image_from_camera")[None])
    # rerun stores the 3x3 column-major
    np.testing.assert_allclose(K_rr.reshape(3, 3).T[:2, 2], K[:2, 2] + 0.5, atol=1e-5)


def test_minimal_recording_has_only_2d_layers(tmp_path, rng):
    """No GT, no K, no poses: image, tracks, trails and ellipses only."""
    frames, tracks, *_ = _inputs(rng)
    path = viz_rec.write_recording(tmp_path / "min.rrd", frames[..., 0], tracks, name="run")
    assert set(viz_rec.logged_entities(path)) == {
        "/run/camera/image/rgb",
        "/run/camera/image/tracks",
        "/run/camera/image/trails",
        "/run/camera/image/weights",
    }


def test_all_tracks_lost_and_jpeg_frames(tmp_path, rng):
    """A frame with no valid track logs empty layers (nothing lingers); jpeg_quality encodes frames."""
    frames, tracks, gt, gt_visible, *_ = _inputs(rng)
    valid = tracks.valid.copy()
    valid[4] = False
    tracks = TrackResult(tracks.tracks, valid, tracks.weights)
    path = viz_rec.write_recording(tmp_path / "lost.rrd", frames, tracks, gt=gt, gt_visible=gt_visible, jpeg_quality=80)
    ents = viz_rec.logged_entities(path)
    assert "EncodedImage:blob" in ents["/kltnet/camera/image/rgb"]
    for entity, column in [
        ("tracks", "Points2D:positions"),
        ("trails", "LineStrips2D:strips"),
        ("weights", "LineStrips2D:strips"),
        ("errors", "LineStrips2D:strips"),
    ]:
        rows = _rows(path, f"/kltnet/camera/image/{entity}", column)
        assert rows[4] == [] and len(rows[3]) > 0, entity


def test_log_sequence_into_caller_recording(tmp_path, rng):
    """log_sequence writes into a recording the caller opened (two sequences, one file)."""
    frames, tracks, *_ = _inputs(rng)
    rec = viz_rec.new_recording(tmp_path / "two.rrd", application_id="kltnet_test")
    viz_rec.log_sequence(rec, frames, tracks, name="a")
    viz_rec.log_sequence(rec, frames, tracks, name="b")
    rec.flush()
    rec.disconnect()
    ents = viz_rec.logged_entities(tmp_path / "two.rrd")
    assert "/a/camera/image/rgb" in ents and "/b/camera/image/rgb" in ents
    assert RrdReader(str(tmp_path / "two.rrd")).recordings()[0].application_id == "kltnet_test"


def test_spawn_option_calls_viewer(tmp_path, rng, monkeypatch):
    """spawn=True hands the stream to rec.spawn() (stubbed: no viewer on CI)."""
    calls = []
    monkeypatch.setattr(rr.RecordingStream, "spawn", lambda self, **kw: calls.append(kw))
    frames, tracks, *_ = _inputs(rng)
    viz_rec.write_recording(tmp_path / "s.rrd", frames, tracks, spawn=True)
    assert len(calls) == 1 and (tmp_path / "s.rrd").stat().st_size > 0


def test_weight_ellipse_geometry():
    """{r : r^T W r = 1} drawn with semi-axes scale/sqrt(eigenvalue) along W's eigenvectors.

    W = R diag(4, 1) R^T with R a 30 degree rotation: the short semi-axis (scale/2) lies along
    R e_x, the long one (scale) along R e_y.  W = 0 draws the clipped circle.  With fx = 2 fy the
    pixel map is diag(4/3, 2/3): a unit W draws an ellipse of semi-axes (4/3, 2/3) * scale.
    """
    a = np.deg2rad(30.0)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    Wm = np.stack([R @ np.diag([4.0, 1.0]) @ R.T, np.zeros((2, 2)), np.eye(2)])
    c = np.array([[10.0, 20.0], [0.0, 0.0], [5.0, 5.0]])
    polys = viz_rec.weight_ellipses(c, Wm, scale_px=4.0, max_radius_px=40.0, vertices=360)
    d = polys[0] - c[0]
    along_x, along_y = d @ R[:, 0], d @ R[:, 1]
    np.testing.assert_allclose([np.abs(along_x).max(), np.abs(along_y).max()], [2.0, 4.0], rtol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(polys[1], axis=1), 40.0, rtol=1e-5)
    Ka = intrinsics(100.0, 50.0, 0.0, 0.0)
    d = viz_rec.weight_ellipses(c[2:], Wm[2:], K=Ka, scale_px=3.0, vertices=360)[0] - c[2]
    np.testing.assert_allclose(np.abs(d).max(axis=0), [4.0, 2.0], rtol=1e-3)


def test_track_colours_depend_on_id_only():
    """The colour of id 4 is the same whether 5 or 50 tracks are drawn; the first ids differ."""
    few, many = viz_rec.track_colors(np.arange(5)), viz_rec.track_colors(np.arange(50))
    np.testing.assert_array_equal(few, many[:5])
    assert len({tuple(c) for c in many[:12]}) == 12


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(frames=np.zeros((4, H, W, 3), np.uint8)), "frames"),
        (dict(gt=np.zeros((T, P, 2))), "together"),
        (dict(K=np.eye(2)), "K must"),
        (dict(T_world_cam=np.zeros((T, 3, 4))), "T_world_cam"),
    ],
)
def test_bad_inputs_raise(rng, kwargs, match):
    frames, tracks, *_ = _inputs(rng)
    frames = kwargs.pop("frames", frames)
    rec = rr.RecordingStream("kltnet_test")  # buffered, never written
    with pytest.raises(ValueError, match=match):
        viz_rec.log_sequence(rec, frames, tracks, **kwargs)
