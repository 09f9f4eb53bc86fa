"""Reference map refinement (``peng-geo refine``): satellite registration per node, relative poses along edges and
across junctions, one robust adjustment over the whole city, and a COLMAP export. See :mod:`peng_geo.refine.core`."""
from peng_geo.errors import RefineError
from peng_geo.references.adjustment import AdjustOptions
from peng_geo.refine.core import RefineOptions, refine_city
from peng_geo.refine.evaluate import evaluate_refinement, node_errors
from peng_geo.refine.satellite import SatelliteOptions, register_to_tile

__all__ = ["refine_city", "RefineOptions", "SatelliteOptions", "AdjustOptions", "RefineError", "register_to_tile",
           "evaluate_refinement", "node_errors"]
