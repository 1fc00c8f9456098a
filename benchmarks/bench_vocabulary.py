"""Vocabulary tree: loading a 1e6-word tree and quantising 2000 ORB descriptors.

Targets (issue 5): load under 0.5 s (DBoW2's text format needs about 12 s),
quantise 2000 descriptors in under 5 ms. The tree is random (k=10, L=6,
1e6 words): timing depends on shape, not on the descriptors' content.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
from _common import save, timeit

from place_recognition.vocabulary import VocabularyTree


def main() -> None:
    tree = VocabularyTree.random(10, 6, seed=0)
    with tempfile.TemporaryDirectory() as d:
        npz = Path(d) / "voc.npz"
        txt = Path(d) / "ORBvoc.txt"
        tree.save(npz)
        load_npz = timeit(lambda: VocabularyTree.load(npz), repeat=5, warmup=1)
        tree.write_orbslam_text(txt)
        t0 = time.perf_counter()
        back = VocabularyTree.load(txt)
        load_txt = time.perf_counter() - t0
        assert back.n_words == tree.n_words
        size_npz, size_txt = npz.stat().st_size, txt.stat().st_size
    desc = np.random.default_rng(1).integers(0, 256, (2000, 32), dtype=np.uint8)
    quant = timeit(lambda: tree.quantize(desc), repeat=50)
    quant_lvl = timeit(lambda: tree.quantize(desc, depth=4), repeat=50)
    res = {
        "tree": tree.info(),
        "load_npz_s": load_npz["median_s"], "load_orbslam_text_s": load_txt,
        "load_speedup_vs_text": load_txt / load_npz["median_s"],
        "npz_bytes": size_npz, "text_bytes": size_txt,
        "quantize_2000_ms": quant["median_s"] * 1e3, "quantize_2000_with_level_ms": quant_lvl["median_s"] * 1e3,
    }
    print(f"1e6-word tree ({tree.n_words} words, {tree.n_nodes} nodes)")
    print(f"  load npz       {res['load_npz_s']:.3f} s   (target < 0.5 s)")
    print(f"  load ORBvoc.txt {load_txt:.2f} s   ({res['load_speedup_vs_text']:.0f}x slower)")
    print(f"  quantise 2000  {res['quantize_2000_ms']:.2f} ms  (target < 5 ms); with level-4 nodes "
          f"{res['quantize_2000_with_level_ms']:.2f} ms")
    save("vocabulary", res)


if __name__ == "__main__":
    main()
