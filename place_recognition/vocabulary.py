"""Vocabulary tree for 256-bit binary (ORB) descriptors.

Training is hierarchical k-medians (k-means++ seeding on Hamming distance,
bitwise-majority centres), as in DBoW2; leaves are the words, each with an
idf weight. Formats:

* our own ``.npz`` (``mrslam-vocab-1``): flat node arrays, loads in well under
  a second even for a 1e6-word tree;
* DBoW2 and DBoW3 YAML (``.yml`` / ``.yml.gz``), read;
* ORB-SLAM's text format (``ORBvoc.txt``), read and written.

Quantisation descends the tree for all descriptors at once (vectorised over
descriptors and children), returning leaf word ids and, optionally, the
ancestor node at a chosen depth (DBoW2's direct index, used by matching).
"""

from __future__ import annotations

import gzip
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from place_recognition.errors import PlaceRecognitionError

DESC_BYTES = 32
FORMAT_TAG = "mrslam-vocab-1"


def as_descriptors(d: np.ndarray, what: str = "descriptors") -> np.ndarray:
    d = np.ascontiguousarray(d)
    if d.ndim != 2 or d.shape[1] != DESC_BYTES or d.dtype != np.uint8:
        raise PlaceRecognitionError(f"{what}: expected (N, 32) uint8 ORB descriptors, got {d.shape} {d.dtype}")
    return d


