"""The exception family of :mod:`peng_geo`. Every message says what is wrong and, where it can, how to fix it.

``solvers`` and ``matchers`` sit below ``peng_geo`` and cannot import it; their own errors
(``solvers.SolverInputError``, ``matchers.MatcherError``, ``matchers.MatcherUnavailable``) are re-exported here so that
a user has one place to look.
"""
from matchers.errors import MatcherError, MatcherUnavailable
from solvers.errors import SolverInputError


class PengGeoError(Exception):
    """Base class of every error raised by peng_geo itself."""


class GeoError(PengGeoError, ValueError):
    """Invalid geographic input: NaN or out-of-range latitude/longitude, points far outside a local frame."""


class GraphError(PengGeoError, ValueError):
    """A city graph cannot be built or queried: empty graph, unknown node, no edge where one is needed."""


class GraphFormatError(GraphError):
    """An input file (nodes.txt, links.txt, OSM XML, graph JSON) is malformed. The message names file and line."""


class ImageError(PengGeoError, ValueError):
    """An image is missing, corrupt, or has an unsupported layout. The message names the file."""


class SynthError(PengGeoError, ValueError):
    """The synthetic city cannot be generated or loaded: bad preset or options, an output folder holding another city."""


__all__ = ["SynthError", "PengGeoError", "GeoError", "GraphError", "GraphFormatError", "ImageError", "SolverInputError",
           "MatcherError", "MatcherUnavailable"]
