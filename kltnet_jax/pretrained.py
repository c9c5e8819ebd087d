"""Loading trained weights: the files shipped in ``kltnet_jax/weights/`` or any exported run.

Weights are ``save_params`` exports (a flax msgpack file and a JSON sidecar holding the model
config, the command and data seed that made them, the training time and the machine).  Nothing is
downloaded.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any, cast

import jax
import jax.numpy as jnp
import numpy as np

from kltnet_jax.io import load_exported_params, read_params_metadata
from kltnet_jax.models import CoarseFlowConfig, CoarseFlowNet, CoarseFlowOutput, RefinerConfig, TriPatchRefiner

WEIGHTS_DIR = Path(__file__).parent / "weights"
SHIPPED = {
    "coarse_flow": WEIGHTS_DIR / "coarse_flow.msgpack",
    "refiner": WEIGHTS_DIR / "refiner_tri_aniso.msgpack",
    "refiner_fixed": WEIGHTS_DIR / "refiner_fixed.msgpack",
    "refiner_mix": WEIGHTS_DIR / "refiner_tri_aniso_mix.msgpack",
}


READOUT_FIELDS = frozenset(
    {
        "lk_iterations",
        "lk_template",
        "lk_adjoint",
        "lk_window",
        "lk_sigma",
        "lk_min_eig",
        "lk_weights",
        "lk_weight_gain",
        "lk_cost_floor",
        "lk_scale",
        "conv_grad",
    }
)
"""RefinerConfig fields that own no parameters: any trained export runs with any value of them."""

LK_READOUT: dict[str, Any] = {"lk_iterations": 5, "lk_template": "joint"}
"""The readout the shipped trackers run by default: FlowDec's offset polished by 5 Lucas-Kanade
iterations on the summed photometric error against X_{j-1} and X_0 (``RefinerConfig.lk_*``;
README "Readouts")."""

HESSIAN_WEIGHTS: dict[str, Any] = {"lk_weights": "hessian"}
"""W from the LK estimate's own information instead of ConfDec (``RefinerConfig.lk_weights``)."""

HESSIAN_GAIN_KEY = "lk_hessian_gain"
"""Sidecar record of the Hessian-W gain calibrated for a refiner's weights: ``{"gain": float,
...how it was measured}``, written by ``python -m experiments.calibrate_lk_weights --write``."""


def hessian_gain(meta: dict[str, Any], path: str | Path) -> float:
    """The calibrated Hessian-W gain recorded in the sidecar ``meta`` of weights ``path``."""
    rec = meta.get(HESSIAN_GAIN_KEY)
    if not rec or not rec.get("gain", 0) > 0:
        raise ValueError(
            f"{path}: its sidecar records no calibrated Hessian-W gain ({HESSIAN_GAIN_KEY}); measure one with "
            f"`python -m experiments.calibrate_lk_weights --refiner {path} --data DATASET --workdir DIR --write`, "
            "or pass lk_weight_gain with the readout"
        )
    return float(rec["gain"])


