"""A replicated DII's hand-off over the real network (zenoh on loopback, free ports) with messages dropped:
chunked, each chunk acknowledged and sent again until it is, no posting lost."""

import time

import numpy as np

from mrslam.assembly import RobotAssembly
from mrslam.fleet.node import RobotNode
from mrslam.net.codec import MsgType
from mrslam.net.transport import Endpoint, Faults, free_port
from place_recognition.ownership import HRW, Ownership
from place_recognition.vocabulary import VocabularyTree

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])


def test_handoff_in_acknowledged_chunks_loses_no_posting_under_drops():
    voc = VocabularyTree.random(8, 3, seed=1)  # 512 words
    W = len(voc.weights)
    p0, p1 = free_port(), free_port()
    # 20 % of every data message lost each way (hand-off chunks and their acknowledgements too); messages over
    # 8 KiB refused: the whole hand-off (about 90 kB) fits in no single message
    e0 = Endpoint("ho", 0, p0, [], max_bytes=8192, members={0, 1}, faults=Faults(drop_rate=0.2, seed=3))
    e1 = Endpoint("ho", 1, p1, [p0], max_bytes=8192, members={0, 1}, faults=Faults(drop_rate=0.2, seed=4))
    try:
        a = RobotNode(0, 2, e0, voc, RobotAssembly(K, 50.0, query_timeout_s=0.1, retries=1), replicas=1)
        b = RobotNode(1, 2, e1, voc, RobotAssembly(K, 50.0, query_timeout_s=0.1, retries=1), replicas=1)
        e1.serve("robot/1/ping", lambda m: (MsgType.CONTROL, dict(text="pong")))
        for _ in range(100):  # (CONTROL is never dropped)
            if e0.request("robot/1/ping", 1, MsgType.CONTROL, 0.2, text="ping"):
                break
            time.sleep(0.1)
        else:
            raise AssertionError("no link")
        # robot 1 was away: robot 0 alone held every word and indexed 12 frames of 3 robots meanwhile
        a.set_members([0])
        b.set_members([0])
        rng = np.random.default_rng(0)
        rows = [(r, f, 0.1 * f, w, rng.uniform(0.01, 1.0)) for r in range(3) for f in range(12)
                for w in rng.choice(W, 120, replace=False)]
        robots, frames, times, words, weights = (np.array(c) for c in zip(*rows))
        assert a.services.on_postings((robots, frames, times, words, weights)) == len(rows)
        # robot 1 is back: robot 0 hands it the postings of the words it owns now, in chunks of 100 (2.2 kB)
        a.handoff_chunk = 100
        b.set_members([0, 1])
        sent = a.set_members([0, 1])
        mine = Ownership([0, 1], 1, HRW).owners(words)[:, 0] == 1
        assert sent == mine.sum() > 1000  # (some 20 chunks)
        assert a.handoff_lost == 0
        assert e0.stats["dropped"] > 0 and e1.stats["dropped"] > 0 and e0.stats["retries"] > 0
        got = b.services.shard.index.postings(np.arange(W))
        have = {(int(r), int(f), int(w)): float(v) for r, f, _t, w, v in zip(*got)}
        want = {(int(r), int(f), int(w)): float(v) for r, f, w, v in
                zip(robots[mine], frames[mine], words[mine], weights[mine])}
        assert have.keys() == want.keys()  # every posting once, nothing else
        assert np.allclose([have[k] for k in want], list(want.values()), atol=1e-6)  # (float32 on the wire)
    finally:
        e0.close()
        e1.close()
