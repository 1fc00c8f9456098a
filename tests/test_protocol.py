"""`mrslam bench protocol` on a small synthetic sequence: trials, all schemes, resumable, figures."""

import json

import numpy as np
import pytest

from mrslam.config import Config
from mrslam.errors import FleetError
from mrslam.eval.protocol import (
    SchemeTrial,
    TrialRecord,
    VerificationStore,
    parse_counts,
    pooled_accuracy,
    run_protocol,
    summarise,
)
from mrslam.eval.protocol.records import to_dict
from tests.conftest import city_view


def test_parse_counts():
    assert parse_counts("2..5") == [2, 3, 4, 5] and parse_counts("2,5,10") == [2, 5, 10]


def test_protocol_small(tmp_path, monkeypatch, city):
    # every score the replay takes from the sweep's (SweepScores) is computed the index's own way too, and a
    # difference fails the trial
    monkeypatch.setenv("MRSLAM_CHECK_SWEEP", "1")
    city_view(city, tmp_path / "data", range(0, 120))  # the demo's city, frames 0-119 (rendered once per run)
    cfg = Config()
    cfg.revisits.min_gap_frames = 0  # on 120 frames: neighbouring parts share their boundary
    cfg.place_recognition.vocab_levels = 4  # the default vocabulary, trained here: 10^4 words (10^5: 21 s more)
    logs = []
    s = run_protocol(str(tmp_path / "data"), "00", tmp_path / "p", cfg, parts=3, robots=[2], trials=2,
                     variants=("dii_k2", "dii_lean", "dii_lean_b36000"), log=logs.append)
    assert sorted(p.name for p in (tmp_path / "p" / "trials").iterdir()) == ["n02_t00.json", "n02_t01.json"]
    sch = s.schemes
    assert set(sch) == {"dii", "centralized", "query_all", "query_all_gv1", "dii_k2", "dii_lean", "dii_lean_b36000"}
    t = json.loads((tmp_path / "p" / "trials" / "n02_t00.json").read_text())
    # trial 0 is timed (the engine's own scoring, its lookup times reported); the other takes its scores from
    # the sweep (the schemes of a trial share their partial queries' scores) and reports no lookup times
    assert t["timed"] and t["sweep_scores"]["hits"] == 0 and t["schemes"]["dii"]["t_ld_ms"] > 0
    t1 = json.loads((tmp_path / "p" / "trials" / "n02_t01.json").read_text())
    assert "same_parts_as_trial" not in t1  # (else the next assertions test nothing)
    assert not t1["timed"] and t1["sweep_scores"]["hits"] > 0 and t1["schemes"]["dii"]["t_ld_ms"] is None
    assert sch["dii"][2].timed_trials == 1 and sch["dii"][2].t_ld_ms == t["schemes"]["dii"]["t_ld_ms"]
    full = t["schemes"]["query_all"]["bytes_per_query"]["verification_query"]
    # n = 2: query_all sends the full query to the one other robot; dii adds its partial queries
    assert full > 20_000 and t["schemes"]["dii"]["bytes_per_query"]["partial_query"] > 0
    # the lean full query (at most 700 features with depth, float16 depths; 1200 in the progressive query's
    # second round after a near miss) is under half the paper's (about a third, second rounds aside)
    lean = t["schemes"]["dii_lean"]["bytes_per_query"]["verification_query"]
    assert lean < 0.5 * t["schemes"]["dii"]["bytes_per_query"]["verification_query"]
    assert sch["dii_lean"][2].relative_recall_mean >= 0.75
    # a byte budget (dii_lean_b36000): the full queries take the room the budget leaves, more than 700
    # features where the partial messages leave it (here the second rounds keep it in debt part of the time)
    lean_b = t["schemes"]["dii_lean_b36000"]
    assert lean_b["bytes_per_query"]["verification_query"] > 1.03 * lean
    assert sch["dii_lean_b36000"][2].relative_recall_mean >= 0.75
    # the trials share revisits: the centralized reference verifies matches, dii finds most of them, the
    # centralized run is its own reference, and query_all (never verified) has no recall at all
    assert t["schemes"]["centralized"]["matches"] > 0
    assert t["schemes"]["centralized"]["relative_recall"] == 1.0
    assert sch["dii"][2].relative_recall_mean >= 0.75
    assert t["schemes"]["query_all"]["relative_recall"] is None
    # the accuracy on the closures both accepted: the reference matches itself on every one of its closures,
    # dii on at most as many as either accepted
    c2, d2 = sch["centralized"][2], sch["dii"][2]
    assert c2.matched.matched_closures == c2.errors.accepted_verifications
    assert c2.matched.closure_error_matched_ratio == 1.0
    assert 0 < d2.matched.matched_closures <= min(c2.errors.accepted_verifications, d2.errors.accepted_verifications)
    assert sch["query_all"][2].relative_recall_mean is None
    # the back end's share of keyframes in the world's component: counted per trial, pooled in the summary
    bks = [json.loads((tmp_path / "p" / "trials" / f).read_text())["schemes"]["dii"]["backend"]["verification"]
           for f in ("n02_t00.json", "n02_t01.json")]
    assert all(0 < b["aligned_keyframes"] <= b["keyframes"] for b in bks)
    assert all(len(b["accepted_wrong_keys"]) == b["accepted_wrong"] for b in bks)
    assert sch["dii"][2].backend["verification"].aligned_keyframe_fraction == pytest.approx(
        sum(b["aligned_keyframes"] for b in bks) / sum(b["keyframes"] for b in bks))
    # protocol.json is the summary's record as JSON, the n keys as strings
    p = json.loads((tmp_path / "p" / "protocol.json").read_text())
    assert p == json.loads(json.dumps(s.to_dict())) and p["schemes"]["dii"]["2"]["trials"] == 2
    assert p["schemes"]["dii"]["2"]["relative_recall_mean"] == sch["dii"][2].relative_recall_mean
    for f in ("protocol.json", "report.md", "fig1_bytes_per_query.png", "fig7_relative_recall.png",
              "fig8_subroutine_times.png", "fig9_estimated_time.png", "fig_memory_per_robot.png"):
        assert (tmp_path / "p" / f).is_file(), f
    assert "paper" in (tmp_path / "p" / "report.md").read_text()
    assert "all accepted / matched" in (tmp_path / "p" / "report.md").read_text()
    # report.html: the same tables as HTML, every figure inline, nothing fetched
    page = (tmp_path / "p" / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 5 and "<script" not in page and "src=\"http" not in page
    kb = f"{sch['dii'][2].bytes_per_query / 1e3:.1f}"
    assert page.count("<table>") >= 2 and f"<td>{kb}</td>" in page, kb
    # resumable: a rerun finds the finished trials and runs nothing
    logs.clear()
    s2 = run_protocol(str(tmp_path / "data"), "00", tmp_path / "p", cfg, parts=3, robots=[2], trials=2,
                      variants=("dii_k2", "dii_lean", "dii_lean_b36000"), log=logs.append)
    assert any("2 finished trials found, 0 to run" in m for m in logs)
    assert s2.schemes["dii"] == s.schemes["dii"]
    # a rerun of a deleted trial verifies nothing again (the run's verifications on disk) and gets the same
    f0 = tmp_path / "p" / "trials" / "n02_t00.json"
    f0.unlink()
    logs.clear()
    run_protocol(str(tmp_path / "data"), "00", tmp_path / "p", cfg, parts=3, robots=[2], trials=2,
                 variants=("dii_k2", "dii_lean", "dii_lean_b36000"), log=logs.append)
    assert any("verifications reused" in m for m in logs), logs
    t2 = json.loads(f0.read_text())
    assert t2["verification_cache"]["misses"] == 0 and t2["verification_cache"]["hits"] > 0
    for name, v in t["schemes"].items():
        assert t2["schemes"][name]["matches"] == v["matches"], name
        assert t2["schemes"][name]["bytes_per_query"] == v["bytes_per_query"], name
        assert t2["schemes"][name]["closure_errors"] == v["closure_errors"], name


def test_verification_store_holds_only_for_its_verification(tmp_path):
    cfg = Config()
    cfg.save(tmp_path / "a.toml")
    cfg.verification.min_inliers += 5
    cfg.save(tmp_path / "b.toml")
    logs = []
    store = VerificationStore(tmp_path / "v.pkl", tmp_path / "a.toml")
    assert store.load(logs.append) == {}  # no file yet: nothing, silently
    store.save_now_and_then({"k": ("result", 0.1)}, last=True)
    assert VerificationStore(tmp_path / "v.pkl", tmp_path / "a.toml").load(logs.append) == {"k": ("result", 0.1)}
    assert VerificationStore(tmp_path / "v.pkl", tmp_path / "b.toml").load(logs.append) == {}
    assert "another verification" in logs[-1]
    (tmp_path / "v.pkl").write_bytes(b"not a pickle")
    assert VerificationStore(tmp_path / "v.pkl", tmp_path / "a.toml").load(logs.append) == {}
    assert "unreadable" in logs[-1] and str(tmp_path / "v.pkl") in logs[-1]


def _scheme(closures: dict | None = None, errors: dict | None = None) -> SchemeTrial:
    """A scheme's result in a trial with only its accepted closures ({key: error (m)}) or its errors."""
    if errors is None:
        errors = {"m": list(closures.values()), "deg": [0.1] * len(closures), "keys": [list(k) for k in closures]}
    return SchemeTrial(queries=1, bytes_per_query={"verification_query": 1.0, "total": 1.0},
                       full_queries_per_query=1.0, matches=0, intra_matches=0, matches_correct=0,
                       memory_per_robot_bytes=[0], memory_mean_bytes=0.0, t_rgv_mean_ms=None, verifications=0,
                       replay_s=0.0, closure_errors=errors)


def _trial(n: int, trial: int, schemes: dict, copy_of: int | None = None) -> TrialRecord:
    return TrialRecord(n, trial, [0, 1], 0, schemes, same_parts_as_trial=copy_of)


def test_matched_errors_compare_the_closures_both_accepted():
    ref = {(0, 1, 1, 5): 0.010, (0, 2, 1, 6): 0.020, (0, 3, 1, 7): 0.030}
    # the other scheme: the same three closures 10 % better, one harder extra (0.5 m) and one the reference
    # missed (a different candidate for the same query keyframe)
    other = {k: 0.9 * e for k, e in ref.items()} | {(0, 9, 1, 8): 0.5, (0, 4, 1, 7): 0.04}
    results = [_trial(2, 0, {"centralized": _scheme(ref), "dii_lean": _scheme(other)}),
               _trial(2, 1, {"centralized": _scheme(errors={"m": [0.01], "deg": [0.1]}),  # (no keys)
                             "dii_lean": _scheme({(0, 1, 1, 5): 9.0})})]
    rows = summarise(results, [2]).schemes
    assert rows["dii_lean"][2].matched.matched_closures == 3
    assert abs(rows["dii_lean"][2].matched.closure_error_matched_ratio - 0.9) < 1e-9
    assert rows["centralized"][2].matched.closure_error_matched_ratio == 1.0
    # protocol.json: the two keys beside the row's others, last
    row = to_dict(rows["dii_lean"][2])
    assert list(row)[-2:] == ["matched_closures", "closure_error_matched_ratio"] and row["matched_closures"] == 3


def test_pooled_accuracy_takes_every_distinct_draw_and_bootstraps_over_trials():
    rng = np.random.default_rng(1)
    results = []
    for t in range(12):  # n = 2 and 5 draws: dii_lean 5 % worse on every shared closure, plus a harder one
        ref = {(0, k, 1, 100 + k): float(e) for k, e in enumerate(rng.uniform(0.002, 0.02, 20))}
        other = {k: 1.05 * e for k, e in ref.items()} | {(0, 99, 1, 99): 0.3}
        results.append(_trial(2 + 3 * (t % 2), t // 2, {"centralized": _scheme(ref), "dii_lean": _scheme(other)}))
    # a copied draw (the same parts drawn again) adds nothing, even when its numbers differ
    results.append(_trial(5, 9, {"centralized": _scheme({(0, 1, 1, 2): 0.01}),
                                 "dii_lean": _scheme({(0, 1, 1, 2): 9.0})}, copy_of=0))
    p = pooled_accuracy(results)["dii_lean"]
    assert p.trials == 12 and p.matched_closures == 240 and p.closures == 252 and p.ref_closures == 240
    assert abs(p.matched_ratio - 1.05) < 1e-9 and p.own_ratio > 1.05  # its harder extras count in "own"
    lo, hi = p.matched_ratio_90
    assert lo <= 1.05 <= hi and hi - lo < 1e-6  # every trial 5 % worse: every resample says so
    assert pooled_accuracy(results)["centralized"].matched_ratio == 1.0


def test_committed_trial_files_load_and_write_back_the_same_json():
    """Every trial file of the committed protocol results (older runs' formats too) reads into its record and
    writes back as the same JSON, key order included."""
    from pathlib import Path

    files = sorted((Path(__file__).parents[1] / "benchmarks" / "results").glob("protocol_*/trials/*.json"))
    assert len(files) >= 10
    kinds = set()
    for f in files:
        d = json.loads(f.read_text())
        rec = TrialRecord.from_dict(d, str(f))
        assert json.dumps(rec.to_dict()) == json.dumps(d), f
        kinds.add((rec.timed is None, rec.copied, all(v.closure_errors is None for v in rec.schemes.values())))
    assert len(kinds) >= 3  # (older formats among them: without timing flags, without closure errors, copies)
    with pytest.raises(FleetError, match="x.json: not a protocol trial"):
        TrialRecord.from_dict({"n": 2}, "x.json")


def test_variants_take_the_configuration_s_parameters_and_the_scheme_s_choices():
    from mrslam.eval.protocol.variants import parse_variant, scheme_run
    from mrslam.query import FULL, Payload

    cfg = Config()
    pr = cfg.place_recognition
    lean = parse_variant("dii_lean", cfg)
    assert lean.payload == Payload("lean", pr.full_query_features, pr.second_round_min_inliers,
                                   pr.second_round_features) and lean.budget is None  # (None: the configured one)
    assert parse_variant("dii_lean400_r0_b39000", cfg) == parse_variant("dii_lean400_r0_b39000", cfg)
    v = parse_variant("centralized_lean400_r0_b39000", cfg)
    assert (v.scheme, v.payload, v.budget) == ("centralized", Payload("lean", 400, 0, pr.second_round_features), 39000)
    assert parse_variant("dii_k4", cfg).payload == FULL and parse_variant("dii_k4", cfg).top_k == 4
    # query_all's bytes do not depend on what the receivers answer: replayed without verifying
    assert [scheme_run(s).verified for s in ("dii", "centralized", "query_all", "query_all_gv1")] == \
        [True, True, False, True]
    assert not parse_variant("query_all_lean", cfg).verified
    with pytest.raises(ValueError, match="unknown variant"):
        parse_variant("dii_fast", cfg)
