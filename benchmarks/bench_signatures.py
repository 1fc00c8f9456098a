"""The cost of signed messages (Ed25519 per member, mrslam.net.certs.SigningKeys) per add-query: bytes at the wire
and wall time, signed against unsigned, measured in the same run on two identical 3-robot fleets (real
RobotNodes, real Endpoints encoding, signing, verifying and decoding every message; sessions in process, so
the time is the robots' own work, no link latency that would hide it).

    python benchmarks/bench_signatures.py [--queries 40] [--features 2000]

Robots 1 and 2 hold maps whose keyframes see the same synthetic world as robot 0's (2000 features each, depth
for most; robot 1's 0.4 m beside robot 0's path): robot 0's add-queries go through the DII and are verified
(RANSAC, accepted). The add-queries of the two fleets alternate, so that the machine's noise hits both alike.
Prints the medians and the overhead; writes benchmarks/out/signatures.json.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import numpy as np
from _common import save

K = np.array([[718.856, 0, 607.19], [0, 718.856, 185.22], [0, 0, 1]])


def _world(n_points: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    P = np.stack([rng.uniform(-30, 30, n_points), rng.uniform(-3, 2, n_points), rng.uniform(-10, 200, n_points)], 1)
    D = rng.integers(0, 256, (n_points, 32), dtype=np.uint8)
    return P, D


def _keyframe(voc, robot, index, T_world_cam, P, D, features, rng):
    from mrslam.keyframes import bow_hook
    from mrslam.vo.keyframe import Keyframe

    Xc = (np.linalg.inv(T_world_cam) @ np.c_[P, np.ones(len(P))].T).T[:, :3]
    uv = (K @ Xc.T).T
    ok = Xc[:, 2] > 1.0
    uv = uv[:, :2] / np.where(ok, Xc[:, 2], 1)[:, None]
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] < 1241) & (uv[:, 1] >= 0) & (uv[:, 1] < 376)
    idx = np.flatnonzero(ok)[:features]
    pts = Xc[idx].astype(np.float32)
    far = pts[:, 2] > 60
    pts[far] = np.nan  # (no stereo depth beyond 60 m)
    n = len(idx)
    kp = (uv[idx] + rng.normal(0, 0.3, (n, 2))).astype(np.float32)
    kf = Keyframe(robot, index, index, 0.1 * index, T_world_cam, kp, rng.integers(0, 4, n).astype(np.int8),
                  D[idx], pts, np.where(far, np.nan, 0.05).astype(np.float32), np.full(n, np.nan, np.float32))
    bow_hook(voc)(kf)
    return kf


def _fleet(bus_cls, voc, keys, maps):
    from mrslam.assembly import RobotAssembly
    from mrslam.config import Config
    from mrslam.fleet.node import RobotNode
    from mrslam.keyframes import payload_of
    from mrslam.net.transport import Endpoint

    bus = bus_cls()
    nodes = {}
    import mrslam.net.transport as tr

    tr.open_session = bus.open
    for r in range(3):
        ep = Endpoint("bench", r, None, [], members={0, 1, 2}, keys=keys[r] if keys else None)
        nodes[r] = RobotNode(r, 3, ep, voc, RobotAssembly(K, 386.1448, payload_of(Config()), query_timeout_s=5.0,
                                                             verify_timeout_s=5.0, retries=0))
    for r in (1, 2):
        for kf in maps[r]:
            nodes[r].add_query(kf, kf.t)
    return nodes


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--queries", type=int, default=40)
    ap.add_argument("--features", type=int, default=2000)
    a = ap.parse_args()

    from mrslam.net.certs import SigningKeys, make_fleet_certs
    from place_recognition.vocabulary import VocabularyTree
    from tests.net.inproc import Bus

    voc = VocabularyTree.random(10, 4, seed=3)  # 10^4 words
    P, D = _world(40000)
    rng = np.random.default_rng(1)

    def pose(x, z):
        T = np.eye(4)
        T[:3, 3] = [x, 0, z]
        return T

    n = a.queries
    maps = {1: [_keyframe(voc, 1, i, pose(0.4, 2.0 * i), P, D, a.features, rng) for i in range(n)],
            2: [_keyframe(voc, 2, i, pose(15.0, 2.0 * i + 1), P, D, a.features, rng) for i in range(n)]}
    queries = [_keyframe(voc, 0, i, pose(0.0, 2.0 * i + 0.5), P, D, a.features, rng) for i in range(n)]
    with tempfile.TemporaryDirectory() as d:
        make_fleet_certs(d, 3)
        keys = {r: SigningKeys.load(d, r) for r in range(3)}
    fleets = {"unsigned": _fleet(Bus, voc, None, maps), "signed": _fleet(Bus, voc, keys, maps)}
    out = {k: {"s": [], "cpu": [], "bytes": [], "messages": [], "accepted": 0} for k in fleets}
    for kf in queries:
        for name, nodes in (fleets.items() if kf.index % 2 else reversed(fleets.items())):
            t0, c0 = time.perf_counter(), time.process_time()
            res = nodes[0].add_query(kf, kf.t)
            out[name]["s"].append(time.perf_counter() - t0)
            out[name]["cpu"].append(time.process_time() - c0)
            out[name]["bytes"].append(res.total_bytes)
            out[name]["messages"].append(sum(res.messages.values()))
            out[name]["accepted"] += sum(v.accepted for v in res.verifications)
    fig = {}
    for name, o in out.items():
        fig[name] = {"add_queries": n, "median_s": statistics.median(o["s"]), "mean_s": statistics.mean(o["s"]),
                     "cpu_median_s": statistics.median(o["cpu"]),
                     "bytes_per_add_query": statistics.mean(o["bytes"]),
                     "messages_per_add_query": statistics.mean(o["messages"]), "closures_accepted": o["accepted"]}
    u, s = fig["unsigned"], fig["signed"]
    fig["overhead"] = {"bytes": s["bytes_per_add_query"] / u["bytes_per_add_query"] - 1,
                       "time_median": s["median_s"] / u["median_s"] - 1, "time_mean": s["mean_s"] / u["mean_s"] - 1,
                       # paired: the same keyframe's add-query in both fleets, back to back (less of the noise
                       # between keyframes, whose verification times differ 2x)
                       "time_paired_median": statistics.median(
                           b / a for a, b in zip(out["unsigned"]["s"], out["signed"]["s"], strict=True)) - 1,
                       # this process's CPU time (the in-process fleet runs in one thread): the other jobs on the
                       # machine slow the wall clock of either fleet at random, much less its CPU time
                       "cpu_total": sum(out["signed"]["cpu"]) / sum(out["unsigned"]["cpu"]) - 1,
                       "cpu_paired_median": statistics.median(
                           b / a for a, b in zip(out["unsigned"]["cpu"], out["signed"]["cpu"], strict=True)) - 1}
    msg = b"x" * 30000
    k0 = keys[0]
    t = time.perf_counter()
    for _ in range(200):
        sig = k0.sign(msg)
    t_sign = (time.perf_counter() - t) / 200
    t = time.perf_counter()
    for _ in range(200):
        k0.verify(0, msg, sig)
    t_verify = (time.perf_counter() - t) / 200
    fig["per_message_30kB_us"] = {"sign": 1e6 * t_sign, "verify": 1e6 * t_verify}
    # a small message (a partial query's size), and the verification as it is done (libsodium, PyNaCl) against
    # cryptography's (OpenSSL) on the same key, alternating
    small = b"x" * 700
    sig = k0.sign(small)
    pk = k0.public[0]
    t_nacl, t_ossl = [], []
    for _ in range(20):
        t = time.perf_counter()
        for _ in range(50):
            k0.verify(0, small, sig)
        t_nacl.append((time.perf_counter() - t) / 50)
        t = time.perf_counter()
        for _ in range(50):
            pk.verify(sig, small)
        t_ossl.append((time.perf_counter() - t) / 50)
    t = time.perf_counter()
    for _ in range(1000):
        k0.sign(small)
    fig["per_message_700B_us"] = {"sign": 1e3 * (time.perf_counter() - t),
                                  "verify_libsodium": 1e6 * statistics.median(t_nacl),
                                  "verify_openssl": 1e6 * statistics.median(t_ossl)}
    for k, v in fig.items():
        print(k, v)
    save("signatures", fig)


if __name__ == "__main__":
    main()
