"""Frame pairs with ground-truth flow for evaluation: a generated dataset's consecutive pairs, and
one real stereo pair (Middlebury 2014 "motorcycle", shipped in scikit-image).

Flow is from the first frame to the second in full-resolution pixels; pixel centres at integer
``(x, y)`` (DESIGN.md).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from .storage import Dataset, FlowPair


def select_pairs(n: int, max_pairs: int, stride: int | None = None) -> list[int]:
    """Indices into ``n`` pairs: every ``stride``-th from 0, at most ``max_pairs`` of them;
    ``stride=None`` spreads ``max_pairs`` evenly (stride ``max(1, n // max_pairs)``)."""
    if n == 0 or max_pairs <= 0:
        return []
    if stride is None:
        stride = max(1, n // max_pairs)
    if stride < 1:
        raise ValueError(f"pair_stride must be >= 1, got {stride}")
    return list(range(0, n, stride))[:max_pairs]


def flow_pairs(data: Dataset | str | Path, indices: Iterable[int] | None = None) -> Iterator[FlowPair]:
    """The consecutive frame pairs of a generated dataset with their GT flow, one at a time.

    ``indices`` number the pairs over all sequences in order (:meth:`Dataset.flow_pair`; pair
    ``k`` of a sequence is frames ``k, k + 1``); None = all of them.  Each pair is loaded (and its
    flow recomputed from depth + pose) only when the iterator reaches it.
    """
    ds = data if isinstance(data, Dataset) else Dataset(data)
    for k in range(ds.num_flow_pairs) if indices is None else indices:
        yield ds.flow_pair(int(k))


def motorcycle_pair(crop_multiple: int = 16) -> FlowPair:
    """The Middlebury 2014 motorcycle stereo pair as a flow pair: left -> right, GT from disparity.

    A left pixel ``(x, y)`` with disparity ``d`` appears at ``(x - d, y)`` in the right image, so
    the GT flow is ``(-d, 0)`` (0 where invalid); pixels with non-finite disparity (occluded /
    unknown) are invalid.  Cropped, not resized (which would alter the GT), at the top-left to
    multiples of ``crop_multiple`` (500x741 -> 496x736 for 16).  Disparities reach ~60 px.
    """
    import skimage.data

    left, right, disp = skimage.data.stereo_motorcycle()
    H = disp.shape[0] // crop_multiple * crop_multiple
    W = disp.shape[1] // crop_multiple * crop_multiple
    left, right, disp = left[:H, :W], right[:H, :W], disp[:H, :W].astype(np.float32)
    valid = np.isfinite(disp)
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = np.where(valid, -disp, 0.0)
    return FlowPair(np.ascontiguousarray(left), np.ascontiguousarray(right), flow, valid)
