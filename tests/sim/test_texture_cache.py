"""The texture bank's disk cache: the same bytes as generating it, regenerated when broken, optional."""

import numpy as np
import pytest

from mrslam.sim import textures
from mrslam.sim.textures import bank_path, cached_texture_bank, texture_bank

SMALL = dict(n_facades=2, n_ground=1, n_clutter=1)


def test_a_cached_bank_is_the_generated_one_and_is_loaded_not_regenerated(tmp_path, monkeypatch):
    monkeypatch.setenv("MRSLAM_CACHE_DIR", str(tmp_path / "cache"))
    fresh = texture_bank(3, **SMALL)
    first = cached_texture_bank(3, **SMALL)
    assert np.array_equal(first, fresh) and first.dtype == np.uint8
    path = bank_path(3, 2, 1, 1, tmp_path / "cache")
    assert path.is_file()
    # another seed is another file, and another bank
    other = cached_texture_bank(4, **SMALL)
    assert bank_path(4, 2, 1, 1, tmp_path / "cache").is_file() and not np.array_equal(other, fresh)

    def no_generation(*_a, **_k):
        raise AssertionError("generated again although cached")

    monkeypatch.setattr(textures, "texture_bank", no_generation)
    assert np.array_equal(cached_texture_bank(3, **SMALL), fresh)


@pytest.mark.parametrize("damage", ["truncated", "wrong_shape"])
def test_a_broken_cache_file_is_generated_again_and_replaced(tmp_path, monkeypatch, damage):
    monkeypatch.setenv("MRSLAM_CACHE_DIR", str(tmp_path))
    fresh = texture_bank(5, **SMALL)
    path = bank_path(5, 2, 1, 1, tmp_path)
    if damage == "truncated":
        cached_texture_bank(5, **SMALL)
        path.write_bytes(path.read_bytes()[:1000])
    else:
        np.save(path, np.zeros((4, 8, 8), np.uint8))
    assert np.array_equal(cached_texture_bank(5, **SMALL), fresh)
    assert np.array_equal(np.load(path), fresh)  # the file was replaced


def test_no_cache_when_off_or_unwritable(tmp_path, monkeypatch):
    fresh = texture_bank(6, **SMALL)
    monkeypatch.setenv("MRSLAM_CACHE_DIR", "off")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert np.array_equal(cached_texture_bank(6, **SMALL), fresh)
    assert not (tmp_path / "xdg").exists()
    (tmp_path / "file").write_text("not a directory")
    monkeypatch.setenv("MRSLAM_CACHE_DIR", str(tmp_path / "file" / "cache"))
    assert np.array_equal(cached_texture_bank(6, **SMALL), fresh)  # the renderer still starts
