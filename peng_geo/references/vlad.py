"""A visual-word index of reference views: VLAD vectors (Jegou et al., CVPR 2010) over a vocabulary learned on the
city's own reference descriptors.

The vocabulary is k-means from SciPy (``scipy.cluster.vq.kmeans2``, k-means++ seeding, fixed seed); each image's
VLAD vector sums its descriptors' residuals to their nearest word, then is intra-normalised per word, square-rooted
(signed) and L2-normalised, so the dot product of two vectors is their cosine similarity.

Why not pycolmap's visual index: in pycolmap 4.2.1 ``VisualIndex.query`` returns nothing to Python, and the route that
works (a COLMAP database plus ``VocabTreePairGenerator``) writes every query into a database file. VLAD over 64 words
scores every view of a 4,000-view city in ~1 ms with one matrix product, and the yardstick peer (RootSIFT VLAD,
64 words) already retrieves a reference within 15 m first for 98 % of demo queries.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from peng_geo.errors import ReferenceStoreError


def train_vocabulary(descriptors: np.ndarray, words: int, seed: int = 0) -> np.ndarray:
    """k-means words (words, D) float32 of descriptors (N, D); N must be at least ``words``."""
    from scipy.cluster.vq import kmeans2

    d = np.asarray(descriptors, dtype=np.float32)
    if d.ndim != 2 or len(d) < words:
        raise ReferenceStoreError(f"a vocabulary of {words} words needs at least {words} descriptors, got {d.shape}")
    rng = np.random.default_rng(seed)
    # k-means++ seeding costs N x K distance passes: seed on a subset, then iterate on everything
    subset = d[rng.choice(len(d), size=min(len(d), 20 * words), replace=False)]
    seeds, _ = kmeans2(subset, words, iter=1, minit="++", seed=rng)
    centres, _ = kmeans2(d, seeds, iter=20, minit="matrix")
    return centres.astype(np.float32)


def vlad(descriptors: np.ndarray, vocabulary: np.ndarray) -> np.ndarray:
    """The VLAD vector (words * D,) float32 of one image's descriptors (N, D); zeros for an image without features."""
    k, dim = vocabulary.shape
    out = np.zeros((k, dim), np.float32)
    d = np.asarray(descriptors, dtype=np.float32)
    if len(d):
        # squared distances to every word, without forming N x K x D
        dist = (d * d).sum(1)[:, None] - 2.0 * d @ vocabulary.T + (vocabulary * vocabulary).sum(1)[None, :]
        nearest = np.argmin(dist, axis=1)
        np.add.at(out, nearest, d - vocabulary[nearest])
    norms = np.linalg.norm(out, axis=1, keepdims=True)
    out = np.divide(out, norms, out=np.zeros_like(out), where=norms > 0)     # intra-normalisation
    out = np.sign(out) * np.sqrt(np.abs(out))                                   # power law
    total = np.linalg.norm(out)
    return (out / total).ravel() if total > 0 else out.ravel()


@dataclass
class VladIndex:
    """The vocabulary (K, D), and one VLAD vector per view: ``names`` (V,), ``vectors`` (V, K*D) float32."""

    vocabulary: np.ndarray
    names: list[str]
    vectors: np.ndarray

    def __post_init__(self) -> None:
        self._row = {n: i for i, n in enumerate(self.names)}

    def encode(self, descriptors: np.ndarray) -> np.ndarray:
        return vlad(descriptors, self.vocabulary)

    def similarity(self, vector: np.ndarray, names: list[str] | None = None) -> np.ndarray:
        """Cosine similarity of ``vector`` with every view (V,), or with the views ``names`` (in that order;
        NaN for a name without a vector)."""
        if names is None:
            return self.vectors @ vector
        rows = np.array([self._row.get(n, -1) for n in names], dtype=int)
        out = np.full(len(names), np.nan)
        ok = rows >= 0
        if ok.any():
            out[ok] = self.vectors[rows[ok]] @ vector
        return out

    def save(self, path: Path) -> None:
        """Write atomically (:func:`peng_geo.fileio.atomic_path`)."""
        import h5py

        from peng_geo.fileio import atomic_path
        with atomic_path(path) as tmp, h5py.File(tmp, "w") as h:
            h.create_dataset("vocabulary", data=self.vocabulary)
            h.create_dataset("vectors", data=self.vectors.astype(np.float16), compression="gzip", compression_opts=1)
            h.create_dataset("names", data=np.array(self.names, dtype=object), dtype=h5py.string_dtype())

    @classmethod
    def load(cls, path: Path) -> "VladIndex":
        import h5py

        if not Path(path).is_file():
            raise ReferenceStoreError(f"no visual-word index at {path}: the precompute did not finish; rerun it")
        try:
            with h5py.File(path, "r") as h:
                vocabulary = np.asarray(h["vocabulary"][()], np.float32)
                vectors = np.asarray(h["vectors"][()], np.float32)
                names = [n.decode() if isinstance(n, bytes) else str(n) for n in h["names"][()]]
        except (OSError, KeyError) as exc:
            raise ReferenceStoreError(f"{path} is not a readable visual-word index ({exc}); delete it and rerun "
                                      "the precompute") from None
        # float16 storage: renormalise so that similarities stay cosines
        norms = np.linalg.norm(vectors, axis=1, keepdims=True)
        vectors = np.divide(vectors, norms, out=np.zeros_like(vectors), where=norms > 0)
        return cls(vocabulary, names, vectors)
