"""A JAX back end for the VIO, beside GTSAM (issue #35): differentiable pieces, checked against
GTSAM in float64.  So far: on-manifold IMU preintegration with bias Jacobians and covariance."""

from ._preintegration import Preintegrated as Preintegrated
from ._preintegration import PreintegrationNoise as PreintegrationNoise
from ._preintegration import bias_corrected as bias_corrected
from ._preintegration import predict as predict
from ._preintegration import preintegrate as preintegrate
from ._preintegration import right_jacobian_inverse as right_jacobian_inverse
