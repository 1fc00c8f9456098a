"""``mrslam bench protocol``: the paper's evaluation protocol, resumable, with its figures.

The sequence is cut into P parts; stereo VO runs once per part (cached under OUT/parts/). For every robot
count n and trial K, n parts are drawn so that two share a ground-truth revisit (deterministic in seed, n,
K), and the same keyframes are add-queried under every scheme with :func:`mrslam.replay.replay` (the
runtime's query logic and the wire's exact message sizes). A finished (n, K) is a JSON file under
OUT/trials/ and is skipped on a rerun.

``query_all`` sends the full query to all n-1 robots whatever they answer, so its bytes do not depend on
verification; it is replayed without verifying (its recall is not the subject of the paper's Fig. 7).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from mrslam.config import Config
from mrslam.errors import FleetError
from mrslam.io.atomic import write_bytes_atomic, write_json_atomic, write_text_atomic

SCHEMES = ("dii", "centralized", "query_all", "query_all_gv1")
#: the paper's schemes run with the paper's full query (Table II); beyond the paper, variants named
#: SCHEME_k<K> (top-K partial responses) or SCHEME_lean[<N>][_r<M>][_b<B>] (the lean full query of at most N
#: features with depth, N = 0: all of them; no N: the configured count; _r<M>: its second round after a
#: rejection with at least M inliers, 0: none; _b<B>: a byte budget of B bytes per add-query, 0: none; absent:
#: the configured ones), e.g. dii_k2, dii_lean, dii_lean400, dii_lean_b0, centralized_lean
VARIANT_EXAMPLES = ("dii_k2", "dii_k4", "dii_lean", "dii_lean0", "dii_lean400", "dii_lean800", "dii_lean_r0",
                    "dii_lean_b0", "dii_lean_b39000", "centralized_lean")


def variant_options(name: str, cfg: Config) -> dict:
    """The replay options of a variant name (:data:`VARIANT_EXAMPLES`); ValueError for an unknown one."""
    import re

    from mrslam.net.messages import FULL, Payload

    m = re.fullmatch(r"(dii|centralized|query_all_gv1|query_all)_(k(\d+)|lean(\d*)(?:_r(\d+))?(?:_b(\d+))?)",
                     name)
    if not m:
        raise ValueError(f"unknown variant {name!r} (SCHEME_k<K> or SCHEME_lean[<N>][_r<M>][_b<B>], e.g. "
                         f"{', '.join(VARIANT_EXAMPLES)})")
    if m.group(3):
        return {"scheme": m.group(1), "top_k": int(m.group(3)), "payload": FULL}
    pr = cfg.place_recognition
    n = int(m.group(4)) if m.group(4) else pr.full_query_features
    second = int(m.group(5)) if m.group(5) is not None else pr.second_round_min_inliers
    budget = int(m.group(6)) if m.group(6) is not None else pr.byte_budget
    return {"scheme": m.group(1), "payload": Payload("lean", n, second, pr.second_round_features), "budget": budget}
#: the paper's published figures (Cieslewski & Scaramuzza 2017), quoted beside ours in the report
PAPER = {
    "relative_recall": "> 0.9 typically, 0.8 in the worst trial (Fig. 7, KITTI 00, n up to 20)",
    "dii_memory": "7-10 MB per robot on KITTI 00, not growing with n",
    "bytes": "DII close to centralized and about one order of magnitude below query_all at n = 20 (Fig. 1)",
    "payloads": "Table II: full query = 2000 features x (32 B descriptor + 3D point + keypoint); partial "
                "queries = the BoW words and weights split over n robots; minimal partial responses = top-1",
}


def _vo_part(args) -> dict:
    root, sequence, p, start, stop, cfg_toml, voc_path, out, mono = args
    import cv2

    from mrslam.config import load_config
    from mrslam.io import KittiSequence
    from mrslam.vo.run import run_vo
    from place_recognition.vocabulary import VocabularyTree

    cv2.setNumThreads(1)
    seq = KittiSequence.open(root, sequence)
    return run_vo(seq, out, load_config(cfg_toml, []), range(start, stop), robot=p, voc=VocabularyTree.load(voc_path),
                  fresh=False, mono=mono)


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


def _trial(args) -> dict:
    import dataclasses

    (root, sequence, cfg_toml, parts_dir, chosen, bounds, n, trial, schemes, variants, out_file) = args
    import cv2

    from mrslam.config import load_config
    from mrslam.eval.matches import matches_of, relative_recall
    from mrslam.eval.report import (
        align_records,
        bytes_summary,
        closure_angle_bins,
        closure_errors,
        closure_scale_errors,
        correct_matches,
        metric_units,
    )
    from mrslam.io import KittiSequence
    from mrslam.replay import replay

    _worker_state(Path(parts_dir), len(bounds))
    cv2.setNumThreads(1)
    cfg = load_config(cfg_toml, [])
    seq = KittiSequence.open(root, sequence)
    c = seq.calib
    maps = {i: _part_map(Path(parts_dir) / f"part_{p:02d}") for i, p in enumerate(chosen)}
    t0 = {i: float(seq.times_all[bounds[p][0]]) for i, p in enumerate(chosen)}
    kf_time = {(r, k.index): float(k.t) for r, ks in maps.items() for k in ks}
    kf_frame = {(r, k.index): int(k.frame) for r, ks in maps.items() for k in ks}
    units = metric_units(maps, seq.gt)  # monocular robots' metres per unit (evaluation only)
    res: dict = {"n": n, "trial": trial, "parts": list(chosen), "keyframes": len(kf_time), "schemes": {},
                 # the querier's BoW (t_lp, measured by the VO's keyframe hook)
                 "t_lp_ms": 1e3 * float(np.mean([float(k.extra.get("t_bow", 0.0)) for ks in maps.values()
                                                 for k in ks]))}
    from mrslam.net.messages import FULL

    h0, m0, sh0, sm0 = _CACHE.hits, _CACHE.misses, _SWEEP.hits, _SWEEP.misses
    # trial 0 of every n is timed (the engine's own scoring: Fig. 8/9's t_ld, t_rcs); others use the sweep's
    res["timed"] = timed = trial == 0  # (the same numbers, not the same time) and record no such times
    runs = [(s, {"scheme": s, "payload": FULL}) for s in schemes] + [(v, variant_options(v, cfg)) for v in variants]
    matches = {}
    for name, o in runs:
        t = time.perf_counter()
        fleet, recs, timing = replay(maps, t0, o["scheme"], cfg, c.K, c.fx * c.baseline,
                                     verify_candidates=o["scheme"] != "query_all", top_k=o.get("top_k"),
                                     payload=o["payload"], cache=_CACHE, sweep=None if timed else _SWEEP,
                                     budget=o.get("budget", 0))
        matches[name] = (matches_of(recs, kf_time), correct_matches(recs, kf_time, kf_frame, seq.gt, units))
        backend = {}
        if o["scheme"] != "query_all":  # the back end on the verified closures, with each closure weighting
            for mode in ("verification", "sigmas"):
                b = dataclasses.replace(cfg.backend, closure_information=mode)
                backend[mode] = align_records(maps, recs, b, seq.gt)
        mem = fleet.memory_per_robot()
        res["schemes"][name] = {**bytes_summary(recs), "matches": len(matches[name][0]),
                                "intra_matches": len(matches_of(recs, kf_time, intra=True)),
                                "matches_correct": len(matches[name][1]), "memory_per_robot_bytes": mem,
                                "memory_mean_bytes": float(np.mean(mem)), "t_rgv_mean_ms":
                                1e3 * float(np.mean(timing["t_rgv"])) if timing["t_rgv"] else None,
                                "verifications": timing["verifications"], "replay_s": time.perf_counter() - t,
                                "t_lp_ms": res["t_lp_ms"],
                                "verifications_per_query": timing["verifications"] / max(1, len(recs)),
                                "backend": backend, "by_viewpoint_angle": closure_angle_bins(maps, recs, seq.gt, units),
                                "closure_errors": closure_errors(maps, recs, seq.gt, units),
                                **{k: v if timed else None for k, v in timing_of(fleet).items()}}
        if units:  # monocular robots: each accepted Sim(3) closure's scale against ground truth
            res["schemes"][name]["closure_scale_error"] = closure_scale_errors(maps, recs, seq.gt)
    if "centralized" in matches:
        ref_all, ref_ok = matches["centralized"]
        w = cfg.revisits.match_window_s
        verified = {name for name, o in runs if o["scheme"] != "query_all"}  # query_all's queries are not verified
        for name, (m_all, _m_ok) in matches.items():
            ok = name in verified
            res["schemes"][name]["relative_recall"] = relative_recall(m_all, ref_all, w) if ok else None
            res["schemes"][name]["relative_recall_correct"] = relative_recall(m_all, ref_ok, w) if ok else None
    res["verification_cache"] = {"hits": _CACHE.hits - h0, "misses": _CACHE.misses - m0}
    res["sweep_scores"] = {"hits": _SWEEP.hits - sh0, "misses": _SWEEP.misses - sm0}
    write_json_atomic(out_file, res)
    return res


def _vo_done(d: Path) -> bool:
    try:
        return bool(json.loads((d / "vo.json").read_text()).get("done"))
    except (OSError, ValueError):
        return False


def timing_of(fleet) -> dict:
    return {k: 1e3 * v / max(1, len(fleet.results)) for k, v in getattr(fleet, "timers", {}).items()}


def parse_counts(s: str) -> list[int]:
    """'2..20' -> 2..20, '2,5,10' -> those."""
    out: list[int] = []
    for part in s.split(","):
        if ".." in part:
            a, b = part.split("..")
            out += list(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


def run_protocol(root: str, sequence: str, out: str | Path, cfg: Config, parts: int = 20,
                 robots: list[int] | None = None, trials: int = 10, seed: int = 0,
                 schemes: tuple[str, ...] = SCHEMES, variants: tuple[str, ...] = (), workers: int = 2,
                 vocabulary: str = "", mono: bool = False, log=print) -> dict:
    import multiprocessing as mp

    from mrslam.io import KittiSequence
    from mrslam.splits import find_revisits, part_links, split_sequence
    from mrslam.vocab import default_vocabulary

    seq = KittiSequence.open(root, sequence)
    if seq.gt is None:
        raise FleetError(f"{root}: sequence {sequence} has no ground truth (poses/{sequence}.txt); the protocol "
                         "draws parts that share a ground-truth revisit")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    robots = robots or list(range(2, parts + 1))
    if max(robots) > parts:
        raise FleetError(f"--robots up to {max(robots)} exceeds --parts {parts}")
    cfg_toml = out / "config.toml"
    cfg.save(cfg_toml)
    voc = Path(vocabulary) if vocabulary else default_vocabulary(seq, cfg, out, log)
    ids = seq.frame_ids
    ps = split_sequence(len(ids), parts, cfg.run.overlap_frames)
    bounds = [(int(ids[p.start]), int(ids[p.stop - 1]) + 1) for p in ps]
    rv = cfg.revisits
    links = part_links(find_revisits(seq.gt.poses[ids], rv.max_dist_m, rv.max_angle_deg, rv.min_gap_frames), ps)
    t_start = time.perf_counter()
    ctx = mp.get_context("spawn")
    parts_dir = out / "parts"
    _check_parts_mode(parts_dir, mono)
    _vo_parts(ctx, workers, root, sequence, bounds, cfg_toml, voc, parts_dir, log, t_start, mono)
    done = _trials(ctx, workers, root, sequence, cfg_toml, parts_dir, bounds, links, robots, trials, seed, schemes,
                   variants, out / "trials", log, t_start)
    summary = summarise(done, robots)
    summary.update(sequence=sequence, root=str(root), parts=parts, trials=trials, seed=seed, mono=mono,
                   wall_s=time.perf_counter() - t_start, paper=PAPER,
                   # worker time of every trial's replays (copied trials not counted), resumed runs included
                   replay_worker_s=float(sum(v["replay_s"] for r in done if "same_parts_as_trial" not in r
                                             for v in r["schemes"].values())))
    write_json_atomic(out / "protocol.json", summary)
    figures(out, summary)
    report_md(out, summary)
    return summary


def _check_parts_mode(parts_dir: Path, mono: bool) -> None:
    """Cached parts of the other VO (stereo vs monocular) are an error, not a silent mix."""
    for d in sorted(parts_dir.glob("part_*")):
        try:
            info = json.loads((d / "vo.json").read_text())
        except (OSError, ValueError):
            continue
        if bool(info.get("mono", False)) != mono:
            raise FleetError(f"{d / 'vo.json'}: this part was run with {'monocular' if info.get('mono') else 'stereo'}"
                             f" VO; the protocol now asks for {'monocular' if mono else 'stereo'} (use another --out)")


def _vo_parts(ctx, workers, root, sequence, bounds, cfg_toml, voc, parts_dir: Path, log, t_start, mono) -> None:
    """VO once per part (cached: a part whose vo.json says done is kept; an unfinished one restarts)."""
    import shutil

    from mrslam.progress import ProgressBar

    todo = [p for p in range(len(bounds)) if not _vo_done(parts_dir / f"part_{p:02d}")]
    if not todo:
        return
    for p in todo:
        shutil.rmtree(parts_dir / f"part_{p:02d}", ignore_errors=True)
    bar = ProgressBar("VO per part", len(todo))
    jobs = [(str(root), sequence, p, *bounds[p], str(cfg_toml), str(voc), str(parts_dir / f"part_{p:02d}"), mono)
            for p in todo]
    with ctx.Pool(workers) as pool:
        for k, _info in enumerate(pool.imap_unordered(_vo_part, jobs), 1):
            bar.update(k, len(todo))
    bar.close()
    log(f"[{time.perf_counter() - t_start:6.0f} s] VO of {len(todo)} parts done")


class VerificationStore:
    """The run's verifications on disk (OUT/verifications.pkl), so that a resumed or extended run (more n,
    trials or variants) does not verify again what it verified before. Its entries hold only for the
    verification that made them: the file names the verification's parameters and the source of the modules
    that verify, and a file made by another one is ignored (and replaced)."""

    def __init__(self, path: Path, cfg_toml):
        import hashlib
        import inspect

        import mrslam.keyframes as kf
        import place_recognition.verification as ver
        from mrslam.config import load_config

        h = hashlib.blake2b(repr(kf.verification_params(load_config(cfg_toml, []))).encode(), digest_size=16)
        for mod in (ver, kf):
            h.update(inspect.getsource(mod).encode())
        self.path, self.identity, self.saved_at, self.saved_n = Path(path), h.hexdigest(), time.monotonic(), 0

    def load(self, log) -> dict:
        import pickle

        try:
            data = pickle.loads(self.path.read_bytes())
        except FileNotFoundError:
            return {}
        except (OSError, pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError) as e:
            log(f"{self.path}: unreadable ({type(e).__name__}), verifying afresh")
            return {}
        if not isinstance(data, dict) or data.get("identity") != self.identity:
            log(f"{self.path}: made by another verification (its parameters or code), verifying afresh")
            return {}
        self.saved_n = len(data["entries"])
        log(f"{self.path}: {self.saved_n} verifications reused")
        return data["entries"]

    def save_now_and_then(self, shared, last: bool, every_s: float = 300.0) -> None:
        """Written (atomically) at most every ``every_s`` seconds and at the end, when it has grown."""
        import pickle

        if not last and time.monotonic() - self.saved_at < every_s:
            return
        entries = dict(shared)
        if len(entries) > self.saved_n:
            write_bytes_atomic(self.path, pickle.dumps({"identity": self.identity, "entries": entries},
                                                       protocol=pickle.HIGHEST_PROTOCOL))
            self.saved_n = len(entries)
        self.saved_at = time.monotonic()


def _trials(ctx, workers, root, sequence, cfg_toml, parts_dir, bounds, links, robots, trials, seed, schemes,
            variants, tdir: Path, log, t_start) -> list[dict]:
    """Every (n, trial): finished ones read back, draws of the same parts copied, the rest run in parallel."""
    from mrslam.progress import ProgressBar
    from mrslam.splits import sample_trial

    tdir.mkdir(exist_ok=True)
    jobs, done, copies = [], [], []
    for n in robots:
        first: dict[tuple, int] = {}
        for k in range(trials):
            f = tdir / f"n{n:02d}_t{k:02d}.json"
            chosen = sample_trial(links, n, k, seed)
            if f.is_file():
                r = json.loads(f.read_text())
                done.append(r)
                if "same_parts_as_trial" not in r:  # (a later draw of its parts is a copy of it)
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
        bar = ProgressBar("trials", len(jobs))
        jobs.sort(key=lambda j: -j[6])  # the big ones first: better packing on the workers
        store = VerificationStore(tdir.parent / "verifications.pkl", cfg_toml)
        with ctx.Manager() as manager:
            shared = manager.dict(store.load(log))
            with ctx.Pool(workers, _init_worker, (shared,)) as pool:
                for k, res in enumerate(pool.imap_unordered(_trial, jobs), 1):
                    done.append(res)
                    bar.update(k, len(jobs))
                    store.save_now_and_then(shared, last=k == len(jobs))
                    if not bar.p:
                        log(f"[{time.perf_counter() - t_start:6.0f} s] n = {res['n']:2d} trial {res['trial']}: "
                            + ", ".join(f"{s} {v['bytes_per_query']['total'] / 1e3:.1f} kB" + (
                                f" r={v['relative_recall']:.2f}" if v.get("relative_recall") is not None else "")
                                for s, v in res["schemes"].items()))
        bar.close()
    for k0, n, k, f in copies:
        src = json.loads((tdir / f"n{n:02d}_t{k0:02d}.json").read_text())
        res = {**src, "trial": k, "same_parts_as_trial": k0}
        write_json_atomic(f, res)
        done.append(res)
    return done


def _backend_summary(vs: list[dict]) -> dict:
    """Per closure weighting: the back end's decisions summed over the trials, the aligned ATE averaged."""
    out = {}
    for mode in ("verification", "sigmas"):
        bs = [v["backend"][mode] for v in vs if v.get("backend", {}).get(mode)]
        if not bs:
            continue
        ates = [b["ate_aligned_m"] for b in bs if b.get("ate_aligned_m") is not None]
        sims = [b["ate_aligned_sim3_m"] for b in bs if b.get("ate_aligned_sim3_m") is not None]
        out[mode] = {k: int(sum(b.get(k, 0) for b in bs)) for k in ("closures", "accepted", "accepted_wrong",
                                                                     "rejected_right")}
        out[mode].update(aligned_fraction=float(np.mean([b["aligned_robots"] / b["robots"] for b in bs])),
                         ate_aligned_m_mean=float(np.mean(ates)) if ates else None,
                         ate_aligned_m_max=float(np.max(ates)) if ates else None,
                         ate_aligned_sim3_m_mean=float(np.mean(sims)) if sims else None,
                         ate_aligned_sim3_m_max=float(np.max(sims)) if sims else None)
    return out