PRETRAINED_REFINERS: dict[str, tuple[str, dict[str, Any]]] = {
    "refiner": ("refiner", LK_READOUT),
    "refiner_paper": ("refiner", {}),
    "refiner_fixed": ("refiner_fixed", LK_READOUT),
    "refiner_fixed_paper": ("refiner_fixed", {}),
    "refiner_mix": ("refiner_mix", LK_READOUT),
    "refiner_mix_paper": ("refiner_mix", {}),
    # W from the LK information, its gain the one calibrated for these weights and recorded in
    # their sidecar (``HESSIAN_GAIN_KEY``; ``python -m experiments.calibrate_lk_weights``).
    "refiner_hessian": ("refiner", {**LK_READOUT, **HESSIAN_WEIGHTS}),
    "refiner_fixed_hessian": ("refiner_fixed", {**LK_READOUT, **HESSIAN_WEIGHTS}),
    "refiner_mix_hessian": ("refiner_mix", {**LK_READOUT, **HESSIAN_WEIGHTS}),
    # The same W, but the learned scale decides which observations the tracker drops, so the
    # tracks are exactly those of ``refiner`` / ``refiner_fixed`` and only W differs.
    "refiner_hessian_w": ("refiner", {**LK_READOUT, **HESSIAN_WEIGHTS, "lk_scale": "learned"}),
    "refiner_fixed_hessian_w": ("refiner_fixed", {**LK_READOUT, **HESSIAN_WEIGHTS, "lk_scale": "learned"}),
    "refiner_mix_hessian_w": ("refiner_mix", {**LK_READOUT, **HESSIAN_WEIGHTS, "lk_scale": "learned"}),
}
"""Shipped tracker refiners: name -> (weights in ``SHIPPED``, readout overrides).  ``refiner`` is
the paper's R6 weights (anisotropic W, triangulation loss) with the LK readout, ``refiner_paper``
the same weights with the paper's single-shot readout; ``refiner_fixed[_paper]`` likewise for R2
(W = I); ``refiner_mix[_paper]`` the R6 campaign's weights (the same configuration, 8,000 steps of
128 tracks on the ``train_mix`` data instead of 400 of 64 on ``train``;
``experiments/campaigns/r6_mix``); ``refiner[_fixed|_mix]_hessian`` the LK readout with W from the LK estimate's
information
(``lk_weights="hessian"``) instead of the learned one, ``refiner[_fixed|_mix]_hessian_w`` the same W with
the learned scale for the tracker's drop test (the tracks of ``refiner[_fixed|_mix]``, another W).  The readout
owns no parameters, so one
weights file serves all of them."""


def pretrained_refiner(name: str) -> tuple[Path, dict[str, Any]]:
    """``(weights path, readout overrides)`` of a shipped refiner name (``PRETRAINED_REFINERS``)."""
    if name not in PRETRAINED_REFINERS:
        raise ValueError(f"unknown shipped refiner {name!r}; choose from {sorted(PRETRAINED_REFINERS)}")
    weights, overrides = PRETRAINED_REFINERS[name]
    return SHIPPED[weights], dict(overrides)


def _config_from(cls, d: dict[str, Any]):
    fields = {f.name for f in dataclasses.fields(cls)}
    d = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in fields}
    return cls(**d)


