"""Array operations shared by the models: sampling, patches, correlation (pure jnp)."""

from ._sampling import bilinear_sample as bilinear_sample
from ._patches import extract_patches as extract_patches
