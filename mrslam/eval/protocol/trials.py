"""The protocol's trials: every (n, trial) replayed under every scheme and variant in worker processes, each
written to OUT/trials/nNN_tKK.json (a :class:`~mrslam.eval.protocol.records.TrialRecord`).

A worker keeps the run's state in module globals (read once, used by every trial it runs): the shared
verification cache, the sweep's scores against every part's keyframes and the parts' keyframe maps.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mrslam.eval.protocol.records import Recall, SchemeTrial, TrialRecord
from mrslam.eval.protocol.store import VerificationStore
from mrslam.eval.protocol.variants import Run, runs_of
from mrslam.io.atomic import write_json_atomic

_CACHE = None  # a trial worker's view of the run's verifications (mrslam.replay.VerificationCache)
_SWEEP = None  # a trial worker's scores against every part's keyframes (mrslam.replay.SweepScores)
_PARTS: dict = {}  # a trial worker's keyframe maps, by part directory: read once, replayed by every trial


def _part_map(d: Path) -> list:
    from mrslam.vo.keyframe import MapStore

    if d not in _PARTS:
        _PARTS[d] = list(MapStore(d / "map"))
    return _PARTS[d]


def _init_worker(shared) -> None:
    """A trial worker: its cache's entries are the run's shared ones (a manager's dict: every worker's
    verifications serve every other's)."""
    global _CACHE
    from mrslam.replay import VerificationCache

    _CACHE = VerificationCache(entries=shared)


def _worker_state(parts_dir: Path, n_parts: int) -> None:
    """A trial worker's verifications (unless the pool shared the run's) and its sweep of every part's
    keyframes: a trial's scores are the sweep's, gathered at its parts' frames."""
    global _CACHE, _SWEEP
    from mrslam.replay import SweepScores, VerificationCache

    if _CACHE is None:
        _CACHE = VerificationCache()
    if _SWEEP is None:
        _SWEEP = SweepScores([_part_map(parts_dir / f"part_{p:02d}") for p in range(n_parts)],
                             check=os.environ.get("MRSLAM_CHECK_SWEEP") == "1")  # (the tests: each score twice)


@dataclass
class _Draw:
    """A trial's robots: their keyframe maps (replay robot i = part ``chosen[i]``), start times, each
    keyframe's time and frame, and monocular robots' metres per unit (evaluation only)."""

    seq: object
    maps: dict[int, list]
    t0: dict[int, float]
    kf_time: dict[tuple[int, int], float]
    kf_frame: dict[tuple[int, int], int]
    units: dict[int, float]

    @classmethod
    def of(cls, seq, parts_dir: Path, chosen, bounds) -> _Draw:
        from mrslam.eval.closures import metric_units

        maps = {i: _part_map(parts_dir / f"part_{p:02d}") for i, p in enumerate(chosen)}
        t0 = {i: float(seq.times_all[bounds[p][0]]) for i, p in enumerate(chosen)}
        kf_time = {(r, k.index): float(k.t) for r, ks in maps.items() for k in ks}
        kf_frame = {(r, k.index): int(k.frame) for r, ks in maps.items() for k in ks}
        return cls(seq, maps, t0, kf_time, kf_frame, metric_units(maps, seq.gt))


def timing_of(fleet) -> dict:
    return {k: 1e3 * v / max(1, len(fleet.results)) for k, v in getattr(fleet, "timers", {}).items()}


def _replay_run(run: Run, d: _Draw, cfg, timed: bool, t_lp_ms: float) -> tuple[SchemeTrial, tuple]:
    """One run's replay of the trial: its result and (its matches, those right by ground truth)."""
    from mrslam.eval.closures import closure_angle_bins, closure_errors, closure_scale_errors, correct_matches
    from mrslam.eval.matches import matches_of
    from mrslam.eval.report import align_records, bytes_summary
    from mrslam.replay import replay

    seq, c = d.seq, d.seq.calib
    t = time.perf_counter()
    fleet, recs, timing = replay(d.maps, d.t0, run.scheme, cfg, c.K, c.fx * c.baseline,
                                 verify_candidates=run.verified, top_k=run.top_k, payload=run.payload, cache=_CACHE,
                                 sweep=None if timed else _SWEEP, budget=run.budget)
    matches = (matches_of(recs, d.kf_time), correct_matches(recs, d.kf_time, d.kf_frame, seq.gt, d.units))
    backend = {}
    if run.verified:  # the back end on the verified closures, with each closure weighting
        for mode in ("verification", "sigmas"):
            b = dataclasses.replace(cfg.backend, closure_information=mode)
            backend[mode] = align_records(d.maps, recs, b, seq.gt)
    mem = fleet.memory_per_robot()
    bs = bytes_summary(recs)
    tm = timing_of(fleet)
    res = SchemeTrial(
        queries=bs["queries"], bytes_per_query=bs["bytes_per_query"],
        full_queries_per_query=bs["full_queries_per_query"], matches=len(matches[0]),
        intra_matches=len(matches_of(recs, d.kf_time, intra=True)), matches_correct=len(matches[1]),
        memory_per_robot_bytes=mem, memory_mean_bytes=float(np.mean(mem)),
        t_rgv_mean_ms=1e3 * float(np.mean(timing["t_rgv"])) if timing["t_rgv"] else None,
        verifications=timing["verifications"], replay_s=time.perf_counter() - t, t_lp_ms=t_lp_ms,
        verifications_per_query=timing["verifications"] / max(1, len(recs)), backend=backend,
        by_viewpoint_angle=closure_angle_bins(d.maps, recs, seq.gt, d.units),
        closure_errors=closure_errors(d.maps, recs, seq.gt, d.units),
        t_ld_ms=tm["t_ld_ms"] if timed else None, t_rcs_ms=tm["t_rcs_ms"] if timed else None)
    if d.units:  # monocular robots: each accepted Sim(3) closure's scale against ground truth
        res.closure_scale_error = closure_scale_errors(d.maps, recs, seq.gt)
    return res, matches


def _set_recall(results: dict[str, SchemeTrial], matches: dict, runs: list[Run], window_s: float) -> None:
    """Each run's relative recall against the centralized run's matches (all; only the right ones)."""
    from mrslam.eval.matches import relative_recall

    if "centralized" not in matches:
        return
    ref_all, ref_ok = matches["centralized"]
    verified = {r.name for r in runs if r.verified}  # query_all's queries are not verified
    for name, (m_all, _m_ok) in matches.items():
        ok = name in verified
        results[name].recall = Recall(relative_recall(m_all, ref_all, window_s) if ok else None,
                                      relative_recall(m_all, ref_ok, window_s) if ok else None)


def _trial(args) -> TrialRecord:
    """A worker's (n, trial): every run replayed on the drawn parts, the result written to its file."""
    (root, sequence, cfg_toml, parts_dir, chosen, bounds, n, trial, schemes, variants, out_file) = args
    import cv2

    from mrslam.config import load_config
    from mrslam.io import KittiSequence

    _worker_state(Path(parts_dir), len(bounds))
    cv2.setNumThreads(1)
    cfg = load_config(cfg_toml, [])
    d = _Draw.of(KittiSequence.open(root, sequence), Path(parts_dir), chosen, bounds)
    # the querier's BoW (t_lp, measured by the VO's keyframe hook)
    t_lp = 1e3 * float(np.mean([float(k.extra.get("t_bow", 0.0)) for ks in d.maps.values() for k in ks]))
    h0, m0, sh0, sm0 = _CACHE.hits, _CACHE.misses, _SWEEP.hits, _SWEEP.misses
    # trial 0 of every n is timed (the engine's own scoring: Fig. 8/9's t_ld, t_rcs); others use the sweep's
    timed = trial == 0  # (the same numbers, not the same time) and record no such times
    runs = runs_of(schemes, variants, cfg)
    results, matches = {}, {}
    for run in runs:
        results[run.name], matches[run.name] = _replay_run(run, d, cfg, timed, t_lp)
    _set_recall(results, matches, runs, cfg.revisits.match_window_s)
    rec = TrialRecord(n, trial, list(chosen), len(d.kf_time), results, t_lp, timed,
                      {"hits": _CACHE.hits - h0, "misses": _CACHE.misses - m0},
                      {"hits": _SWEEP.hits - sh0, "misses": _SWEEP.misses - sm0})
    write_json_atomic(out_file, rec.to_dict())
    return rec


def _read(f: Path) -> TrialRecord:
    return TrialRecord.from_dict(json.loads(f.read_text()), str(f))


def run_trials(ctx, workers, root, sequence, cfg_toml, parts_dir, bounds, links, robots, trials, seed, schemes,
               variants, tdir: Path, log, t_start) -> list[TrialRecord]:
    """Every (n, trial): finished ones read back, draws of the same parts copied, the rest run in parallel."""
    from mrslam.splits import sample_trial

    tdir.mkdir(exist_ok=True)
    jobs, done, copies = [], [], []
    for n in robots:
        first: dict[tuple, int] = {}
        for k in range(trials):
            f = tdir / f"n{n:02d}_t{k:02d}.json"
            chosen = sample_trial(links, n, k, seed)
            if f.is_file():
                r = _read(f)
                done.append(r)
                if not r.copied:  # (a later draw of its parts is a copy of it)
                    first.setdefault(tuple(chosen), k)
                continue
            if tuple(chosen) in first:  # the same parts drawn again (always when n = P): the same result
                copies.append((first[tuple(chosen)], n, k, f))
                continue
            first[tuple(chosen)] = k
            jobs.append((str(root), sequence, str(cfg_toml), str(parts_dir), chosen, bounds, n, k, tuple(schemes),
                         tuple(variants), str(f)))
    if done:
        log(f"{len(done)} finished trials found, {len(jobs)} to run")
    if copies:
        log(f"{len(copies)} trials draw the same parts as an earlier one (n = {sorted({c[1] for c in copies})}); "
            "their results are copied")
    if jobs:
        done += _run_jobs(ctx, workers, jobs, tdir, cfg_toml, log, t_start)
    for k0, n, k, f in copies:
        # (a copy is its source's JSON, whatever run wrote it, with its own trial number)
        src = json.loads((tdir / f"n{n:02d}_t{k0:02d}.json").read_text())
        res = {**src, "trial": k, "same_parts_as_trial": k0}
        write_json_atomic(f, res)
        done.append(TrialRecord.from_dict(res, str(f)))
    return done


def _run_jobs(ctx, workers, jobs: list[tuple], tdir: Path, cfg_toml, log, t_start) -> list[TrialRecord]:
    """The trials to run, in a pool whose workers share the run's verifications (saved now and then)."""
    from mrslam.progress import ProgressBar

    out = []
    bar = ProgressBar("trials", len(jobs))
    jobs.sort(key=lambda j: -j[6])  # the big ones first: better packing on the workers
    store = VerificationStore(tdir.parent / "verifications.pkl", cfg_toml)
    with ctx.Manager() as manager:
        shared = manager.dict(store.load(log))
        with ctx.Pool(workers, _init_worker, (shared,)) as pool:
            for k, res in enumerate(pool.imap_unordered(_trial, jobs), 1):
                out.append(res)
                bar.update(k, len(jobs))
                store.save_now_and_then(shared, last=k == len(jobs))
                if not bar.p:
                    log(f"[{time.perf_counter() - t_start:6.0f} s] n = {res.n:2d} trial {res.trial}: "
                        + ", ".join(f"{s} {v.bytes_per_query['total'] / 1e3:.1f} kB" + (
                            f" r={v.relative_recall:.2f}" if v.relative_recall is not None else "")
                            for s, v in res.schemes.items()))
    bar.close()
    return out
