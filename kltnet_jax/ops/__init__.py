"""Array operations shared by the models: sampling, patches, correlation (pure jnp)."""

from ._conv import conv2d_valid as conv2d_valid
from ._conv import conv2d_valid_1ch as conv2d_valid_1ch
from ._conv import depthwise_conv2d as depthwise_conv2d
from ._correlation import all_pairs_correlation as all_pairs_correlation
from ._correlation import avg_pool2 as avg_pool2
from ._correlation import corr_padding as corr_padding
from ._correlation import correlation_pyramid as correlation_pyramid
from ._correlation import lookup_pyramid as lookup_pyramid
from ._image import to_gray as to_gray
from ._lk import LKResult as LKResult
from ._lk import lk_align as lk_align
from ._lk import lk_align_batch as lk_align_batch
from ._lk import shifted_window as shifted_window
from ._patches import BORDER_PX as BORDER_PX
from ._patches import extract_patches as extract_patches
from ._patches import in_border as in_border
from ._patches import patch_inside as patch_inside
from ._patches import patch_mask as patch_mask
from ._sampling import bilinear_sample as bilinear_sample
