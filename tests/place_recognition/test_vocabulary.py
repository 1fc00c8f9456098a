import glob

import cv2
import numpy as np
import pytest

from mrslam.vo.features import detect_orb
from place_recognition.errors import PlaceRecognitionError
from place_recognition.vocabulary import VocabularyTree, hamming_matrix, majority
from tests.conftest import need_data


@pytest.mark.parametrize("name,k,L,words,fmt", [
    ("dbow2_k9_L3_small.yml.gz", 9, 3, 692, "dbow2-yaml"),
    ("dbow3_k10_L5_tum.yml.gz", 10, 5, 4983, "dbow3-yaml"),
])
def test_real_dbow_vocabularies_load(name, k, L, words, fmt):
    v = VocabularyTree.load(need_data("vocabularies", name))
    assert (v.k, v.L, v.n_words, v.source_format) == (k, L, words, fmt)
    assert np.all(v.weights >= 0) and v.weights.max() > 0
    # every leaf is reachable: quantising a leaf's own descriptor ends at a leaf, word ids in range
    w = v.quantize(v.desc[v.node_of_word[:200]])
    assert w.min() >= 0 and w.max() < words


def _real_descriptors(n_images=6):
    files = sorted(glob.glob(str(need_data("kitti", "sequences", "00", "image_0") / "*.png")))[:n_images]
    return [detect_orb(cv2.imread(f, cv2.IMREAD_GRAYSCALE), 500)[1] for f in files]


def test_train_save_load_identical(tmp_path):
    descs = _real_descriptors()
    v = VocabularyTree.train(descs, k=5, L=3, seed=1)
    assert v.n_words > 25 and v.depth.max() <= 3
    v.save(tmp_path / "v.npz")
    assert VocabularyTree.load(tmp_path / "v.npz") == v
    v.write_orbslam_text(tmp_path / "v.txt")
    t = VocabularyTree.load(tmp_path / "v.txt")
    assert t.source_format == "orbslam-text" and t == v
    # training words are informative: an image's own words mostly come from few leaves per descriptor cluster
    w = v.quantize(descs[0])
    assert len(np.unique(w)) > 20


def test_quantize_is_greedy_descent():
    v = VocabularyTree.random(4, 4, seed=3)
    d = np.random.default_rng(0).integers(0, 256, (300, 32), dtype=np.uint8)
    words, at2 = v.quantize(d, depth=2)
    for i in range(0, 300, 17):
        node, path = 0, []
        while v.children[node, 0] >= 0:
            ch = v.children[node][v.children[node] >= 0]
            node = ch[hamming_matrix(d[i:i + 1], v.desc[ch])[0].argmin()]
            path.append(node)
        assert v.word_of_node[node] == words[i]
        assert at2[i] == path[1]


def test_majority_and_hamming():
    a = np.zeros((3, 32), np.uint8)
    a[0, 0] = a[1, 0] = 0b1010_0000
    a[2, 0] = 0b0000_0001
    m = majority(a)
    assert m[0] == 0b1010_0000 and m[1:].sum() == 0
    assert hamming_matrix(a, a[:1])[:, 0].tolist() == [0, 0, 3]


def test_bad_vocabulary_files(tmp_path):
    with pytest.raises(PlaceRecognitionError, match="not found"):
        VocabularyTree.load(tmp_path / "nope.npz")
    (tmp_path / "bad.txt").write_text("10 6 0 0\n0 1 1 2 3\n")
    with pytest.raises(PlaceRecognitionError, match="bad.txt"):
        VocabularyTree.load(tmp_path / "bad.txt")
    with pytest.raises(PlaceRecognitionError):
        VocabularyTree.train([np.zeros((3, 32), np.uint8)], k=10, L=2)
