"""A JAX back end for the VIO, beside GTSAM (issue #35): differentiable pieces, checked against
GTSAM in float64: on-manifold IMU preintegration with bias Jacobians and covariance, GTSAM's
factors, and one window solved by Levenberg-Marquardt (Schur complement over the landmarks) with
implicit and unrolled adjoints.  ``kltnet_jax.vio`` slides it over a sequence
(``VioConfig(backend="jax")``)."""

from ._factors import imu_error as imu_error
from ._factors import imu_factor_covariance as imu_factor_covariance
from ._factors import left_jacobian_inverse as left_jacobian_inverse
from ._factors import mahalanobis_sq as mahalanobis_sq
from ._factors import navstate_log as navstate_log
from ._factors import pose_log as pose_log
from ._factors import pose_prior_error as pose_prior_error
from ._factors import projection_error as projection_error
from ._factors import robust_loss as robust_loss
from ._preintegration import Preintegrated as Preintegrated
from ._preintegration import PreintegrationNoise as PreintegrationNoise
from ._preintegration import bias_corrected as bias_corrected
from ._preintegration import predict as predict
from ._preintegration import preintegrate as preintegrate
from ._preintegration import right_jacobian_inverse as right_jacobian_inverse
from ._window import LinearPrior as LinearPrior
from ._window import Marginalised as Marginalised
from ._window import WindowProblem as WindowProblem
from ._window import WindowSolution as WindowSolution
from ._window import WindowSolverConfig as WindowSolverConfig
from ._window import WindowStates as WindowStates
from ._window import compact as compact
from ._window import marginalise_oldest as marginalise_oldest
from ._window import solve_window as solve_window
from ._window import window_cost as window_cost
