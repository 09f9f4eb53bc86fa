"""Undirected link lists -> the chains of a PEnG graph: primary nodes (degree != 2) and the degree-2 runs between.

Shared by every builder (panorama graphs, OSM ways, image sequences) so that cleaning rules are the same everywhere.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from peng_geo.errors import GraphError


@dataclass(frozen=True)
class Decomposition:
    """The result of ``decompose``: chains ``[u, q1, ..., qk, v]`` of node indices (u, v primary), plus the cleaning
    counts a user wants to see (what was removed and why)."""

    chains: list[list[int]]
    kept_nodes: np.ndarray            # indices of the nodes kept (in the input numbering)
    self_loops_removed: int
    duplicate_links_removed: int
    components_kept: int
    components_dropped: int
    nodes_dropped: int
    cycles_without_junction: int      # all-degree-2 rings; one node of each is promoted to primary

    def report(self) -> dict:
        return {"self_loops_removed": self.self_loops_removed,
                "duplicate_links_removed": self.duplicate_links_removed,
                "components_kept": self.components_kept, "components_dropped": self.components_dropped,
                "nodes_dropped": self.nodes_dropped, "cycles_without_junction": self.cycles_without_junction}


def clean_links(num_nodes: int, links: np.ndarray) -> tuple[np.ndarray, int, int]:
    """Make links undirected and simple. links (M, 2) int -> (unique undirected pairs (K, 2) with a < b,
    self-loops removed, duplicates removed). One-way links (a->b without b->a) become undirected edges."""
    links = np.asarray(links, dtype=np.int64).reshape(-1, 2)
    if links.size and (links.min() < 0 or links.max() >= num_nodes):
        raise GraphError(f"links refer to node indices outside [0, {num_nodes})")
    loops = links[:, 0] == links[:, 1]
    pairs = np.sort(links[~loops], axis=1)
    unique = np.unique(pairs, axis=0) if len(pairs) else pairs.reshape(0, 2)
    # A reciprocal pair (a->b and b->a) is one road, not a duplicate: count only surplus copies beyond that.
    directed_unique = len(np.unique(links[~loops], axis=0)) if len(pairs) else 0
    duplicates = int(len(pairs) - directed_unique)
    return unique, int(loops.sum()), duplicates


def decompose(num_nodes: int, links: np.ndarray, min_component_size: int = 1) -> Decomposition:
    """Split an undirected graph into PEnG chains.

    Primary nodes are those of degree != 2 (junctions and dead ends). Each chain walks from a primary node through
    degree-2 nodes to the next primary node; a chain may return to the junction it left (a loop edge) and two
    junctions may be joined by several chains. A ring of degree-2 nodes with no junction gets its lowest-index node
    promoted to primary so that it is one loop edge rather than being lost. Components with fewer than
    ``min_component_size`` nodes are dropped and counted.
    """
    if num_nodes == 0:
        raise GraphError("the graph is empty: no nodes to build from")
    pairs, n_loops, n_dup = clean_links(num_nodes, links)
    n_comp, labels = _components(num_nodes, pairs)
    sizes = np.bincount(labels, minlength=n_comp)
    keep_comp = sizes >= max(1, min_component_size)
    keep = keep_comp[labels]
    if not keep.any():
        raise GraphError(f"every connected component is smaller than min_component_size={min_component_size} "
                         f"(largest has {int(sizes.max())} nodes); lower min_component_size")
    pairs = pairs[keep[pairs[:, 0]] & keep[pairs[:, 1]]]
    adjacency = _adjacency(num_nodes, pairs)
    degree = np.array([len(a) for a in adjacency])
    primary = keep & (degree != 2)
    chains, visited = _walk_chains(adjacency, primary)
    rings = 0
    for start in np.flatnonzero(keep & (degree == 2) & ~visited):
        if visited[start]:
            continue
        primary[start] = True  # a ring with no junction: promote one node so the ring becomes a loop edge
        rings += 1
        ring_chains, ring_visited = _walk_chains(adjacency, primary, only=[int(start)])
        chains += ring_chains
        visited |= ring_visited
    chains += [[int(i)] for i in np.flatnonzero(primary & (degree == 0))]
    return Decomposition(chains=chains, kept_nodes=np.flatnonzero(keep), self_loops_removed=n_loops,
                         duplicate_links_removed=n_dup, components_kept=int(keep_comp.sum()),
                         components_dropped=int((~keep_comp).sum()), nodes_dropped=int((~keep).sum()),
                         cycles_without_junction=rings)


def _components(num_nodes: int, pairs: np.ndarray) -> tuple[int, np.ndarray]:
    m = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(num_nodes, num_nodes))
    return connected_components(m, directed=False)


def _adjacency(num_nodes: int, pairs: np.ndarray) -> list[list[int]]:
    adjacency: list[list[int]] = [[] for _ in range(num_nodes)]
    for a, b in pairs.tolist():
        adjacency[a].append(b)
        adjacency[b].append(a)
    for a in adjacency:
        a.sort()  # deterministic chain order whatever the input order
    return adjacency


def _walk_chains(adjacency: list[list[int]], primary: np.ndarray,
                 only: list[int] | None = None) -> tuple[list[list[int]], np.ndarray]:
    """Walk every half-edge leaving a primary node once; returns chains and which nodes were reached."""
    visited = np.zeros(len(adjacency), dtype=bool)
    used: set[tuple[int, int]] = set()   # directed first steps (from, to) already walked, from either end
    chains: list[list[int]] = []
    starts = only if only is not None else np.flatnonzero(primary).tolist()
    for u in starts:
        visited[u] = True
        for first in adjacency[u]:
            if (u, first) in used:
                continue
            chain = [u, first]
            prev, cur = u, first
            while not primary[cur]:
                a, b = adjacency[cur]
                prev, cur = cur, (b if a == prev else a)
                chain.append(cur)
            used.add((u, first))
            used.add((chain[-1], chain[-2]))
            visited[chain] = True
            chains.append(chain)
    return chains, visited