def _error_summary(vs: list[dict]) -> dict:
    """Accepted verifications of all trials pooled: their median error against ground truth (m, deg)."""
    m = [e for v in vs for e in v.get("closure_errors", {}).get("m", [])]
    d = [e for v in vs for e in v.get("closure_errors", {}).get("deg", [])]
    if not m:
        return {}
    return {"accepted_verifications": len(m), "closure_error_median_m": float(np.median(m)),
            "closure_error_median_deg": float(np.median(d))}


def _median_of(xs) -> float | None:
    v = [x for x in xs if x is not None]
    return float(np.median(v)) if v else None


def _matched_pairs(c: dict, ref: dict) -> list[tuple[float, float]]:
    """(error, the reference's error) of each closure in ``c`` that ``ref`` accepted too (``closure_errors``
    of one trial: the same keyframe pair)."""
    at = {tuple(k): e for k, e in zip(ref["keys"], ref["m"], strict=True)}
    return [(e, at[tuple(k)]) for k, e in zip(c.get("keys", []), c.get("m", []), strict=True) if tuple(k) in at]


def _matched_errors(results: list[dict], schemes: dict, ref: str = "centralized") -> None:
    """Each scheme's accuracy on the closures it and ``ref`` both accepted (the same keyframe pair in the same
    trial), per n: their number and the ratio of the two medians (this scheme's over ``ref``'s). Unlike the
    medians over each scheme's own closures, a scheme that accepts more (harder) closures is not penalised
    for them. Trials without closure keys (older runs) add nothing."""
    pooled: dict = {}
    for r in results:
        ce = r["schemes"].get(ref, {}).get("closure_errors", {})
        if "keys" not in ce:
            continue
        for s, v in r["schemes"].items():
            pairs = _matched_pairs(v.get("closure_errors", {}), ce)
            pooled.setdefault(s, {}).setdefault(str(r["n"]), []).extend(pairs)
    for s, per_n in pooled.items():
        for n, pairs in per_n.items():
            if pairs and n in schemes.get(s, {}):
                e = np.asarray(pairs, np.float64)
                ref_med = float(np.median(e[:, 1]))
                schemes[s][n]["matched_closures"] = len(e)
                schemes[s][n]["closure_error_matched_ratio"] = float(np.median(e[:, 0])) / ref_med \
                    if ref_med > 0 else None


