"""Verification on the REAL EuRoC V1_01 revisits (../shared/data/euroc/V1_01_sparse), and which ground truth
the images support.

The sparse folder's ground truth (EuRoC's state_groundtruth_estimate0, body frame) through cam0's T_BS puts
the verified matches several pixels off their epipolar lines; evo's V1_01 ground truth (V1_01_micro's
groundtruth_tum.txt, a constant 5.6 deg from it) puts them within a pixel. Accuracy is measured against the
one the images support (benchmarks/bench_real_revisits.py prints both).
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import need_data


@pytest.fixture(scope="module")
def revisits():
    from mrslam.config import Config
    from mrslam.io import EurocSequence
    from mrslam.io.euroc import interpolate
    from mrslam.io.trajectory import read_tum
    from mrslam.keyframes import as_received, frame_features, payload_of, verification_params
    from place_recognition.schemes import second_round_due
    from place_recognition.verification import verify

    d = need_data("euroc", "V1_01_sparse")
    evo_file = need_data("euroc", "V1_01_micro", "groundtruth_tum.txt")
    seq = EurocSequence.open(d)
    ids = seq.frame_ids
    refs = {}
    for name, traj in (("body", seq.groundtruth_body()), ("evo", read_tum(evo_file))):
        P, ok = interpolate(traj, seq.times[ids], max_gap=0.1)
        assert ok.all(), name
        refs[name] = {int(i): p @ seq.T_body_cam for i, p in zip(ids, P, strict=True)}
    pairs = [tuple(int(x) for x in line.split()[:2]) for line in (d / "revisit_pairs.txt").read_text().splitlines()
             if line.strip() and not line.startswith("#")]
    cfg = Config()
    feats = {i: frame_features(seq, i, cfg) for i in sorted({x for p in pairs for x in p})}
    # the query side as the candidate's robot receives it: the default (lean) full query, and the second
    # round's larger one after a lean rejection with enough inliers (the fleet's progressive full query)
    pay = payload_of(cfg)
    assert pay.kind == "lean" and pay.second_round > 0
    lean = {i: as_received(f, seq.calib.K, pay) for i, f in feats.items()}
    full = {i: as_received(f, seq.calib.K, pay.second) for i, f in feats.items()}
    params = verification_params(cfg)

    def as_fleet(a: int, b: int):
        r = verify(feats[a], lean[b], seq.calib.K, params)
        if second_round_due(r.accepted, r.inliers, pay.second_round):
            r = verify(feats[a], full[b], seq.calib.K, params)
            r.second_round = True
        return r

    res = {p: as_fleet(*p) for p in pairs}
    return seq, refs, feats, as_fleet, res


@pytest.fixture(scope="module")
def full_payload(revisits):
    """The same pairs with every feature (the epipolar test below wants many matches per pair)."""
    from mrslam.config import Config
    from mrslam.keyframes import verification_params
    from place_recognition.verification import verify

    seq, _refs, feats, _sent, res = revisits
    return {p: verify(feats[p[0]], feats[p[1]], seq.calib.K, verification_params(Config())) for p in res}


def test_the_images_support_evos_ground_truth_not_the_body_files(revisits, full_payload):
    from mrslam.metrics import sampson_distances

    seq, refs, feats, _sent, _res = revisits
    res = full_payload
    med = {"body": [], "evo": [], "ours": []}
    for (i, j), r in res.items():
        if not r.accepted or r.inliers < 150:  # many matches: an epipolar test that can tell poses apart
            continue
        xa, xb = feats[i].keypoints[r.pairs[:, 0]], feats[j].keypoints[r.pairs[:, 1]]
        med["ours"].append(np.median(sampson_distances(r.T_ab, seq.calib.K, xa, xb)))
        for name, P in refs.items():
            G = np.linalg.inv(P[i]) @ P[j]
            med[name].append(np.median(sampson_distances(G, seq.calib.K, xa, xb)))
    assert len(med["ours"]) >= 20
    assert np.median(med["ours"]) < 0.8
    assert np.median(med["evo"]) < 1.2, np.median(med["evo"])
    assert np.median(med["body"]) > 3.0, np.median(med["body"])


def _errors(refs, res):
    from mrslam.metrics import rotation_angle_deg

    P = refs["evo"]
    out = {}
    for (i, j), r in res.items():
        if r.accepted:
            E = np.linalg.inv(np.linalg.inv(P[i]) @ P[j]) @ r.T_ab
            cov = np.linalg.inv(r.information)
            out[(i, j)] = (float(np.linalg.norm(E[:3, 3])), rotation_angle_deg(E[:3, :3]),
                           float(np.sqrt(np.trace(cov[3:6, 3:6]))))
    return out


def test_accepted_real_revisits_against_the_supported_ground_truth(revisits, full_payload):
    """Right when it says yes, with the default (progressive lean) full query and the default precision gate:
    of the 54 listed pairs, at least 60 % accepted, at least 90 % of those within 5 cm and 1.5 deg of evo's
    ground truth, none off by more than 0.3 m or 3 deg, and the verification's information predicting the
    error (measured / predicted sigma near 1). With every feature, at least 60 % at the same precision."""
    _seq, refs, _feats, _fleet, res = revisits
    second = [p for p, r in res.items() if getattr(r, "second_round", False)]
    assert second and len(second) < len(res) / 2, second  # the complete query only after some rejections
    for name, results, share in (("lean", res, 0.6), ("full", full_payload, 0.6)):
        e = _errors(refs, results)
        within = [k for k, (t, r, _s) in e.items() if t < 0.05 and r < 1.5]
        wrong = [k for k, (t, r, _s) in e.items() if t > 0.3 or r > 3.0]
        assert len(e) >= share * len(results), (name, len(e), len(results))
        assert len(within) >= 0.9 * len(e), (name, len(within), len(e))
        assert not wrong, (name, wrong)
        z = np.median([t / s for t, _r, s in e.values()])
        assert 0.5 < z < 2.0, (name, z)


def test_unrelated_real_places_are_rejected(revisits):
    """Frames more than 3 m apart or looking more than 90 deg apart (by ground truth) are not the same place,
    the progressive full query's second round included."""
    _seq, refs, feats, as_fleet, _res = revisits
    P = refs["evo"]
    ids = sorted(feats)
    far = [(a, b) for a in ids for b in ids if a < b
           and (np.linalg.norm(P[a][:3, 3] - P[b][:3, 3]) > 3.0 or P[a][:3, 2] @ P[b][:3, 2] < 0.0)]
    assert len(far) > 100
    accepted = [(a, b) for a, b in far[::4] if as_fleet(a, b).accepted]
    assert not accepted, accepted
