"""Bag-of-visual-words place recognition over keyframe descriptors.

The vocabulary is trained on the fly from the map's own descriptors (k-means; binary ORB
descriptors by k-majority: bitwise majority of each cluster), so it needs no file and adapts to
the scene. Keyframes become tf-idf weighted, L2-normalized word histograms; a query is
one sparse matrix product against all of them, so retrieval stays cheap as the map grows.
"""
from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import cv2
import numpy as np

from kinect_slam.frontend import match_native

if TYPE_CHECKING:  # scipy.sparse (0.2 s) is imported where the first vocabulary or index needs it
    from scipy import sparse

log = logging.getLogger(__name__)


class Vocabulary:
    """Visual words: centroids in descriptor space and a nearest-word lookup."""

    def __init__(self, words: np.ndarray, binary: bool):
        self.words = words
        self.binary = binary
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING if binary else cv2.NORM_L2)

    def __len__(self) -> int:
        return len(self.words)

    @classmethod
    def train(cls, descriptors: np.ndarray, size: int, binary: bool, seed: int = 0,
              iterations: int = 10, max_samples: int = 20000) -> 'Vocabulary':
        """k-means (k-majority for binary descriptors) with the matcher doing the assignment.

        Assignment by the native Hamming matcher (binary) or OpenCV's brute-force matcher keeps
        training well under a second for tens of thousands of descriptors, so the map can
        train its own words (20000 ORB descriptors, 500 words: 0.44 -> 0.23 s natively).
        """
        rng = np.random.default_rng(seed)
        if len(descriptors) > max_samples:
            descriptors = descriptors[rng.choice(len(descriptors), max_samples, replace=False)]
        size = min(size, len(descriptors))
        words = descriptors[rng.choice(len(descriptors), size, replace=False)].copy()
        data = np.unpackbits(descriptors, axis=1).astype(np.float32) if binary else descriptors
        from scipy import sparse
        for _ in range(iterations):
            labels = cls(words, binary).assign(descriptors)
            counts = np.bincount(labels, minlength=size)
            membership = sparse.csr_matrix((np.ones(len(labels), np.float32),
                                            (labels, np.arange(len(labels)))),
                                           shape=(size, len(labels)))
            sums = membership @ data
            used = counts > 0
            means = sums[used] / counts[used, None]
            if binary:
                words[used] = np.packbits(means > 0.5, axis=1)
            else:
                words[used] = means.astype(np.float32)
            # empty words restart on random descriptors
            empty = np.flatnonzero(~used)
            words[empty] = descriptors[rng.choice(len(descriptors), len(empty))]
        return cls(words, binary)

    def assign(self, descriptors: np.ndarray) -> np.ndarray:
        """Word index of every descriptor: the nearest word (the first of equal distances),
        by the native matcher for binary words when it is built, else by OpenCV's."""
        if len(descriptors) == 0:
            return np.zeros(0, dtype=int)
        native = match_native.helper_for(self.words) if self.binary else None
        if native is not None and descriptors.dtype == self.words.dtype:
            return native.nearest(descriptors, self.words)
        return np.array([m.trainIdx for m in self._matcher.match(descriptors, self.words)])


class PlaceIndex:
    """tf-idf BoW index of keyframes with cosine-similarity queries.

    Keyframe i's vector is c_i * idf / |c_i * idf| (c_i its word counts), the query's likewise;
    the score is their dot product. The idf changes with every keyframe added, so instead of
    re-weighting every stored vector, a query takes two sparse matrix-vector products over the
    stacked raw counts: (C @ (idf^2 * q)) / (sqrt(C^2 @ idf^2) |q * idf|).
    """

    def __init__(self, vocabulary: Vocabulary):
        self.vocabulary = vocabulary
        self.keys: list[int] = []
        self._pending: list[sparse.csr_matrix] = []  # raw word counts not stacked yet
        self._counts: sparse.csr_matrix | None = None  # stacked raw counts, one row per key
        self._squared: sparse.csr_matrix | None = None  # the same, squared
        self._document_frequency = np.zeros(len(vocabulary))

    def __len__(self) -> int:
        return len(self.keys)

    def histogram(self, descriptors: np.ndarray) -> sparse.csr_matrix:
        words = self.vocabulary.assign(descriptors)
        counts = np.bincount(words, minlength=len(self.vocabulary)).astype(np.float64)
        from scipy import sparse
        return sparse.csr_matrix(counts)

    def add(self, key: int, descriptors: np.ndarray) -> None:
        counts = self.histogram(descriptors)
        self.keys.append(key)
        self._pending.append(counts)
        self._document_frequency[counts.indices] += 1

    def _idf(self) -> np.ndarray:
        return np.log((len(self.keys) + 1) / (self._document_frequency + 1))

    def _stacked(self) -> tuple[sparse.csr_matrix, sparse.csr_matrix]:
        if self._pending:
            from scipy import sparse
            rows = sparse.vstack(self._pending, format='csr')
            squared = rows.multiply(rows).tocsr()
            if self._counts is None:
                self._counts, self._squared = rows, squared
            else:
                self._counts = sparse.vstack([self._counts, rows], format='csr')
                self._squared = sparse.vstack([self._squared, squared], format='csr')
            self._pending = []
        return self._counts, self._squared

    def query(self, descriptors: np.ndarray, top_k: int = 5,
              exclude: set[int] | None = None) -> list[tuple[int, float]]:
        """(key, cosine score) of the best keyframes, best first."""
        if not self.keys:
            return []
        counts, squared = self._stacked()
        idf = self._idf()
        query = self.histogram(descriptors).toarray().ravel() * idf
        query_norm = max(float(np.linalg.norm(query)), 1e-12)
        norms = np.sqrt(squared @ (idf * idf))
        scores = (counts @ (idf * query)) / (np.maximum(norms, 1e-12) * query_norm)
        order = np.argsort(-scores)
        exclude = exclude or set()
        return [(self.keys[i], float(scores[i])) for i in order
                if self.keys[i] not in exclude][:top_k]