def pooled_accuracy(results: list[dict], ref: str = "centralized", resamples: int = 1000, seed: int = 0) -> dict:
    """Each scheme's median closure error over ``ref``'s with every n's distinct draws pooled (a copied draw
    adds nothing), over its own closures and over the closures both accepted, and the matched ratio's 90 %
    interval from a bootstrap over the trials (closures of one trial share their parts: resampled together).
    The per-n medians rest on a few hundred closures at small n; pooled they rest on every trial's."""
    trials: dict = {}
    for r in results:
        ce = r["schemes"].get(ref, {}).get("closure_errors", {})
        if "same_parts_as_trial" in r or "keys" not in ce:
            continue
        for s, v in r["schemes"].items():
            c = v.get("closure_errors", {})
            if "keys" not in c:
                continue
            m = _matched_pairs(c, ce)
            trials.setdefault(s, []).append((np.asarray(c["m"], np.float64), np.asarray(ce["m"], np.float64),
                                             np.asarray(m, np.float64).reshape(-1, 2)))
    rng = np.random.default_rng(seed)
    out = {}
    for s, ts in trials.items():
        own, refs, m = (np.concatenate([t[i] for t in ts]) for i in range(3))
        if not len(m) or not len(refs) or np.median(refs) <= 0:
            continue
        boot = []
        for _ in range(resamples):
            pick = rng.integers(0, len(ts), len(ts))
            mm = np.concatenate([ts[i][2] for i in pick])
            if len(mm):
                boot.append(np.median(mm[:, 0]) / np.median(mm[:, 1]))
        out[s] = {"trials": len(ts), "closures": len(own), "ref_closures": len(refs),
                  "own_ratio": float(np.median(own) / np.median(refs)) if len(own) else None,
                  "matched_closures": len(m), "matched_ratio": float(np.median(m[:, 0]) / np.median(m[:, 1])),
                  "matched_ratio_90": [float(np.percentile(boot, 5)), float(np.percentile(boot, 95))]}
    return out


