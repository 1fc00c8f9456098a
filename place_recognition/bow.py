"""Bag-of-words vectors: TF-IDF, L1-normalised, and the L1 score of the paper.

Score of frame i for query q (eq. 2): s = 1 - 0.5 * |v_i - v_q|_1. For
L1-normalised non-negative vectors it equals the sum over words present in
both (eq. 3): 2 s = sum_w (v_iw + v_qw - |v_iw - v_qw|) = 2 sum_w min(v_iw, v_qw),
which is what an inverted index computes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from place_recognition.errors import PlaceRecognitionError


@dataclass
class BowVector:
    """Sparse BoW vector: sorted unique word ids and their (L1-normalised) weights."""

    words: np.ndarray  # (m,) int64, sorted, unique
    weights: np.ndarray  # (m,) float64

    def __post_init__(self) -> None:
        self.words = np.asarray(self.words, dtype=np.int64)
        self.weights = np.asarray(self.weights, dtype=np.float64)
        if self.words.shape != self.weights.shape or self.words.ndim != 1:
            raise PlaceRecognitionError("BoW vector: words and weights must be 1-D arrays of one length")
        if len(self.words) > 1 and np.any(np.diff(self.words) <= 0):
            raise PlaceRecognitionError("BoW vector: word ids must be sorted and unique")

    def __len__(self) -> int:
        return len(self.words)

    def dense(self, n_words: int) -> np.ndarray:
        v = np.zeros(n_words)
        v[self.words] = self.weights
        return v


def bow_from_words(words: np.ndarray, idf: np.ndarray) -> BowVector:
    """TF-IDF vector of one image's word occurrences, L1-normalised (DBoW2's TF_IDF + L1)."""
    words = np.asarray(words, dtype=np.int64)
    if len(words) == 0:
        return BowVector(np.zeros(0, np.int64), np.zeros(0))
    u, counts = np.unique(words, return_counts=True)
    w = counts / len(words) * idf[u]
    keep = w > 0
    u, w = u[keep], w[keep]
    total = w.sum()
    return BowVector(u, w / total if total > 0 else w)


def l1_score(a: BowVector, b: BowVector) -> float:
    """Eq. 2: 1 - 0.5 * |a - b|_1, over the union of the words."""
    allw = np.union1d(a.words, b.words)
    va = np.zeros(len(allw))
    vb = np.zeros(len(allw))
    va[np.searchsorted(allw, a.words)] = a.weights
    vb[np.searchsorted(allw, b.words)] = b.weights
    return float(1.0 - 0.5 * np.abs(va - vb).sum())


def subset_bow(bow: BowVector, words: np.ndarray, sel: np.ndarray) -> BowVector:
    """The TF-IDF vector of a subset ``sel`` of an image's features (``words``: each feature's word; ``bow``:
    the whole image's vector, which holds each word's idf up to a common factor), L1-normalised, without
    the vocabulary: equal to :func:`bow_from_words` of the subset's words."""
    words = np.asarray(words, np.int64)
    u, c = np.unique(words, return_counts=True)
    pos = np.searchsorted(u, bow.words)
    if len(bow.words) and (pos.max() >= len(u) or np.any(u[pos] != bow.words)):
        raise ValueError("subset_bow: the vector has words the features do not")
    idf_rel = bow.weights / c[pos]  # (the vector's words are those with idf > 0)
    us, cs = np.unique(words[np.asarray(sel, np.int64)], return_counts=True)
    if not len(bow.words):
        return BowVector(np.zeros(0, np.int64), np.zeros(0))
    j = np.minimum(np.searchsorted(bow.words, us), len(bow.words) - 1)
    keep = bow.words[j] == us  # (words of idf 0 are in no vector)
    w = cs[keep] * idf_rel[j[keep]]
    total = w.sum()
    return BowVector(us[keep], w / total if total > 0 else w)


def sum_score(a: BowVector, b: BowVector) -> float:
    """Eq. 3: 0.5 * sum over common words of (|a_w| + |b_w| - |a_w - b_w|)."""
    common, ia, ib = np.intersect1d(a.words, b.words, assume_unique=True, return_indices=True)
    x, y = a.weights[ia], b.weights[ib]
    return float(0.5 * (np.abs(x) + np.abs(y) - np.abs(x - y)).sum())
