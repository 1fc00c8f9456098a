import json
from pathlib import Path

import numpy as np
import pytest

from mrslam.errors import SplitError
from mrslam.io import read_kitti
from mrslam.sim.route import grid_route
from mrslam.splits import (
    find_revisits,
    load_split_file,
    part_links,
    part_of,
    revisit_segments,
    sample_trial,
    split_sequence,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("n,p", [(4541, 20), (2761, 20), (100, 7), (20, 20)])
def test_split_partitions_sequence(n, p):
    parts = split_sequence(n, p)
    assert len(parts) == p and parts[0].start == 0 and parts[-1].stop == n
    assert all(a.stop == b.start for a, b in zip(parts, parts[1:]))
    sizes = [len(x) for x in parts]
    assert max(sizes) - min(sizes) <= 1


def test_split_overlap_and_errors():
    parts = split_sequence(100, 4, overlap=3)
    assert [(p.start, p.stop) for p in parts] == [(0, 28), (25, 53), (50, 78), (75, 100)]
    with pytest.raises(SplitError):
        split_sequence(3, 4)


def test_revisits_on_real_kitti00(kitti_root):
    t = read_kitti(kitti_root / "poses" / "00.txt")
    pairs = find_revisits(t.poses, max_dist=2.0, max_angle_deg=30, min_gap=100)
    later = np.unique(pairs[pairs[:, 0] <= 10][:, 1])
    assert set(range(4447, 4461)) <= set(later.tolist())
    assert later.min() >= 4440 and later.max() <= 4470
    # the four loop structures listed for KITTI 00 all show up
    segs = revisit_segments(find_revisits(t.poses))
    starts = [s["frames"][0] for s in segs]
    for lo, hi in ((1550, 1648), (3262, 3856), (4418, 4540)):
        assert any(lo - 30 <= s <= hi for s in starts), (lo, hi, segs)
    # every reported pair is within 3 m
    d = np.linalg.norm(t.positions[pairs[:, 0]] - t.positions[pairs[:, 1]], axis=1)
    assert d.max() <= 2.0


def test_trial_sampler_valid_and_deterministic():
    t = grid_route(seed=1)
    pairs = find_revisits(t.poses)
    parts = split_sequence(len(t), 10)
    links = part_links(pairs, parts)
    assert (links == links.T).all() and (np.diag(links) == 0).all()
    for n in (2, 3, 5, 10):
        for k in range(5):
            chosen = sample_trial(links, n, k, seed=3)
            assert chosen == sample_trial(links, n, k, seed=3)
            assert len(set(chosen)) == n and chosen == sorted(chosen)
            assert (links[np.ix_(chosen, chosen)] > 0).any()
    draws = {tuple(sample_trial(links, 3, k, seed=3)) for k in range(20)}
    assert len(draws) > 3
    with pytest.raises(SplitError, match="no ground-truth revisit"):
        sample_trial(np.zeros((5, 5), int), 2, 0)


def test_part_of():
    parts = split_sequence(10, 2)
    assert part_of(np.array([0, 4, 5, 9, 10]), parts).tolist() == [0, 0, 1, 1, -1]


@pytest.mark.parametrize("name,frames", [("kitti_00_20parts.json", 4541), ("kitti_05_20parts.json", 2761)])
def test_committed_split_files(name, frames):
    path = ROOT / "datasets" / "splits" / name
    parts = load_split_file(path)
    d = json.loads(path.read_text())
    assert d["frames"] == frames and len(parts) == 20
    assert parts[0].start == 0 and parts[-1].stop == frames
    assert all(a.stop == b.start for a, b in zip(parts, parts[1:]))
    assert d["linked_part_pairs"], "the paper's sampler needs at least one linked pair"


def test_grid_route_has_revisits_and_kitti_geometry():
    t = grid_route(seed=0)
    assert np.allclose(t.poses[0], np.eye(4))
    assert np.allclose(t.positions[:, 1], 0.0)  # flat ground, constant camera height
    step = np.linalg.norm(np.diff(t.positions, axis=0), axis=1)
    assert np.allclose(step, 0.8, atol=0.05)  # 8 m/s at 10 Hz
    assert len(find_revisits(t.poses)) > 100
    assert not np.array_equal(grid_route(seed=0).poses, grid_route(seed=5).poses)
