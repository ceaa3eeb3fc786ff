"""Bag-of-visual-words place recognition over keyframe descriptors.

The vocabulary is trained on the fly from the map's own descriptors (k-means; binary ORB
descriptors by k-majority: bitwise majority of each cluster), so it needs no file and adapts to
the scene. Keyframes become tf-idf weighted, L2-normalized word histograms; a query is
one sparse matrix product against all of them, so retrieval stays cheap as the map grows.

The sparse rows are numpy arrays (the words a keyframe has, their counts) and training's
cluster sums a sort and np.add.reduceat, not scipy.sparse: importing it took 0.2 s of a run's
CPU, holding the GIL beside the tracking (scipy's array API layer imports numpy.testing and
numpy.f2py; teddy, 2026-12-25). The sums of ORB's bits are counts, the same in any order: the
vocabulary and the scores are scipy's to the bit.
"""
from __future__ import annotations

import logging

import cv2
import numpy as np

from kinect_slam.frontend import match_native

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
        if binary:  # each bit's count in a 16-bit counter, four of them summed as one uint64
            lane = np.uint16 if len(descriptors) < 2 ** 16 else np.uint32  # (it cannot carry)
            data = np.ascontiguousarray(np.unpackbits(descriptors, axis=1), dtype=lane)
            data, kind = data.view(np.uint64), np.uint64
        else:
            data, kind = descriptors, np.float64
        for _ in range(iterations):
            labels = cls(words, binary).assign(descriptors)
            counts = np.bincount(labels, minlength=size)
            sums = word_sums(data, labels, counts, kind)
            if binary:
                sums = sums.view(lane)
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


def word_sums(data: np.ndarray, labels: np.ndarray, counts: np.ndarray,
              kind: type = np.float64) -> np.ndarray:
    """Row i: the sum of data's rows labelled i (counts: np.bincount(labels)), in `kind`."""
    sums = np.zeros((len(counts), data.shape[1]), dtype=kind)
    used = np.flatnonzero(counts)
    if len(used):
        members = np.take(data, np.argsort(labels, kind='stable'), axis=0)
        starts = np.concatenate(([0], np.cumsum(counts[used])[:-1]))
        sums[used] = np.add.reduceat(members, starts, axis=0, dtype=kind)
    return sums


class PlaceIndex:
    """tf-idf BoW index of keyframes with cosine-similarity queries.

    Keyframe i's vector is c_i * idf / |c_i * idf| (c_i its word counts), the query's likewise;
    the score is their dot product. The idf changes with every keyframe added, so instead of
    re-weighting every stored vector, a query takes two sparse matrix-vector products over the
    stacked raw counts: (C @ (idf^2 * q)) / (sqrt(C^2 @ idf^2) |q * idf|).

    C is kept as its nonzero entries, keyframe by keyframe (compressed rows): the words, the
    counts and each entry's row. A product with a vector is one gather and one np.bincount,
    which adds each row's entries in their order as a CSR product does.
    """

    def __init__(self, vocabulary: Vocabulary):
        self.vocabulary = vocabulary
        self.keys: list[int] = []
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []  # (words, counts) not stacked
        self._words = np.zeros(0, dtype=np.intp)  # the stacked entries: word,
        self._counts = np.zeros(0)  # its raw count,
        self._rows = np.zeros(0, dtype=np.intp)  # and the row (index of the key) it is in
        self._document_frequency = np.zeros(len(vocabulary))

    def __len__(self) -> int:
        return len(self.keys)

    def histogram(self, descriptors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The words present among the descriptors (ascending) and their counts."""
        words = self.vocabulary.assign(descriptors)
        counts = np.bincount(words, minlength=len(self.vocabulary)).astype(np.float64)
        present = np.flatnonzero(counts)
        return present, counts[present]

    def add(self, key: int, descriptors: np.ndarray) -> None:
        words, counts = self.histogram(descriptors)
        self.keys.append(key)
        self._pending.append((words, counts))
        self._document_frequency[words] += 1

    def _idf(self) -> np.ndarray:
        return np.log((len(self.keys) + 1) / (self._document_frequency + 1))

    def _stacked(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._pending:
            first = len(self.keys) - len(self._pending)
            rows = [np.full(len(words), first + i, dtype=np.intp)
                    for i, (words, _) in enumerate(self._pending)]
            self._words = np.concatenate([self._words] + [w for w, _ in self._pending])
            self._counts = np.concatenate([self._counts] + [c for _, c in self._pending])
            self._rows = np.concatenate([self._rows] + rows)
            self._pending = []
        return self._words, self._counts, self._rows

    def _product(self, values: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """Each key's sum of values * weights[word] over its entries."""
        return np.bincount(self._rows, values * weights[self._words], minlength=len(self.keys))

    def query(self, descriptors: np.ndarray, top_k: int = 5,
              exclude: set[int] | None = None) -> list[tuple[int, float]]:
        """(key, cosine score) of the best keyframes, best first."""
        if not self.keys:
            return []
        _, counts, _ = self._stacked()
        idf = self._idf()
        words, found = self.histogram(descriptors)
        query = np.zeros(len(self.vocabulary))
        query[words] = found
        query *= idf
        query_norm = max(float(np.linalg.norm(query)), 1e-12)
        norms = np.sqrt(self._product(counts * counts, idf * idf))
        scores = self._product(counts, idf * query) / (np.maximum(norms, 1e-12) * query_norm)
        order = np.argsort(-scores)
        exclude = exclude or set()
        return [(self.keys[i], float(scores[i])) for i in order
                if self.keys[i] not in exclude][:top_k]
