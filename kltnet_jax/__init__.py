"""kltnet-jax: KLTNet, a learned sparse feature tracker, in JAX."""

__version__ = "0.1.0"
