"""Vocabulary training from images or a sequence's frames, written once (``mrslam vocab train``, the demo,
and the default vocabulary of a run or protocol: trained on the frames it will see)."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from mrslam.errors import FleetError
from mrslam.vo.features import detect_orb
from place_recognition.vocabulary import VocabularyTree


def descriptors_of(images, n_features: int = 1000, progress: Callable | None = None) -> list:
    """ORB descriptors of each image: ``images`` holds paths or (sequence, frame id) pairs."""
    from mrslam.io import read_grey

    out = []
    items = list(images)
    for item in progress(items, total=len(items), desc="features") if progress else items:
        img = item[0].read(item[1]).left if isinstance(item, tuple) else read_grey(item)
        out.append(detect_orb(img, n_features)[1])
    return out


def train(descs: list, k: int, L: int, seed: int = 0) -> VocabularyTree:
    return VocabularyTree.train(descs, k=k, L=L, seed=seed)


def default_vocabulary(seq, cfg, cache_dir: Path, log, frames=None, max_images: int = 150) -> Path:
    """The configured vocabulary, else one trained on up to ``max_images`` of ``frames`` (default: every frame
    of the sequence; only frames that exist), cached in ``cache_dir`` under a name that says what it holds."""
    import numpy as np

    pr = cfg.place_recognition
    if pr.vocabulary:
        p = Path(pr.vocabulary)
        if not p.is_file():
            raise FleetError(f"{p}: vocabulary file not found")
        return p
    k, L = pr.vocab_k, min(pr.vocab_levels, 5)
    have = set(int(i) for i in seq.frame_ids)
    ids = np.array(sorted(have if frames is None else have & {int(f) for f in frames}), np.int64)
    if not len(ids):
        raise FleetError(f"{seq.root}: no frames to train a vocabulary on")
    span = f"{ids[0]}-{ids[-1]}" if frames is not None else "all"
    ids = ids[:: max(1, len(ids) // max_images)]
    p = Path(cache_dir) / f".mrslam-vocabulary-{Path(seq.root).name}-{seq.sequence}-{span}-k{k}L{L}.npz"
    if not p.is_file():
        t = time.perf_counter()
        train(descriptors_of([(seq, int(i)) for i in ids]), k, L).save(p)
        log(f"vocabulary trained on {len(ids)} frames of the sequence (k={k}, L={L}) in "
            f"{time.perf_counter() - t:.0f} s -> {p}")
    return p
