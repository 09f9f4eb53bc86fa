"""Stage 1 of PEnG: retrieval back ends behind one interface, a registry and the ``peng_geo.retrieval`` entry points."""
from peng_geo.errors import RetrievalError
from peng_geo.retrieval.base import NodeScores, QueryFeatures, RetrievalBackend, nodes_from_edges, select_candidates
from peng_geo.retrieval.registry import ENTRY_POINT_GROUP, backend_names, get_backend, register_backend

__all__ = ["NodeScores", "QueryFeatures", "RetrievalBackend", "RetrievalError", "select_candidates",
           "nodes_from_edges", "ENTRY_POINT_GROUP", "backend_names", "get_backend", "register_backend"]