def hamming_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) Hamming distances between two sets of 32-byte descriptors."""
    a64 = np.ascontiguousarray(a).view(np.uint64)
    b64 = np.ascontiguousarray(b).view(np.uint64)
    return np.bitwise_count(a64[:, None, :] ^ b64[None, :, :]).sum(axis=-1, dtype=np.int32)


def majority(desc: np.ndarray) -> np.ndarray:
    """Bitwise-majority centre of a set of binary descriptors (DBoW2's mean for ORB)."""
    bits = np.unpackbits(desc, axis=1)
    return np.packbits(bits.sum(axis=0) * 2 >= len(desc)).astype(np.uint8)


def _kmedians(desc: np.ndarray, k: int, rng: np.random.Generator, iters: int = 10) -> np.ndarray:
    """Cluster labels of ``desc`` into at most k clusters (k-means++ seeding, k-medians)."""
    n = len(desc)
    if n <= k:
        return np.arange(n)
    centres = [desc[rng.integers(n)]]
    dmin = hamming_matrix(desc, np.asarray(centres)).min(axis=1).astype(np.float64)
    for _ in range(1, k):
        w = dmin**2
        tot = w.sum()
        if tot <= 0:
            break
        c = desc[rng.choice(n, p=w / tot)]
        centres.append(c)
        dmin = np.minimum(dmin, hamming_matrix(desc, c[None])[:, 0])
    C = np.asarray(centres)
    labels = hamming_matrix(desc, C).argmin(axis=1)
    for _ in range(iters):
        C = np.asarray([majority(desc[labels == j]) if np.any(labels == j) else C[j] for j in range(len(C))])
        new = hamming_matrix(desc, C).argmin(axis=1)
        if np.array_equal(new, labels):
            break
        labels = new
    # drop empty clusters, relabel 0..m-1
    _, labels = np.unique(labels, return_inverse=True)
    return labels


@dataclass
class VocabularyTree:
    """A k-ary vocabulary tree. Node 0 is the root (no descriptor)."""

    k: int
    L: int
    desc: np.ndarray  # (M, 32) uint8 node descriptors
    parent: np.ndarray  # (M,) int32, -1 for the root
    children: np.ndarray  # (M, k) int32, -1 padded
    word_of_node: np.ndarray  # (M,) int32, -1 for internal nodes
    node_of_word: np.ndarray  # (W,) int32
    weights: np.ndarray  # (W,) float64 idf
    depth: np.ndarray  # (M,) int16, root 0
    source_format: str = FORMAT_TAG

    # ------------------------------------------------------------------ basics
    @property
    def n_words(self) -> int:
        return len(self.node_of_word)

    @property
    def n_nodes(self) -> int:
        return len(self.desc)

    def info(self) -> dict:
        return {"k": self.k, "L": self.L, "words": self.n_words, "nodes": self.n_nodes,
                "format": self.source_format}

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, VocabularyTree):
            return NotImplemented
        return (self.k == other.k and self.L == other.L
                and all(np.array_equal(getattr(self, f), getattr(other, f))
                        for f in ("desc", "parent", "children", "word_of_node", "node_of_word", "weights")))

    @classmethod
    def from_parents(cls, k: int, L: int, desc: np.ndarray, parent: np.ndarray, leaf_words: np.ndarray,
                     weights: np.ndarray, source_format: str) -> VocabularyTree:
        """Build from a node list (root first) with parents and per-node word ids (-1 = internal)."""
        M = len(desc)
        parent = np.asarray(parent, dtype=np.int32)
        if M == 0 or parent[0] != -1 or np.any(parent[1:] < 0) or np.any(parent[1:] >= np.arange(1, M)):
            raise PlaceRecognitionError(f"{source_format}: nodes must list parents before children")
        order = np.argsort(parent[1:], kind="stable") + 1
        counts = np.bincount(parent[1:], minlength=M)
        if counts.max(initial=0) > k:
            raise PlaceRecognitionError(f"{source_format}: a node has {counts.max()} children, more than k={k}")
        children = np.full((M, k), -1, dtype=np.int32)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        par_sorted = parent[order]
        slot = np.arange(len(order)) - starts[par_sorted]
        children[par_sorted, slot] = order
        depth = np.zeros(M, dtype=np.int16)
        for i in range(1, M):  # parents precede children
            depth[i] = depth[parent[i]] + 1
        if depth.max() > L:
            raise PlaceRecognitionError(f"{source_format}: tree is deeper ({depth.max()}) than L={L}")
        word_of_node = np.asarray(leaf_words, dtype=np.int32)
        is_leaf = counts == 0
        is_leaf[0] = M == 1
        if np.any(word_of_node[is_leaf] < 0):
            raise PlaceRecognitionError(f"{source_format}: a leaf node has no word id")
        W = int(word_of_node.max()) + 1 if np.any(word_of_node >= 0) else 0
        node_of_word = np.full(W, -1, dtype=np.int32)
        node_of_word[word_of_node[word_of_node >= 0]] = np.flatnonzero(word_of_node >= 0)
        if np.any(node_of_word < 0):
            raise PlaceRecognitionError(f"{source_format}: word ids are not contiguous 0..{W - 1}")
        weights = np.asarray(weights, dtype=np.float64)
        if len(weights) != W:
            raise PlaceRecognitionError(f"{source_format}: {len(weights)} weights for {W} words")
        return cls(k, L, np.ascontiguousarray(desc, dtype=np.uint8), parent, children, word_of_node,
                   node_of_word, weights, depth, source_format)

    # ------------------------------------------------------------------ training
    @classmethod
    def train(cls, descriptors_per_image: list[np.ndarray], k: int = 10, L: int = 6, seed: int = 0,
              iters: int = 10) -> VocabularyTree:
        """Hierarchical k-medians on all descriptors; idf from the per-image word occurrences."""
        if k < 2 or L < 1:
            raise PlaceRecognitionError(f"vocabulary: need k >= 2 and L >= 1, got k={k}, L={L}")
        imgs = [as_descriptors(d, f"training image {i}") for i, d in enumerate(descriptors_per_image)]
        alld = np.concatenate(imgs) if imgs else np.zeros((0, 32), np.uint8)
        if len(alld) < k:
            raise PlaceRecognitionError(f"vocabulary: {len(alld)} training descriptors, need at least k={k}")
        rng = np.random.default_rng(seed)
        desc = [np.zeros(DESC_BYTES, np.uint8)]
        parent = [-1]
        members = {0: np.arange(len(alld))}
        frontier = [0]
        for _level in range(L):
            nxt = []
            for node in frontier:
                idx = members.pop(node)
                if len(idx) == 0:
                    continue
                labels = _kmedians(alld[idx], k, rng, iters)
                if labels.max() == 0 and len(idx) > 1 and _level > 0:
                    members[node] = idx  # cannot split further: stays a leaf
                    continue
                for j in range(labels.max() + 1):
                    sub = idx[labels == j]
                    cid = len(desc)
                    desc.append(majority(alld[sub]))
                    parent.append(node)
                    members[cid] = sub
                    nxt.append(cid)
            frontier = nxt
        M = len(desc)
        parent_a = np.asarray(parent, np.int32)
        has_child = np.zeros(M, bool)
        has_child[parent_a[1:]] = True
        leaves = np.flatnonzero(~has_child)
        word_of_node = np.full(M, -1, np.int32)
        word_of_node[leaves] = np.arange(len(leaves))
        tree = cls.from_parents(k, L, np.asarray(desc), parent_a, word_of_node, np.ones(len(leaves)), FORMAT_TAG)
        tree.set_idf(imgs)
        return tree

    def set_idf(self, descriptors_per_image: list[np.ndarray]) -> None:
        """idf_w = log(N / N_w), N images, N_w images containing word w (unseen words: log N)."""
        N = len(descriptors_per_image)
        nw = np.zeros(self.n_words, np.int64)
        for d in descriptors_per_image:
            if len(d):
                nw[np.unique(self.quantize(d))] += 1
        self.weights = np.where(nw > 0, np.log(N / np.maximum(nw, 1)), math.log(max(N, 1)))

    @classmethod
    def random(cls, k: int, L: int, seed: int = 0) -> VocabularyTree:
        """A complete random tree (k^L words): for timing and tests, not for recognition."""
        rng = np.random.default_rng(seed)
        level_sizes = [k**d for d in range(L + 1)]
        M = sum(level_sizes)
        parent = np.empty(M, np.int32)
        parent[0] = -1
        start = 1
        prev_start = 0
        for d in range(1, L + 1):
            n = level_sizes[d]
            parent[start:start + n] = prev_start + np.arange(n) // k
            prev_start, start = start, start + n
        word_of_node = np.full(M, -1, np.int32)
        word_of_node[M - level_sizes[L]:] = np.arange(level_sizes[L])
        desc = rng.integers(0, 256, (M, DESC_BYTES), dtype=np.uint8)
        desc[0] = 0
        weights = rng.uniform(0.5, 5.0, level_sizes[L])
        return cls.from_parents(k, L, desc, parent, word_of_node, weights, "random")

    # ------------------------------------------------------------------ quantisation
    def quantize(self, descriptors: np.ndarray, depth: int | None = None) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Leaf word id of each descriptor; with ``depth``, also the ancestor node at that depth.

        A leaf shallower than ``depth`` is its own ancestor at that depth.
        """
        d = as_descriptors(descriptors)
        n = len(d)
        q64 = d.view(np.uint64)  # (n, 4)
        d64 = self.desc.view(np.uint64)
        cur = np.zeros(n, dtype=np.int64)
        at_depth = np.zeros(n, dtype=np.int64) if depth is not None else None
        rows = np.arange(n)
        for lev in range(self.L):
            ch = self.children[cur]  # (n, k)
            active = ch[:, 0] >= 0
            if not active.any():
                break
            full = bool(active.all())
            ia = rows if full else rows[active]
            cha = ch if full else ch[active]
            g = np.take(d64, np.maximum(cha, 0), axis=0)  # (m, k, 4)
            g ^= q64[ia, None, :]
            x = np.bitwise_count(g, out=g)
            dist = x[..., 0] + x[..., 1]
            dist += x[..., 2]
            dist += x[..., 3]
            dist[cha < 0] = 1 << 20
            cur[ia] = cha[np.arange(len(ia)), dist.argmin(axis=1)]
            if depth is not None and lev + 1 == depth:
                at_depth[:] = cur
        words = self.word_of_node[cur].astype(np.int64)
        if depth is None:
            return words
        if depth == 0:
            at_depth[:] = 0
        elif depth > self.L or not np.any(at_depth):
            at_depth[:] = np.where(at_depth == 0, cur, at_depth)
        at_depth = np.where(self.depth[cur] < depth, cur, at_depth)
        return words, at_depth

    # ------------------------------------------------------------------ io
    def save(self, path: str | Path) -> None:
        """Write our binary format (uncompressed npz; written atomically)."""
        import os
        import tempfile

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz")
        os.close(fd)
        try:
            np.savez(tmp, format=np.array(FORMAT_TAG), k=np.int64(self.k), L=np.int64(self.L), desc=self.desc,
                     parent=self.parent, children=self.children, word_of_node=self.word_of_node,
                     node_of_word=self.node_of_word, weights=self.weights, depth=self.depth)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls, path: str | Path) -> VocabularyTree:
        """Load any supported format, detected from the content."""
        path = Path(path)
        if not path.is_file():
            raise PlaceRecognitionError(f"{path}: vocabulary file not found")
        with open(path, "rb") as fh:
            head = fh.read(4)
        if head.startswith(b"PK"):
            return cls._load_npz(path)
        raw = gzip.open(path, "rb").read() if head[:2] == b"\x1f\x8b" else path.read_bytes()
        try:
            text = raw.decode("ascii")
        except UnicodeDecodeError:
            raise PlaceRecognitionError(f"{path}: not a vocabulary (neither npz nor text)") from None
        if "vocabulary:" in text[:200] or text.startswith("%YAML"):
            return cls._parse_dbow_yaml(text, path)
        return cls._parse_orbslam_text(text, path)

    @classmethod
    def _load_npz(cls, path: Path) -> VocabularyTree:
        try:
            z = np.load(path, allow_pickle=False)
            if str(z["format"]) != FORMAT_TAG:
                raise PlaceRecognitionError(f"{path}: unknown vocabulary format {z['format']}")
            return cls(int(z["k"]), int(z["L"]), z["desc"], z["parent"], z["children"], z["word_of_node"],
                       z["node_of_word"], z["weights"], z["depth"], FORMAT_TAG)
        except (KeyError, ValueError, OSError) as e:
            raise PlaceRecognitionError(f"{path}: corrupt vocabulary file ({e})") from None

    @classmethod
    def _parse_dbow_yaml(cls, text: str, path: Path) -> VocabularyTree:
        def header(name: str) -> int:
            m = re.search(rf"^\s*{name}:\s*(-?\d+)", text, re.M)
            if not m:
                raise PlaceRecognitionError(f"{path}: DBoW YAML without '{name}'")
            return int(m.group(1))

        k, L = header("k"), header("L")
        node_re = re.compile(r"nodeId:\s*(\d+),\s*parentId:\s*(\d+),\s*weight:\s*([-+0-9.eE]+)\s*,\s*"
                             r"descriptor:\s*\"([0-9 ]*)\"")
        ids, parents, w, descs = [], [], [], []
        fmt = "dbow2-yaml"
        for m in node_re.finditer(text):
            ids.append(int(m.group(1)))
            parents.append(int(m.group(2)))
            w.append(float(m.group(3)))
            vals = m.group(4).split()
            if len(vals) == DESC_BYTES + 2 and vals[1] == str(DESC_BYTES):  # DBoW3: "type cols bytes..."
                vals = vals[2:]
                fmt = "dbow3-yaml"
            if len(vals) != DESC_BYTES:
                raise PlaceRecognitionError(f"{path}: node {ids[-1]} has a {len(vals)}-byte descriptor, need 32")
            descs.append([int(v) for v in vals])
        if not ids:
            raise PlaceRecognitionError(f"{path}: DBoW YAML with no nodes")
        words = re.findall(r"wordId:\s*(\d+),\s*nodeId:\s*(\d+)", text)
        M = max(ids) + 1
        if sorted(ids) != list(range(1, M)):
            raise PlaceRecognitionError(f"{path}: node ids are not 1..{M - 1}")
        desc = np.zeros((M, DESC_BYTES), np.uint8)
        parent = np.full(M, -1, np.int64)
        nweight = np.zeros(M)
        ia = np.asarray(ids)
        desc[ia] = np.asarray(descs, dtype=np.uint8)
        parent[ia] = parents
        nweight[ia] = w
        word_of_node = np.full(M, -1, np.int32)
        for wid, nid in words:
            word_of_node[int(nid)] = int(wid)
        weights = np.zeros(len(words))
        wn = word_of_node >= 0
        weights[word_of_node[wn]] = nweight[wn]
        return cls.from_parents(k, L, desc, parent, word_of_node, weights, fmt)

    @classmethod
    def _parse_orbslam_text(cls, text: str, path: Path) -> VocabularyTree:
        lines = text.split("\n", 1)
        head = lines[0].split()
        if len(head) < 2:
            raise PlaceRecognitionError(f"{path}: not an ORB-SLAM text vocabulary (first line: k L scoring weighting)")
        try:
            k, L = int(head[0]), int(head[1])
            body = np.array((lines[1] if len(lines) > 1 else "").split(), dtype=np.float64)
        except ValueError:
            raise PlaceRecognitionError(f"{path}: not an ORB-SLAM text vocabulary (non-numeric field)") from None
        cols = 2 + DESC_BYTES + 1
        if body.size % cols:
            raise PlaceRecognitionError(f"{path}: node lines must have {cols} fields (parent isLeaf 32 bytes weight)")
        a = body.reshape(-1, cols)
        M = len(a) + 1
        parent = np.concatenate([[-1], a[:, 0].astype(np.int64)])
        is_leaf = np.concatenate([[False], a[:, 1] > 0])
        desc = np.zeros((M, DESC_BYTES), np.uint8)
        desc[1:] = a[:, 2:2 + DESC_BYTES].astype(np.uint8)
        word_of_node = np.full(M, -1, np.int32)
        word_of_node[is_leaf] = np.arange(int(is_leaf.sum()))
        weights = a[is_leaf[1:], -1]
        return cls.from_parents(k, L, desc, parent, word_of_node, weights, "orbslam-text")

    def write_orbslam_text(self, path: str | Path) -> None:
        """Write ORB-SLAM's text format (k L scoring weighting; parent isLeaf bytes weight per node)."""
        M = self.n_nodes
        w = np.zeros(M)
        leaf = self.word_of_node >= 0
        w[leaf] = self.weights[self.word_of_node[leaf]]
        rows = [f"{self.k} {self.L} 0 0"]
        for i in range(1, M):
            rows.append(f"{self.parent[i]} {int(leaf[i])} " + " ".join(map(str, self.desc[i])) + f" {float(w[i])!r}")
        Path(path).write_text("\n".join(rows) + "\n")
