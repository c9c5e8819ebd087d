import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from kltnet_jax.geometry import (
    backproject,
    compose_poses,
    intrinsics,
    invert_pose,
    make_pose,
    normalized_to_pixel,
    pixel_to_normalized,
    pose_to_Rt,
    project,
    project_to_pixels,
    rotation_from_axis_angle,
    transform_points,
)


def _random_pose(rng):
    return make_pose(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3))


def test_pixel_normalized_round_trip(rng):
    K = intrinsics(320.0, 310.0, 319.5, 239.5)
    p = rng.uniform(0, 640, size=(100, 2))
    x = pixel_to_normalized(p, K)
    np.testing.assert_allclose(normalized_to_pixel(x, K), p, atol=1e-10)
    # The principal point maps to the optical axis; one focal length right is x = 1.
    np.testing.assert_allclose(pixel_to_normalized(np.array([319.5 + 320.0, 239.5]), K), [1.0, 0.0])
    # Same answer as K^-1 [u, v, 1].
    h = np.linalg.solve(K, np.concatenate([p, np.ones((100, 1))], 1).T).T
    np.testing.assert_allclose(x, h[:, :2] / h[:, 2:], atol=1e-12)


def test_pixel_normalized_jax_matches_numpy(rng):
    K = intrinsics(300.0, 300.0, 100.0, 80.0)
    p = rng.uniform(0, 200, size=(10, 2))
    np.testing.assert_allclose(
        np.asarray(pixel_to_normalized(jnp.asarray(p, jnp.float32), jnp.asarray(K, jnp.float32))),
        pixel_to_normalized(p, K),
        rtol=1e-5,
    )


def test_project_backproject_round_trip(rng):
    K = intrinsics(320.0, 320.0, 320.0, 240.0)
    T_cam_world = _random_pose(rng)
    P = rng.normal(size=(50, 3)) + np.array([0, 0, 6.0])
    P = transform_points(invert_pose(T_cam_world), P)  # world points in front of the camera
    p, z = project_to_pixels(P, K, T_cam_world)
    assert np.all(z > 0)
    Xc = backproject(p, z, K)
    np.testing.assert_allclose(transform_points(invert_pose(T_cam_world), Xc), P, atol=1e-9)
    R, t = pose_to_Rt(T_cam_world)
    x, z2 = project(P, R, t)
    np.testing.assert_allclose(z2, z)
    np.testing.assert_allclose(normalized_to_pixel(x, K), p, atol=1e-9)


def test_invert_and_compose_poses(rng):
    T_a_b, T_b_c = _random_pose(rng), _random_pose(rng)
    np.testing.assert_allclose(invert_pose(T_a_b), np.linalg.inv(T_a_b), atol=1e-12)
    np.testing.assert_allclose(compose_poses(T_a_b, invert_pose(T_a_b)), np.eye(4), atol=1e-12)
    T_a_c = compose_poses(T_a_b, T_b_c)
    P = rng.normal(size=(5, 3))
    np.testing.assert_allclose(
        transform_points(T_a_c, P), transform_points(T_a_b, transform_points(T_b_c, P)), atol=1e-12
    )


def test_rodrigues_matches_scipy(rng):
    w = rng.normal(size=(200, 3)) * rng.uniform(0, 3, size=(200, 1))
    np.testing.assert_allclose(rotation_from_axis_angle(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    w_small = rng.normal(size=(20, 3)) * 1e-8
    np.testing.assert_allclose(rotation_from_axis_angle(w_small), Rotation.from_rotvec(w_small).as_matrix(), atol=1e-15)
    np.testing.assert_allclose(rotation_from_axis_angle(np.zeros(3)), np.eye(3))
