"""Camera geometry, the confidence-weight parameterisation and differentiable triangulation.

This layer knows nothing of models or training; it can be used on its own.
"""

from ._camera import backproject as backproject
from ._camera import compose_poses as compose_poses
from ._camera import intrinsics as intrinsics
from ._camera import invert_pose as invert_pose
from ._camera import make_pose as make_pose
from ._camera import normalized_to_pixel as normalized_to_pixel
from ._camera import pixel_to_normalized as pixel_to_normalized
from ._camera import pose_to_Rt as pose_to_Rt
from ._camera import project as project
from ._camera import project_to_pixels as project_to_pixels
from ._camera import rotation_from_axis_angle as rotation_from_axis_angle
from ._camera import transform_points as transform_points
from ._reference import triangulate_reference as triangulate_reference
from ._triangulation import MIN_DEPTH as MIN_DEPTH
from ._triangulation import FixedDampedGaussNewton as FixedDampedGaussNewton
from ._triangulation import TriangulationResult as TriangulationResult
from ._triangulation import UnrolledAdjoint as UnrolledAdjoint
from ._triangulation import dlt as dlt
from ._triangulation import triangulate as triangulate
from ._triangulation import triangulate_result as triangulate_result
from ._triangulation import triangulation_loss as triangulation_loss
from ._triangulation import whitened_residuals as whitened_residuals
from ._weights import isotropic_weight_matrix as isotropic_weight_matrix
from ._weights import sqrtm_psd_2x2 as sqrtm_psd_2x2
from ._weights import weight_matrix as weight_matrix
from ._weights import weight_matrix_sqrt as weight_matrix_sqrt
from ._weights import weight_scale as weight_scale
