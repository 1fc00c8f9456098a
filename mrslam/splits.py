"""The paper's protocol: sequential parts, ground-truth revisits, trial sampling.

A sequence of F frames is cut into P non-overlapping sequential parts (one per
robot), optionally extended by a few frames of overlap. For each number of
robots n, a trial draws n of the P parts at random such that at least one
ground-truth revisit links two of the chosen parts (Cieslewski & Scaramuzza
2017, Sec. V). Revisits come from ground-truth poses: camera positions within
``max_dist`` metres, optical axes within ``max_angle_deg`` degrees, and more
than ``min_gap`` frames apart.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from mrslam.errors import SplitError
from mrslam.io.atomic import write_json_atomic


@dataclass(frozen=True)
class Part:
    index: int
    start: int  # first frame (inclusive)
    stop: int  # last frame + 1

    def __len__(self) -> int:
        return self.stop - self.start

    def contains(self, frames: np.ndarray) -> np.ndarray:
        return (frames >= self.start) & (frames < self.stop)


def split_sequence(n_frames: int, parts: int, overlap: int = 0) -> list[Part]:
    """Cut frames [0, n_frames) into ``parts`` sequential parts of near-equal size.

    Without overlap the parts partition the sequence exactly. With ``overlap``
    > 0 each part also takes the next ``overlap`` frames (parts stay in order).
    """
    if parts < 1:
        raise SplitError(f"parts must be >= 1, got {parts}")
    if n_frames < parts:
        raise SplitError(f"cannot cut {n_frames} frames into {parts} parts")
    if overlap < 0:
        raise SplitError(f"overlap must be >= 0, got {overlap}")
    bounds = np.linspace(0, n_frames, parts + 1).round().astype(int)
    return [Part(i, int(bounds[i]), int(min(n_frames, bounds[i + 1] + overlap))) for i in range(parts)]


def find_revisits(
    poses: np.ndarray, max_dist: float = 3.0, max_angle_deg: float = 30.0, min_gap: int = 100
) -> np.ndarray:
    """Ground-truth revisit pairs (i, j), i < j, as an (M, 2) int array sorted by (j, i).

    ``poses`` are (N, 4, 4) T_world_cam with the camera's optical axis along +z.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if len(poses) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    tree = cKDTree(poses[:, :3, 3])
    pairs = tree.query_pairs(max_dist, output_type="ndarray").astype(np.int64)
    if len(pairs) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    pairs.sort(axis=1)
    pairs = pairs[pairs[:, 1] - pairs[:, 0] > min_gap]
    z = poses[:, :3, 2]
    cos = np.einsum("ij,ij->i", z[pairs[:, 0]], z[pairs[:, 1]])
    pairs = pairs[cos >= np.cos(np.radians(max_angle_deg))]
    order = np.lexsort((pairs[:, 0], pairs[:, 1]))
    return pairs[order]


def revisit_segments(pairs: np.ndarray, max_jump: int = 5) -> list[dict]:
    """Group revisit pairs into segments of consecutive revisiting frames.

    Returns ``[{"frames": [j0, j1], "revisits": [i0, i1], "pairs": m}, ...]``:
    frames j0..j1 (later) revisit frames i0..i1 (earlier).
    """
    if len(pairs) == 0:
        return []
    js = np.unique(pairs[:, 1])
    cuts = np.flatnonzero(np.diff(js) > max_jump) + 1
    segs = []
    for group in np.split(js, cuts):
        m = (pairs[:, 1] >= group[0]) & (pairs[:, 1] <= group[-1])
        seg = pairs[m]
        segs.append({"frames": [int(group[0]), int(group[-1])],
                     "revisits": [int(seg[:, 0].min()), int(seg[:, 0].max())], "pairs": int(m.sum())})
    return segs


def part_of(frames: np.ndarray, parts: list[Part]) -> np.ndarray:
    """Index of the (first) part containing each frame, -1 where none does."""
    frames = np.asarray(frames)
    out = np.full(frames.shape, -1, dtype=np.int64)
    for p in reversed(parts):
        out[p.contains(frames)] = p.index
    return out


def part_links(pairs: np.ndarray, parts: list[Part]) -> np.ndarray:
    """(P, P) symmetric count matrix of revisit pairs linking two different parts."""
    P = len(parts)
    links = np.zeros((P, P), dtype=np.int64)
    if len(pairs):
        a, b = part_of(pairs[:, 0], parts), part_of(pairs[:, 1], parts)
        ok = (a >= 0) & (b >= 0) & (a != b)
        np.add.at(links, (a[ok], b[ok]), 1)
        links = links + links.T
    return links


def sample_trial(links: np.ndarray, n: int, trial: int, seed: int = 0, max_draws: int = 100000) -> list[int]:
    """Draw n of the P parts (sorted indices) so that two chosen parts share a revisit.

    Deterministic in (seed, n, trial): trial K is the same whatever other
    trials are drawn, so runs can be resumed or repeated one at a time.
    """
    P = len(links)
    if not 2 <= n <= P:
        raise SplitError(f"need 2 <= robots <= parts ({P}), got {n}")
    if not (links > 0).any():
        raise SplitError("no ground-truth revisit links two different parts; no valid trial exists")
    rng = np.random.default_rng([seed, n, trial])
    for _ in range(max_draws):
        chosen = np.sort(rng.choice(P, size=n, replace=False))
        if (links[np.ix_(chosen, chosen)] > 0).any():
            return [int(c) for c in chosen]
    raise SplitError(f"no draw of {n} parts out of {P} with a revisit in {max_draws} attempts")


def save_split_file(path: str | Path, sequence: str, n_frames: int, parts: list[Part], pairs: np.ndarray,
                    params: dict) -> None:
    links = part_links(pairs, parts)
    write_json_atomic(path, {
        "format": "mrslam-split-1",
        "sequence": sequence,
        "frames": n_frames,
        "parts": [[p.start, p.stop] for p in parts],
        "revisit_params": params,
        "revisit_pairs": int(len(pairs)),
        "linked_part_pairs": [[int(a), int(b), int(links[a, b])] for a, b in zip(*np.nonzero(np.triu(links)))],
    })


def load_split_file(path: str | Path) -> list[Part]:
    path = Path(path)
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
        parts = [Part(i, int(a), int(b)) for i, (a, b) in enumerate(d["parts"])]
    except FileNotFoundError:
        raise SplitError(f"{path}: split file not found") from None
    except (ValueError, KeyError, TypeError) as e:
        raise SplitError(f"{path}: malformed split file ({e})") from None
    for p in parts:
        if p.start < 0 or p.stop <= p.start:
            raise SplitError(f"{path}: part {p.index} has an empty or negative range [{p.start}, {p.stop})")
    return parts
