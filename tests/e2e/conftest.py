"""The small synthetic world of the end-to-end tests, and a check for orphaned robot processes."""

from pathlib import Path

import numpy as np
import pytest

from mrslam.io import KittiSequence
from mrslam.vo.features import detect_orb
from place_recognition.vocabulary import VocabularyTree
from tests.conftest import city_view, shared_dir

#: robot 0 drives part of the city, robot 1 the same streets 3 frames behind, robot 2 elsewhere
PARTS = [(0, 60), (3, 63), (300, 360)]


def fleet_processes(spec_path: Path) -> list[int]:
    """PIDs of live processes started with this run's fleet.json (orphans, if any)."""
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                cmd = (p / "cmdline").read_bytes()
            except OSError:
                continue
            if str(spec_path).encode() in cmd:
                pids.append(int(p.name))
    return pids


def _build_world(tmp: Path, city: Path) -> None:
    frames = np.unique(np.concatenate([np.arange(a, b) for a, b in PARTS]))
    city_view(city, tmp / "data", frames)  # (the demo's city, frames PARTS: the suite's one rendering of them)
    seq = KittiSequence.open(tmp / "data", "00")
    voc = VocabularyTree.train([detect_orb(seq.read(int(i)).left, 1000)[1] for i in frames[::6]], k=8, L=4)
    voc.save(tmp / "voc.npz")


@pytest.fixture(scope="session")
def world(tmp_path_factory, city):
    """Made once per test run (the workers of ``pytest -n`` share it); tests copy what they change."""
    return shared_dir(tmp_path_factory, "world", lambda tmp: _build_world(tmp, city))
