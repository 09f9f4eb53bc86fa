"""peng-geo: Pose-Enhanced Geo-Localisation. Where is this camera in the city, to the metre?

    >>> import peng_geo
    >>> peng = peng_geo.PEnG("runs/demo")                  # a city folder precomputed by `peng-geo precompute`
    >>> fix = peng.localise("query.jpg", heading=87.0)      # -> peng_geo.Localisation
"""
__version__ = "0.1.0"

# The pipeline's names, loaded on first use (``import peng_geo`` stays light: no OpenCV, h5py or scipy).
_LAZY = {"PEnG": "peng_geo.pipeline", "SharedCache": "peng_geo.pipeline", "PipelineConfig": "peng_geo.localise.config",
         "Query": "peng_geo.localisation", "GnssFix": "peng_geo.localisation", "Truth": "peng_geo.localisation",
         "Localisation": "peng_geo.localisation", "EdgeEstimate": "peng_geo.localisation",
         "Candidate": "peng_geo.localisation", "ReferenceStore": "peng_geo.references", "precompute": "peng_geo.references"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'peng_geo' has no attribute {name!r}")


__all__ = ["__version__", *_LAZY]