def _mean_or_none(xs) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


def summarise(results: list[dict], robots: list[int]) -> dict:
    by: dict = {}
    for r in results:
        for s, v in r["schemes"].items():
            by.setdefault(s, {}).setdefault(r["n"], []).append(v)
    out: dict = {"robots": sorted({r["n"] for r in results}), "schemes": {}}
    for s, per_n in by.items():
        rows = {}
        for n, vs in sorted(per_n.items()):
            rec = [v["relative_recall"] for v in vs if v.get("relative_recall") is not None
                   and np.isfinite(v["relative_recall"])]
            rok = [v["relative_recall_correct"] for v in vs if v.get("relative_recall_correct") is not None
                   and np.isfinite(v["relative_recall_correct"])]
            rows[str(n)] = {
                "trials": len(vs),
                "bytes_per_query": float(np.mean([v["bytes_per_query"]["total"] for v in vs])),
                "bytes_by_type": {t: float(np.mean([v["bytes_per_query"][t] for v in vs]))
                                  for t in vs[0]["bytes_per_query"] if t != "total"},
                "relative_recall_mean": float(np.mean(rec)) if rec else None,
                "relative_recall_min": float(np.min(rec)) if rec else None,
                "relative_recall_max": float(np.max(rec)) if rec else None,
                "relative_recall_correct_mean": float(np.mean(rok)) if rok else None,
                "relative_recall_correct_min": float(np.min(rok)) if rok else None,
                "memory_per_robot_mb": float(np.mean([v["memory_mean_bytes"] for v in vs])) / 1e6,
                "t_rgv_ms": float(np.mean([v["t_rgv_mean_ms"] for v in vs if v["t_rgv_mean_ms"]]))
                if any(v["t_rgv_mean_ms"] for v in vs) else None,
                **{k: float(np.mean([v.get(k, 0.0) for v in vs])) for k in ("t_lp_ms", "verifications_per_query")},
                # (the timed trials': the others' scores came from the sweep, see _trial)
                **{k: _mean_or_none(v.get(k, 0.0) for v in vs) for k in ("t_ld_ms", "t_rcs_ms")},
                "timed_trials": sum(1 for v in vs if v.get("t_rcs_ms") is not None),
                "backend": _backend_summary(vs),
                **_error_summary(vs),
            }
            bins = [v["by_viewpoint_angle"] for v in vs if v.get("by_viewpoint_angle")]
            if bins:  # verifications by viewpoint angle, summed over the trials
                rows[str(n)]["by_viewpoint_angle"] = {
                    b: {k: int(sum(x[b][k] for x in bins)) for k in ("verifications", "accepted", "right")}
                    | {"median_err_m": _median_of(x[b]["median_err_m"] for x in bins),
                       "median_err_deg": _median_of(x[b]["median_err_deg"] for x in bins)}
                    for b in bins[0]}
            sc = [v["closure_scale_error"] for v in vs if v.get("closure_scale_error", {}).get("closures")]
            if sc:  # monocular robots: |scale error| of every trial's closures pooled
                e = np.concatenate([x["abs_errors"] for x in sc])
                rows[str(n)]["closure_scale_error"] = {
                    "closures": len(e), "median_abs": float(np.median(e)), "p90_abs": float(np.percentile(e, 90)),
                    "within_5pct": float(np.mean(e < 0.05)), "max_abs": float(e.max())}
        out["schemes"][s] = rows
    _matched_errors(results, out["schemes"])
    out["accuracy_pooled"] = pooled_accuracy(results)
    if "dii" in out["schemes"] and "query_all" in out["schemes"]:
        out["query_all_over_dii"] = {n: out["schemes"]["query_all"][n]["bytes_per_query"] /
                                     out["schemes"]["dii"][n]["bytes_per_query"] for n in out["schemes"]["dii"]}
    return out


