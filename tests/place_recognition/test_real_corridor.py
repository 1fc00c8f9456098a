"""Real place recognition: the RTAB-Map corridor walked twice, vocabulary trained on other images."""

import glob

import cv2
import numpy as np
import pytest

from mrslam.vo.features import detect_orb
from place_recognition.bow import bow_from_words
from place_recognition.schemes import InProcessFleet, Selection
from place_recognition.verification import FrameFeatures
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


NO_FEATURES = FrameFeatures(np.zeros((0, 2)), np.zeros(0, np.int8), np.zeros((0, 32), np.uint8), np.zeros((0, 3)))


def _second_pass(bows, gt, scheme, rank) -> tuple[int, int]:
    """Robot A walks the corridor, robot B walks it again: how many of B's queries (with a ground-truth match
    in A's pass) get a ground-truth match as their candidate."""
    fleet = InProcessFleet(2, scheme, selection=Selection(max_candidates=1, rank=rank))
    for i in range(40):
        fleet.add_keyframe(0, i, float(i), bows[i], NO_FEATURES)
    hits = total = 0
    for j in range(40, 84):
        res = fleet.add_keyframe(1, j, 100.0 + j, bows[j], NO_FEATURES)
        if not gt[j, :40].any():
            continue
        total += 1
        hits += bool(res.verifications) and gt[j, res.verifications[0].cand_kf]
    return hits, total


@pytest.mark.parametrize("scheme", ["dii", "centralized", "query_all_gv1"])
def test_corridor_second_pass_finds_first(corridor, scheme):
    voc, bows, gt = corridor
    hits, total = _second_pass(bows, gt, scheme, "max")
    print(f"corridor {scheme} rank=max: {hits}/{total} = {hits / total:.3f} of B's queries return a ground-truth match")
    assert total >= 40 and hits / total >= 0.8


def test_corridor_island_sum_ranks_worse_than_max(corridor):
    """DBoW2's island sum favours long stretches of weak similarity on dense keyframes: measurably worse than
    the maximum, yet far better than chance."""
    voc, bows, gt = corridor
    h_sum, total = _second_pass(bows, gt, "dii", "sum")
    h_max, _ = _second_pass(bows, gt, "dii", "max")
    print(f"corridor dii: rank=sum {h_sum}/{total}, rank=max {h_max}/{total}")
    assert h_sum < h_max - 0.1 * total
    assert h_sum >= 0.2 * total
