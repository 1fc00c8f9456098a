"""The precision gate relative to the pose's own translation (issue 36, deliver 3): a wide-baseline pose's
predicted error grows with the distance between the cameras; the gate follows it, a short pose keeps the
absolute bound. Each test fails without ``max_sigma_t_rel``."""

import numpy as np

from place_recognition.verification import VerificationParams, verify
from place_recognition.verification.checks import pose_difference
from place_recognition.verification.pipeline import POORLY_CONSTRAINED, _precision_reason, max_sigma_t
from tests.place_recognition.test_verification_checks import K, _matched, _points, _pose


def _information(sigma_t_m: float, sigma_r_deg: float) -> np.ndarray:
    """A 6x6 (rotation, translation) information whose sqrt-trace sigmas are the given ones."""
    return np.diag([3 / np.radians(sigma_r_deg) ** 2] * 3 + [3 / sigma_t_m**2] * 3)


def test_the_translation_bound_is_the_larger_of_the_absolute_and_the_relative():
    p = VerificationParams(max_sigma_t_m=0.05, max_sigma_t_rel=0.05)
    assert max_sigma_t(p, True, 0.5) == 0.05  # a short pose: the absolute bound
    assert abs(max_sigma_t(p, True, 3.0) - 0.15) < 1e-12  # 3 m apart: 5 % of it
    assert max_sigma_t(p, False, 3.0) == p.max_sigma_t_sim3  # Sim(3): its own bound, in map units
    assert max_sigma_t(VerificationParams(max_sigma_t_rel=0.0), True, 3.0) == 0.05  # off
    info = _information(0.10, 1.0)
    assert _precision_reason(info, p, True, 3.0) == ""
    assert _precision_reason(info, p, True, 0.5).startswith(POORLY_CONSTRAINED)
    assert _precision_reason(info, VerificationParams(max_sigma_t_rel=0.0), True, 3.0).startswith(POORLY_CONSTRAINED)
    # the rotation's bound is not relative: 2.5 deg is rejected however far apart the cameras are
    assert _precision_reason(_information(0.10, 2.5), p, True, 3.0).startswith(POORLY_CONSTRAINED)


def _far_scene(seed: int, d: float):
    """A stereo pair 30 deg and ``d`` m apart seeing 30 points 9-16 m away (an 11 cm baseline): a predicted
    translation error of 5-8 cm whatever d is."""
    rng = np.random.default_rng(seed)
    T = _pose(30.0, [0.8 * d, 0.0, 0.6 * d])
    Pb = _points(rng, 30, z=(9.0, 16.0))
    a, b = _matched(rng, Pb @ T[:3, :3].T + T[:3, 3], Pb)
    return a, b, T


REL = VerificationParams(max_sigma_t_rel=0.05)  # the relative gate on (off by default)


def test_a_wide_baseline_pose_known_to_its_share_of_the_distance_is_accepted():
    old = VerificationParams(max_sigma_t_rel=0.0)
    for seed in (1, 2, 3):
        a, b, T = _far_scene(seed, 3.0)
        r0, r = verify(a, b, K, old), verify(a, b, K, REL)
        assert not r0.accepted and r0.reason.startswith(POORLY_CONSTRAINED), r0.reason
        assert r.accepted, r.reason
        sigma = float(np.sqrt(np.trace(np.linalg.inv(r.information)[3:6, 3:6])))
        assert 0.05 < sigma <= 0.05 * 3.0 + 0.02  # over the absolute bound, within the relative one (+ floor)
        assert pose_difference(r.T_ab, T)[0] <= 3 * sigma  # the covariance covers the error


def test_a_short_pose_with_the_same_error_is_still_rejected():
    for seed in (1, 2, 3):
        a, b, _ = _far_scene(seed, 0.5)
        r = verify(a, b, K, REL)
        assert not r.accepted and r.reason.startswith(POORLY_CONSTRAINED), r.reason


def test_a_pose_accepted_beyond_the_absolute_bound_must_be_found_again(monkeypatch):
    """Over ``max_sigma_t_m`` the first search's pose stands only when the second search (near points first)
    finds it too; a second pose 0.8 m away (a height traded against a pitch over a facade: 0.76 m / 2.2 deg
    on a KITTI render, cameras 8 m apart) rejects it as unstable. Within 5 cm the first pose is taken without a second
    search."""
    from place_recognition.verification import VerificationResult
    from place_recognition.verification import pipeline as ver

    def accepted(dy, sigma):
        T = _pose(40.0, [3.0, dy, 7.0])
        return VerificationResult(True, "", T, matches=140, inliers=45, information=_information(sigma, 0.6),
                                  checks={"sigma_t_m": sigma})

    a, b, _ = _far_scene(1, 3.0)
    for first, second, ok in (((0.0, 0.15), (0.8, 0.15), False), ((0.0, 0.15), (0.05, 0.15), True),
                              ((0.0, 0.04), (0.8, 0.15), True)):
        calls = []

        def fake(*args, near_first, first=first, second=second, calls=calls):
            calls.append(near_first)
            return accepted(*(second if near_first else first))

        monkeypatch.setattr(ver, "_estimate", fake)
        r = verify(a, b, K, REL)
        assert r.accepted == ok, r.reason
        if not ok:
            assert r.reason.startswith("unstable"), r.reason
        assert calls == ([False, True] if first[1] > 0.05 else [False])
