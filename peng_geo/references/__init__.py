"""The reference store: views of every node, their features, per-edge pose priors and a visual-word index."""
from peng_geo.errors import ReferenceStoreError
from peng_geo.references.store import (DIRECTIONS, EdgePrior, PairPrior, PriorOptions, ReferenceStore, StoreConfig)
from peng_geo.references.views import View, ViewOptions

__all__ = ["DIRECTIONS", "EdgePrior", "PairPrior", "PriorOptions", "ReferenceStore", "StoreConfig", "ReferenceStoreError",
           "View", "ViewOptions", "precompute"]


def precompute(*args, **kwargs):
    """See :func:`peng_geo.references.precompute.precompute`."""
    from peng_geo.references.precompute import precompute as run
    return run(*args, **kwargs)
