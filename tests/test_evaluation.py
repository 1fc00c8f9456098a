import numpy as np

from mrslam.eval.matches import Match, relative_precision, relative_recall
from mrslam.eval.run_eval import rpe


def test_relative_recall_is_symmetrised_and_windowed():
    ref = [Match(0, 10.0, 1, 50.0), Match(0, 20.0, 2, 70.0), Match(1, 5.0, 2, 8.0)]
    test = [Match(1, 51.5, 0, 11.0),  # the first reference match seen from the other side, within 2 s
            Match(0, 23.0, 2, 70.0),  # 3 s off: not the second
            Match(2, 8.0, 1, 5.0)]  # the third, reversed
    assert relative_recall(test, ref, 2.0) == 2 / 3
    assert relative_precision(test, ref, 2.0) == 2 / 3
    assert relative_recall(test, ref, 3.0) == 1.0
    assert np.isnan(relative_recall(test, [], 2.0))
    # a match between other robots never counts
    assert relative_recall([Match(0, 10.0, 2, 50.0)], [Match(0, 10.0, 1, 50.0)], 2.0) == 0.0


def test_rpe_of_a_trajectory_with_a_known_per_frame_error():
    n = 20
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, 0, 3] = np.arange(n) * 1.0
    est = gt.copy()
    est[:, 0, 3] = np.arange(n) * 1.1  # 0.1 m too far every frame
    r = rpe(np.arange(n), est, gt)
    assert r["pairs"] == n - 1 and abs(r["t_rmse_m"] - 0.1) < 1e-9 and r["r_rmse_deg"] < 1e-6
    # frames that are not consecutive are not paired
    assert rpe(np.array([0, 2, 4]), est[:3], gt[:3])["pairs"] == 0
