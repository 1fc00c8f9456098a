"""The ORB detector's grid bucketing (mrslam.vo.features.bucket) against a plain reference, and detect_orb
asked for very few features."""

import cv2
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mrslam.vo.features import bucket, detect_orb


def _reference(pts, resp, width, height, n, grid):
    """Each cell's strongest (equal responses by index), a fair share each; the rest of n to the strongest left."""
    gx, gy = grid
    cells = {}
    for i, (x, y) in enumerate(pts):
        c = min(int(x * gx / width), gx - 1) + gx * min(int(y * gy / height), gy - 1)
        cells.setdefault(c, []).append(i)
    chosen = set()
    for members in cells.values():
        chosen.update(sorted(members, key=lambda i: (-resp[i], i))[:n // (gx * gy)])
    rest = sorted((i for i in range(len(pts)) if i not in chosen), key=lambda i: (-resp[i], i))
    chosen.update(rest[:max(0, n - len(chosen))])
    return sorted(chosen)


def test_a_crowded_cell_keeps_its_share_and_a_sparse_one_gives_its_rest_to_the_strongest():
    # a 2 x 1 grid over 100 x 10 px: 6 points on the left, strongest first, 1 on the right, the weakest of all
    pts = np.array([[10, 5], [20, 5], [30, 5], [40, 5], [11, 5], [12, 5], [90, 5]], float)
    resp = np.array([9.0, 8.0, 7.0, 6.0, 5.0, 4.0, 1.0])
    assert bucket(pts, resp, 100, 10, 4, (2, 1)).tolist() == [0, 1, 2, 6]  # left 2, right 1, the 3rd left tops up
    assert bucket(pts, resp, 100, 10, 2, (2, 1)).tolist() == [0, 6]  # one each: the weak right point stays


def test_equal_responses_are_taken_in_index_order():
    pts = np.array([[5, 5]] * 5, float)
    resp = np.array([1.0, 2.0, 2.0, 2.0, 0.5])
    assert bucket(pts, resp, 10, 10, 3, (1, 1)).tolist() == [1, 2, 3]
    assert bucket(pts, resp, 10, 10, 2, (1, 1)).tolist() == [1, 2]


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 300), st.integers(1, 120), st.sampled_from([(8, 4), (3, 2), (1, 1)]))
def test_bucket_matches_the_reference(seed, n_points, n, grid):
    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(0, 640, n_points), rng.uniform(0, 200, n_points)])
    pts[rng.random(n_points) < 0.5, 0] *= 0.2  # crowd the left
    resp = rng.integers(0, 6, n_points).astype(float)  # many equal responses
    got = bucket(pts, resp, 640, 200, n, grid)
    assert got.tolist() == _reference(pts.tolist(), resp.tolist(), 640, 200, n, grid)
    assert len(got) == min(n, n_points)


def test_detect_orb_keeps_one_feature_or_none_when_asked_for_so_few():
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur((rng.random((120, 160)) * 255).astype(np.uint8), (3, 3), 0)
    one, d1 = detect_orb(img, 1)
    assert isinstance(one, list) and len(one) == 1 and d1.shape == (1, 32)
    none, d0 = detect_orb(img, 0)
    assert none == [] and d0.shape[0] == 0
