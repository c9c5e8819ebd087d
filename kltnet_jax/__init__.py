"""kltnet-jax: KLTNet, a learned sparse feature tracker, in JAX.

``kltnet_jax.Tracker`` is imported lazily so that ``import kltnet_jax.geometry`` stays light.
"""

__version__ = "0.1.0"

__all__ = ["Tracker", "TrackerConfig", "TrackResult", "enable_compilation_cache", "tune_malloc"]


def __getattr__(name):
    if name in ("Tracker", "TrackerConfig"):
        from kltnet_jax import tracker

        return getattr(tracker, name)
    if name == "enable_compilation_cache":
        from kltnet_jax._compile_cache import enable_compilation_cache

        return enable_compilation_cache
    if name == "tune_malloc":
        from kltnet_jax._malloc import tune_malloc

        return tune_malloc
    if name == "TrackResult":
        from kltnet_jax._track_result import TrackResult

        return TrackResult
    raise AttributeError(f"module 'kltnet_jax' has no attribute {name!r}")