def read_weights(path: str | Path) -> tuple[Any, dict[str, Any]]:
    """Parameters and metadata of an exported weights file; a clear error when it is missing."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(
            f"weights file {path} not found; shipped weights live in {WEIGHTS_DIR} "
            "(see kltnet_jax/weights/README.md for the commands that make them)"
        )
    if path.is_dir():
        raise IsADirectoryError(
            f"{path} is a directory; the tracker loads exported weights files (.msgpack + .json). "
            "A training run exports one at its end; kltnet_jax.train.load_params reads checkpoints"
        )
    return load_exported_params(path), read_params_metadata(path)


def load_coarse_flow(path: str | Path | None = None) -> tuple[CoarseFlowNet, Any, dict[str, Any]]:
    params, meta = read_weights(path or SHIPPED["coarse_flow"])
    return CoarseFlowNet(_config_from(CoarseFlowConfig, meta["model_config"])), params, meta


def load_refiner(
    path: str | Path | None = None, overrides: dict[str, Any] | None = None
) -> tuple[TriPatchRefiner, Any, dict[str, Any]]:
    """The refiner of an export; ``overrides`` replaces parameter-free config fields (the readout,
    e.g. ``{"lk_iterations": 5}``); a field that would change the parameters' shapes is refused.
    ``{"lk_weights": "hessian"}`` without ``lk_weight_gain`` takes the gain calibrated for these
    weights from their sidecar (``hessian_gain``; an error if none was)."""
    path = path or SHIPPED["refiner"]
    params, meta = read_weights(path)
    config = _config_from(RefinerConfig, meta["model_config"])
    if overrides:
        bad = sorted(set(overrides) - READOUT_FIELDS)
        if bad:
            raise ValueError(f"refiner overrides may only change {sorted(READOUT_FIELDS)}, got {bad}")
        if overrides.get("lk_weights") == "hessian" and "lk_weight_gain" not in overrides:
            overrides = {**overrides, "lk_weight_gain": hessian_gain(meta, path)}
        config = dataclasses.replace(config, **overrides)
    return TriPatchRefiner(config), params, meta


def pad_to_multiple(image: jax.Array, m: int) -> jax.Array:
    """Pad ``(..., H, W)`` at the bottom/right by edge replication to multiples of ``m``: pixel
    coordinates of the original image are unchanged."""
    H, W = image.shape[-2:]
    ph, pw = (-H) % m, (-W) % m
    if ph == 0 and pw == 0:
        return image
    pad = [(0, 0)] * (image.ndim - 2) + [(0, ph), (0, pw)]
    return jnp.pad(image, pad, mode="edge")


@dataclasses.dataclass(frozen=True)
class FlowPredictor:
    """Frozen CoarseFlowNet for grayscale full-resolution frames ``(H, W)`` float32 in [0, 1].

    :meth:`pair_flow` returns the flow from the first to the second frame at 1/4 resolution in
    1/4-resolution pixels, ``(ceil16(H)/4, ceil16(W)/4, 2)`` (frames are edge-padded to multiples
    of 16, which leaves pixel coordinates unchanged).
    """

    model: CoarseFlowNet
    params: Any

    @classmethod
    def load(cls, path: str | Path | None = None) -> "FlowPredictor":
        model, params, _ = load_coarse_flow(path)
        return cls(model, params)

    @functools.cached_property
    def _pair(self):
        stride = self.model.config.stride

        @jax.jit
        def f(params, a, b):
            a, b = pad_to_multiple(a, stride)[None], pad_to_multiple(b, stride)[None]
            out = self.model.apply(params, a, b, upsample="last")
            return out.flows[-1, 0]

        return f

    def with_iterations(self, iterations: int) -> "FlowPredictor":
        """The same weights run with ``iterations`` recurrent updates.  The update shares its
        parameters across iterations (CoarseFlowNet.decode), so any count is valid; RAFT-style nets
        are often evaluated with more updates than they were trained with."""
        if not isinstance(iterations, int) or iterations < 1:
            raise ValueError(f"iterations must be a positive int, got {iterations!r}")
        config = dataclasses.replace(self.model.config, iterations=iterations)
        return FlowPredictor(CoarseFlowNet(config), self.params)

    def pair_flow(self, gray0: np.ndarray, gray1: np.ndarray) -> jax.Array:
        return self._pair(self.params, jnp.asarray(gray0, jnp.float32), jnp.asarray(gray1, jnp.float32))

    def encode(self, gray: jax.Array) -> jax.Array:
        """FEN features of one padded frame (for reuse across the two pairs it belongs to)."""
        # No mutable collections: apply returns CoarseFlowNet.encode's array alone.
        return cast(
            jax.Array,
            self.model.apply(
                self.params, pad_to_multiple(gray, self.model.config.stride)[None], method=CoarseFlowNet.encode
            ),
        )

    def context(self, gray: jax.Array):
        return self.model.apply(
            self.params, pad_to_multiple(gray, self.model.config.stride)[None], method=CoarseFlowNet.context
        )

    def decode(self, feat1, feat2, hidden, ctx) -> jax.Array:
        # No mutable collections: apply returns CoarseFlowNet.decode's output alone.
        out = cast(
            CoarseFlowOutput,
            self.model.apply(self.params, feat1, feat2, hidden, ctx, upsample="last", method=CoarseFlowNet.decode),
        )
        return out.flows[-1, 0]
