"""Stage-1 evaluation: CoarseFlowNet end-point error beside OpenCV's DIS and Farneback flow.

Units and conventions (DESIGN.md): pixel centres at integer ``(x, y)``; every EPE reported here
is in **full-resolution pixels**.  ``g`` below is the model's output downsample
(``CoarseFlowConfig.downsample``, 4), recorded as the report's ``grid``.

- ``epe_all``: CoarseFlowNet predicts flow at 1/g resolution in 1/g-resolution pixels.  It is
  upsampled to full resolution by bilinear interpolation with the pixel-centre convention (a
  full-resolution pixel ``x`` sits at ``(x + 0.5) / g - 0.5`` on the 1/g grid, edge values
  beyond the outer 1/g centres) and multiplied by g -- the same rule as
  :func:`kltnet_jax.models.sparse_flow`, so a user sampling the flow at a point sees these
  numbers.  DIS and Farneback are full resolution already.  The mean is over every valid GT
  pixel of every pair pooled (a pair with more valid pixels weighs more).
- ``epe_corners``: at GFTT corners of frame 0 (VINS-Mono's detector settings, integer pixel
  positions) whose GT is valid; mean and median pooled over all pairs' corners.  This is what a
  tracker initialised from the flow sees.
- ``epe_quarter``: both prediction and GT reduced to the 1/g grid by g x g block means (a block
  is valid when all its GT pixels are, as in training), reported times g -- comparable to the
  ``epe`` in stage-1 training metrics; for CoarseFlowNet this is its raw output.
- ``gt_quarter`` (a row, not a method): the GT flow itself reduced to the 1/g grid (mean of each
  block's valid pixels; blocks without any take the nearest block's value) and upsampled by the
  rule above: the error of a 1/g-resolution output equal to its block-averaged target.  Not a
  strict lower bound (another 1/g grid could upsample slightly better), but it shows how close a
  1/g output can get, which a comparison with full-resolution DIS has to be read against.
- ``ms_per_pair``: wall time from the two uint8 RGB frames to the method's native output, after
  one untimed warm-up call per image size (CoarseFlowNet: jit-compiled, float grayscale in, 1/g
  output, host transfers included; OpenCV: uint8 grayscale in, full resolution out).  Upsampling
  to full resolution is not counted.  The CPU may be shared with training runs: indicative only.

The pairs come from ``data_gen`` (:func:`data_gen.flow_pairs` over a generated dataset, and
:func:`data_gen.motorcycle_pair`: the Middlebury 2014 stereo pair, GT flow left -> right
``(-disparity, 0)``, checked against DIS in the tests: the opposite sign gives ~70 px EPE).
Disparities reach ~60 px: motion far larger than in the synthetic training pairs, reported as
measured.

Layout: ``_metrics`` (per-pair EPE functions), ``_grid`` (full resolution <-> 1/g grid),
``_methods`` (the compared methods), ``_predictor`` (weights or run directory -> model),
``_tally`` (pooling over pairs), ``_evaluate`` (the evaluator: returns a dict), ``_report``
(markdown + JSON writer).  ``kltnet eval-flow`` = :func:`evaluate_flow` then :func:`write_report`.
"""

from ._config import CornerConfig as CornerConfig
from ._config import FarnebackConfig as FarnebackConfig
from ._config import FlowEvalConfig as FlowEvalConfig
from ._evaluate import evaluate_flow as evaluate_flow
from ._evaluate import evaluate_pairs as evaluate_pairs
from ._grid import block_flow as block_flow
from ._grid import quarter_floor_flow as quarter_floor_flow
from ._grid import upsample_flow as upsample_flow
from ._methods import Method as Method
from ._methods import dis_flow as dis_flow
from ._methods import farneback_flow as farneback_flow
from ._methods import gftt_corners as gftt_corners
from ._methods import make_methods as make_methods
from ._metrics import corner_errors as corner_errors
from ._metrics import corners_with_valid_gt as corners_with_valid_gt
from ._metrics import endpoint_errors as endpoint_errors
from ._metrics import fraction_below as fraction_below
from ._metrics import grid_endpoint_errors as grid_endpoint_errors
from ._metrics import mean_error as mean_error
from ._metrics import median_error as median_error
from ._predictor import load_flow_predictor as load_flow_predictor
from ._report import format_markdown as format_markdown
from ._report import write_report as write_report
