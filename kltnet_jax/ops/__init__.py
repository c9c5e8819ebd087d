"""Array operations shared by the models: sampling, patches, correlation (pure jnp)."""

from ._sampling import bilinear_sample as bilinear_sample
