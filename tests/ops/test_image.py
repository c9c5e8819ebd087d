"""Frame conversion: BT.601 luma against float64 NumPy and OpenCV."""

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from kltnet_jax.ops import to_gray


@pytest.fixture(scope="module")
def rgb():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (2, 37, 53, 3), dtype=np.uint8)
    frames[0, 0, :4] = [[0, 0, 0], [255, 255, 255], [255, 0, 0], [0, 0, 255]]
    return frames


@pytest.mark.parametrize("backend", ["numpy", "jax"])
def test_float_luma_matches_float64_bt601(rgb, backend):
    x = rgb if backend == "numpy" else jnp.asarray(rgb)
    got = np.asarray(to_gray(x))
    want = rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114]) / 255.0
    assert got.dtype == np.float32 and got.shape == rgb.shape[:-1]
    np.testing.assert_allclose(got, want, rtol=0, atol=3e-7)
    assert got[0, 0, 1] == pytest.approx(1.0, abs=1e-6)  # white stays white


@pytest.mark.parametrize("backend", ["numpy", "jax"])
def test_uint8_luma_is_opencv(rgb, backend):
    x = rgb if backend == "numpy" else jnp.asarray(rgb)
    got = np.asarray(to_gray(x, "uint8"))
    want = np.stack([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in rgb])
    np.testing.assert_array_equal(got, want)


def test_gray_input_is_only_rescaled(rgb):
    g = rgb[..., 1]
    np.testing.assert_allclose(np.asarray(to_gray(jnp.asarray(g))), g / 255.0, rtol=0, atol=1e-7)
    np.testing.assert_array_equal(to_gray(g), g.astype(np.float32) / 255.0)
    with pytest.raises(ValueError, match="dtype"):
        to_gray(g, "float16")