BANDWIDTH_MB_S = 1.0  # Fig. 9's link


def estimated_time_ms(name: str, row: dict, n: int, bandwidth_mb_s: float = BANDWIDTH_MB_S) -> float | None:
    """One add-query's time from its measured subroutines, along its critical path: the querier's BoW
    (t_lp), the partial lookups on the n shards in parallel (t_ld summed over shards / n), candidate selection
    and verification at the receiver (t_rcs + verifications x t_rgv), and the add-query's bytes over one link
    at ``bandwidth_mb_s`` (our model: sequential steps summed). None for what was not verified (query_all is
    replayed without verifying) or without a timed trial."""
    if row.get("t_rgv_ms") is None or row.get("t_rcs_ms") is None or name == "query_all":
        return None  # (t_rcs None: no timed trial at this n)
    t_ld = (row.get("t_ld_ms") or 0.0) / max(1, n) if name.startswith("dii") else 0.0
    per_ver = row.get("t_rgv_ms") or 0.0
    ver = row.get("verifications_per_query", 1.0)
    return (row.get("t_lp_ms") or 0.0) + t_ld + (row.get("t_rcs_ms") or 0.0) + ver * per_ver \
        + row["bytes_per_query"] / (bandwidth_mb_s * 1e3)


def _finish(fig, ax, ylabel: str, title: str, path: Path) -> None:
    """A figure's common end: axes labelled against n, legend, written as PNG, closed."""
    import matplotlib.pyplot as plt

    ax.set_xlabel("robots n")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=7)
    _png(fig, path)
    plt.close(fig)


