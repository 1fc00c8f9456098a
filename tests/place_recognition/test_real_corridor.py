"""Real place recognition: the RTAB-Map corridor walked twice, vocabulary trained on other images."""

import glob

import cv2
import numpy as np
import pytest

from mrslam.vo.features import detect_orb
from place_recognition.bow import bow_from_words
from place_recognition.schemes import InProcessFleet
from place_recognition.vocabulary import VocabularyTree
from tests.conftest import need_data


@pytest.fixture(scope="module")
def corridor():
    data = need_data()
    need_data("rtabmap_corridor")
    train = (sorted(glob.glob(str(data / "kitti/sequences/00/image_0/*.png")))
             + sorted(glob.glob(str(data / "euroc/V1_01_micro/mav0/cam0/data/*.png")))[::3]
             + sorted(glob.glob(str(data / "tum_desk/*.png"))))
    descs = [detect_orb(cv2.imread(f, cv2.IMREAD_GRAYSCALE), 1000)[1] for f in train]
    voc = VocabularyTree.train(descs, k=10, L=4, seed=0)
    gt = cv2.imread(str(data / "rtabmap_corridor/samples_GT.bmp"), cv2.IMREAD_GRAYSCALE) > 128
    bows = []
    for i in range(1, 85):
        d = detect_orb(cv2.imread(str(data / f"rtabmap_corridor/samples/{i}.jpg"), cv2.IMREAD_GRAYSCALE), 1000)[1]
        words = voc.quantize(d) if len(d) else np.zeros(0, np.int64)  # frame 46 is a blank wall
        bows.append(bow_from_words(words, voc.weights))
    return voc, bows, gt


@pytest.mark.parametrize("scheme,rank,lo,hi", [
    ("dii", "max", 0.8, 1.0), ("centralized", "max", 0.8, 1.0), ("query_all_gv1", "max", 0.8, 1.0),
    ("dii", "sum", 0.0, 0.8),  # DBoW2's island sum: documented to be worse on dense keyframes
])
def test_corridor_second_pass_finds_first(corridor, scheme, rank, lo, hi):
    voc, bows, gt = corridor
    fleet = InProcessFleet(2, scheme, max_candidates=1, rank=rank)
    for i in range(40):  # robot A walks first
        fleet.add_keyframe(0, i, float(i), bows[i], 104_000)
    hits = total = 0
    for j in range(40, 84):  # robot B walks the corridor again
        res = fleet.add_keyframe(1, j, 100.0 + j, bows[j], 104_000)
        if not gt[j, :40].any():
            continue
        total += 1
        hits += bool(res.candidates) and gt[j, res.candidates[0].frame]
    frac = hits / total
    print(f"corridor {scheme} rank={rank}: {hits}/{total} = {frac:.3f} of B's queries return a ground-truth match")
    assert total >= 40 and lo <= frac <= hi