def _png(fig, path: Path) -> None:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    write_bytes_atomic(path, buf.getvalue())


def figures(out: Path, s: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sch = s["schemes"]
    fig, ax = plt.subplots(figsize=(6, 4))
    for name in [x for x in SCHEMES if x in sch] + [x for x in sch if x not in SCHEMES]:
        ns = [int(n) for n in sch[name]]
        ax.plot(ns, [sch[name][str(n)]["bytes_per_query"] for n in ns], "o-" if name in SCHEMES else "x--",
                label=name)
    ax.set_yscale("log")
    _finish(fig, ax, "bytes per add-query", f"Fig. 1: data per query, KITTI {s['sequence']} (synthetic)",
            out / "fig1_bytes_per_query.png")
    fig, ax = plt.subplots(figsize=(6, 4))
    for name in sch:
        if name == "centralized" or name == "query_all":
            continue
        ns = [int(n) for n in sch[name] if sch[name][n]["relative_recall_mean"] is not None]
        if not ns:
            continue
        m = [sch[name][str(n)]["relative_recall_mean"] for n in ns]
        lo = [sch[name][str(n)]["relative_recall_min"] for n in ns]
        hi = [sch[name][str(n)]["relative_recall_max"] for n in ns]
        # (clipped: a mean over equal values may round a hair past them)
        ax.errorbar(ns, m, yerr=np.clip([np.subtract(m, lo), np.subtract(hi, m)], 0, None), capsize=3, marker="o",
                    label=name)
    ax.set_ylim(0, 1.05)
    _finish(fig, ax, "relative recall vs centralized", "Fig. 7: relative recall (mean, min, max over trials)",
            out / "fig7_relative_recall.png")
    fig, ax = plt.subplots(figsize=(6, 4))
    if "dii" in sch:
        ns = [int(n) for n in sch["dii"]]
        for k, lab in (("t_ld_ms", "t_ld: DII lookup, summed over shards"), ("t_rcs_ms", "t_rcs: candidate selection"),
                       ("t_rgv_ms", "t_rgv: geometric verification")):
            tn = [n for n in ns if sch["dii"][str(n)].get(k) is not None]  # (t_ld, t_rcs: timed trials only)
            ax.plot(tn, [sch["dii"][str(n)][k] for n in tn], "o-", label=lab)
    _finish(fig, ax, "ms per add-query (dii)", "Fig. 8: subroutine times", out / "fig8_subroutine_times.png")
    fig, ax = plt.subplots(figsize=(6, 4))
    for name in sch:
        ns = [int(n) for n in sch[name] if estimated_time_ms(name, sch[name][n], int(n)) is not None]
        if ns:
            ax.plot(ns, [estimated_time_ms(name, sch[name][str(n)], n) for n in ns],
                    "o-" if name in SCHEMES else "x--", label=name)
    _finish(fig, ax, "ms per add-query",
            f"Fig. 9: estimated execution time per add-query (link {BANDWIDTH_MB_S:g} MB/s)",
            out / "fig9_estimated_time.png")
    fig, ax = plt.subplots(figsize=(6, 4))
    for name in ("dii", "query_all"):
        if name in sch:
            ns = [int(n) for n in sch[name]]
            ax.plot(ns, [sch[name][str(n)]["memory_per_robot_mb"] for n in ns], "o-", label=name)
    _finish(fig, ax, "index memory per robot (MB)", "DII memory per robot", out / "fig_memory_per_robot.png")


def tradeoff(s: dict) -> list[dict]:
    """One row per scheme or variant: bytes per add-query at each n, relative recall mean and min over every
    trial of every n, accepted verifications' median error (all trials pooled), mean verification time, and
    the back end's wrong acceptances (verification weighting)."""
    rows = []
    for name, per_n in s["schemes"].items():
        rec = [(v["relative_recall_mean"], v["relative_recall_min"]) for v in per_n.values()
               if v.get("relative_recall_mean") is not None]
        tr = [v["trials"] for v in per_n.values() if v.get("relative_recall_mean") is not None]
        errs = [(v["closure_error_median_m"], v["closure_error_median_deg"], v["accepted_verifications"])
                for v in per_n.values() if v.get("accepted_verifications")]
        w = sum(e[2] for e in errs)
        t = [v["t_rgv_ms"] for v in per_n.values() if v.get("t_rgv_ms")]
        wrong = [v["backend"]["verification"]["accepted_wrong"] for v in per_n.values()
                 if v.get("backend", {}).get("verification")]
        rows.append({"scheme": name, "bytes_per_query": {n: v["bytes_per_query"] for n, v in per_n.items()},
                     "relative_recall_mean": float(np.average([r[0] for r in rec], weights=tr)) if rec else None,
                     "relative_recall_min": float(min(r[1] for r in rec)) if rec else None,
                     # (the median of the per-n medians, weighted by the closures behind each)
                     "closure_error_m": float(np.average([e[0] for e in errs], weights=[e[2] for e in errs]))
                     if w else None,
                     "closure_error_deg": float(np.average([e[1] for e in errs], weights=[e[2] for e in errs]))
                     if w else None,
                     "t_rgv_ms": float(np.mean(t)) if t else None,
                     "backend_wrong": int(sum(wrong)) if wrong else None})
    return rows


def tradeoff_md(s: dict) -> list[str]:
    ns = [str(n) for n in s["robots"]]
    show = [n for n in ("2", "5", "10", "20", "50", "100") if n in ns] or ns
    lines = ["", "## Every scheme and variant: bytes, recall, closure accuracy, verification time", "",
             "Bytes per add-query (all message types at the wire); relative recall against the full-payload "
             "centralized run, mean over every trial (min of any trial); closure error = median error against "
             "ground truth of the accepted verifications (per n, weighted by their number); wrong = accepted by "
             "the back end but over 1 m or 5 deg.", "",
             "| scheme | " + " | ".join(f"n={n} kB" for n in show) + " | recall mean (min) | closure error | "
             "t_rgv ms | wrong |", "|---|" + "---|" * len(show) + "---|---|---|---|"]
    for r in tradeoff(s):
        b = " | ".join(f"{r['bytes_per_query'][n] / 1e3:.1f}" if n in r["bytes_per_query"] else "-" for n in show)
        rec = (f"{r['relative_recall_mean']:.3f} ({r['relative_recall_min']:.3f})"
               if r["relative_recall_mean"] is not None else "-")
        err = (f"{100 * r['closure_error_m']:.1f} cm {r['closure_error_deg']:.2f} deg"
               if r["closure_error_m"] is not None else "-")
        t = f"{r['t_rgv_ms']:.1f}" if r["t_rgv_ms"] else "-"
        lines.append(f"| {r['scheme']} | {b} | {rec} | {err} | {t} | "
                     f"{r['backend_wrong'] if r['backend_wrong'] is not None else '-'} |")
    return lines


def per_n_md(s: dict) -> list[str]:
    """Per n, each verified scheme's relative recall mean / min / max over the trials and its accepted
    verifications' median error (Fig. 7 and the accuracy, as numbers)."""
    sch = s["schemes"]
    names = [x for x in sch if any(v.get("relative_recall_mean") is not None for v in sch[x].values())]
    lines = ["", "## Per n: relative recall mean / min / max, and the accepted verifications' median error", "",
             "| n | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for n in [str(x) for x in s["robots"]]:
        cells = []
        for x in names:
            v = sch[x].get(n, {})
            if v.get("relative_recall_mean") is None:
                cells.append("-")
                continue
            err = (f", {1e3 * v['closure_error_median_m']:.1f} mm" if v.get("accepted_verifications") else "")
            cells.append(f"{v['relative_recall_mean']:.3f} / {v['relative_recall_min']:.3f} / "
                         f"{v['relative_recall_max']:.3f}{err}")
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return lines


def accuracy_md(s: dict, ref: str = "centralized") -> list[str]:
    """Per n, each verified scheme's median closure error over ``ref``'s: over the closures each accepted, and
    over the closures both accepted (``matched``, :func:`_matched_errors`)."""
    sch = s["schemes"]
    if ref not in sch:
        return []
    names = [x for x in sch if x != ref and any(v.get("matched_closures") for v in sch[x].values())]
    if not names:
        return []
    lines = ["", f"## Per n: median closure error over {ref}'s, all accepted / matched", "",
             f"All: each scheme's accepted verifications against {ref}'s (a scheme that accepts more, harder "
             f"closures pays for them); matched: the closures both accepted, the same keyframe pair in the same "
             f"trial (how many in brackets).", "",
             "| n | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for n in [str(x) for x in s["robots"]]:
        cells = []
        r = sch[ref].get(n, {})
        for x in names:
            v = sch[x].get(n, {})
            if not (v.get("matched_closures") and v.get("accepted_verifications") and r.get("accepted_verifications")):
                cells.append("-")
                continue
            own = v["closure_error_median_m"] / r["closure_error_median_m"]
            m = v.get("closure_error_matched_ratio")
            cells.append(f"{own:.3f} / {m:.3f} ({v['matched_closures']})" if m is not None else f"{own:.3f} / -")
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    pool = s.get("accuracy_pooled", {})
    cells = [f"{pool[x]['own_ratio']:.3f} / {pool[x]['matched_ratio']:.3f} ({pool[x]['matched_closures']}; "
             f"{pool[x]['matched_ratio_90'][0]:.3f}-{pool[x]['matched_ratio_90'][1]:.3f})"
             if x in pool and pool[x]["own_ratio"] is not None else "-" for x in names]
    lines.append("| every n pooled | " + " | ".join(cells) + " |")
    lines += ["", "Every n pooled: the distinct draws' closures together (copied draws left out); in brackets the "
              "matched closures and the matched ratio's 90 % interval, a bootstrap over the trials."]
    return lines


def report_md(out: Path, s: dict) -> None:
    sch = s["schemes"]
    vo = "monocular" if s.get("mono") else "stereo"
    lines = [f"# Protocol on synthetic KITTI {s['sequence']}, {vo} robots: {s['parts']} parts, {s['trials']} trials, "
             f"n in {s['robots']}", "",
             f"Wall time {s['wall_s'] / 60:.1f} min (this invocation; finished trials are read back); the "
             f"trials' replays took {s.get('replay_worker_s', 0) / 60:.1f} min of worker time. Bytes are the "
             "wire's exact message sizes; relative recall is "
             "against centralized (all its verified matches; in brackets only the ones right by ground truth).", "",
             "| n | " + " | ".join(f"{x} kB/query" for x in sch) + " | dii recall mean (min) | dii memory MB/robot |",
             "|---|" + "---|" * len(sch) + "---|---|"]
    for n in [str(x) for x in s["robots"]]:
        d = sch.get("dii", {}).get(n, {})
        rec = (f"{d['relative_recall_mean']:.3f} ({d['relative_recall_min']:.3f}) "
               f"[{d['relative_recall_correct_mean']:.3f}]"
               if d.get("relative_recall_mean") is not None else "-")
        lines.append(f"| {n} | " + " | ".join(f"{sch[x][n]['bytes_per_query'] / 1e3:.1f}" if n in sch[x] else "-"
                                             for x in sch) + f" | {rec} | {d.get('memory_per_robot_mb', 0):.1f} |")
    lines += ["", "## The back end on dii's verified closures: the verification's information vs configured sigmas",
              "", "PCM + GNC on each trial's maps and closures; wrong = accepted but over 1 m or 5 deg from ground "
              "truth; lost = right but rejected; ATE of the aligned robots' keyframes (mean, max over trials).", "",
              "| n | weighting | closures | accepted | wrong | lost | robots aligned | ATE mean (max) | "
              "ATE after Sim(3) mean (max) |",
              "|---|---|---|---|---|---|---|---|---|"]
    for n in [str(x) for x in s["robots"]]:
        for mode, b in sch.get("dii", {}).get(n, {}).get("backend", {}).items():
            ate = (f"{b['ate_aligned_m_mean']:.2f} m ({b['ate_aligned_m_max']:.2f})"
                   if b.get("ate_aligned_m_mean") is not None else "-")
            sim = (f"{b['ate_aligned_sim3_m_mean']:.2f} m ({b['ate_aligned_sim3_m_max']:.2f})"
                   if b.get("ate_aligned_sim3_m_mean") is not None else "-")
            lines.append(f"| {n} | {mode} | {b['closures']} | {b['accepted']} | {b['accepted_wrong']} | "
                         f"{b['rejected_right']} | {100 * b['aligned_fraction']:.0f} % | {ate} | {sim} |")
    angles = [(n, sch["dii"][n]["by_viewpoint_angle"]) for n in [str(y) for y in s["robots"]]
              if "by_viewpoint_angle" in sch.get("dii", {}).get(n, {})]
    if angles:
        lines += ["", "## dii's verifications by viewpoint angle (ground truth, between the keyframes' optical axes)",
                  "",
                  "Summed over the trials; right = within 1 m and 5 deg of ground truth; error = median over trials of "
                  "the trials' median error of the right ones.", "",
                  "| n | angle (deg) | verifications | accepted | right | error |", "|---|---|---|---|---|---|"]
        for n, bins in angles:
            for b, x in bins.items():
                err = (f"{100 * x['median_err_m']:.1f} cm {x['median_err_deg']:.2f} deg"
                       if x.get("median_err_m") is not None else "-")
                lines.append(f"| {n} | {b} | {x['verifications']} | {x['accepted']} | {x['right']} | {err} |")
    scale = [(n, x, sch[x][n]["closure_scale_error"]) for n in [str(y) for y in s["robots"]] for x in sch
             if "closure_scale_error" in sch[x].get(n, {})]
    if scale:
        lines += ["", "## Monocular closures' Sim(3) scale against ground truth", "",
                  "Relative error of each accepted closure's scale against the ratio of its two keyframes' local "
                  "metres per unit (each map's keyframes within 10 of it aligned to ground truth by Sim(3)).", "",
                  "| n | scheme | closures (all trials) | median abs | p90 abs | within 5 % | worst |",
                  "|---|---|---|---|---|---|---|"]
        for n, x, e in scale:
            lines.append(f"| {n} | {x} | {e['closures']} | {100 * e['median_abs']:.1f} % | "
                         f"{100 * e['p90_abs']:.1f} % | {100 * e['within_5pct']:.0f} % | {100 * e['max_abs']:.1f} % |")
    lines += tradeoff_md(s)
    lines += per_n_md(s)
    lines += accuracy_md(s)
    lines += ["", "## The paper's published figures beside ours", ""]
    for k, v in PAPER.items():
        lines.append(f"- {k}: {v}")
    if "query_all_over_dii" in s:
        lines.append("- measured query_all / dii bytes: " + ", ".join(
            f"n={n}: {v:.1f}x" for n, v in s["query_all_over_dii"].items()))
    lines += ["", "Figures: fig1_bytes_per_query.png, fig7_relative_recall.png, fig8_subroutine_times.png, "
              "fig9_estimated_time.png, fig_memory_per_robot.png"]
    write_text_atomic(out / "report.md", "\n".join(lines) + "\n")
    from mrslam.io.html import protocol_html

    write_text_atomic(out / "report.html", protocol_html(out, "\n".join(lines) + "\n"))
