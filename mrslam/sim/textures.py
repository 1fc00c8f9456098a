"""Procedural greyscale textures for the synthetic city (numpy + OpenCV, deterministic from a seed).

Facades: plaster or brick base, noise at several scales, a grid of windows
with frames, mullions and sills, shop fronts with signs and doors on the ground
floor, stains. Ground: asphalt noise with cracks and patches. Each texture
covers a fixed size in metres (see ``FACADE_M``) and tiles seamlessly enough
for repeated use; every facade also gets its own offset into its texture.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import cv2
import numpy as np

from mrslam.io.atomic import atomic_open

TEX = 512  # texels per side
FACADE_M = 8.0  # metres of facade covered by one facade texture (both axes): 64 texels per metre
GROUND_M = 16.0  # metres of ground covered by one ground texture


def value_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Smooth noise in [-1, 1] of ``cells`` periods across ``size`` texels, tileable."""
    g = rng.uniform(-1, 1, (cells, cells)).astype(np.float32)
    g = np.pad(g, ((0, 1), (0, 1)), mode="wrap")
    big = cv2.resize(g, (size + size // cells, size + size // cells), interpolation=cv2.INTER_CUBIC)
    return big[:size, :size]


def fractal(rng: np.random.Generator, size: int, octaves: tuple[int, ...] = (4, 8, 16, 32, 64, 128)) -> np.ndarray:
    out = np.zeros((size, size), np.float32)
    amp = 1.0
    for c in octaves:
        out += amp * value_noise(rng, size, c)
        amp *= 0.6
    return out / 2.5


def _rect(img: np.ndarray, x0: int, y0: int, x1: int, y1: int, val: float) -> None:
    img[max(0, y0):max(0, y1), max(0, x0):max(0, x1)] = val


def facade(rng: np.random.Generator, size: int = TEX) -> np.ndarray:
    """One facade texture: base + windows + ground-floor shops, uint8.

    (Long: one sequential recipe drawing from one generator; splitting it would reorder its draws.)"""
    px_per_m = size / FACADE_M
    base = rng.uniform(90, 200)
    img = np.full((size, size), base, np.float32)
    img += 24 * fractal(rng, size)
    img += 20 * fractal(rng, size, (32, 64, 128, 256))  # plaster grain: corners for FAST at every distance
    for _ in range(int(rng.integers(60, 140))):  # small details: vents, plates, pipes, stains
        x, y = rng.integers(0, size, 2)
        w, h = rng.integers(3, 24, 2)
        img[y:y + h, x:x + w] += rng.uniform(-60, 60)
    if rng.random() < 0.35:  # bricks
        bh = int(rng.uniform(0.07, 0.1) * px_per_m)
        bw = int(bh * rng.uniform(2.0, 2.6))
        rows = np.arange(size) // max(bh, 2)
        mortar_r = (np.arange(size) % max(bh, 2)) < 2
        shift = (rows % 2) * (bw // 2)
        cols = (np.arange(size)[None, :] + shift[:, None]) % max(bw, 3) < 2
        img[mortar_r | cols] -= rng.uniform(25, 45)
        img += 10 * value_noise(rng, size, size // max(bw, 3))
    storey = rng.uniform(2.8, 3.6) * px_per_m
    spacing = rng.uniform(2.2, 4.0) * px_per_m
    ww, wh = rng.uniform(0.35, 0.6) * spacing, rng.uniform(0.4, 0.6) * storey
    n_cols = max(1, int(size // spacing))
    n_rows = max(1, int(size // storey))
    glass = rng.uniform(20, 70)
    frame = base + rng.choice([-50, 40])
    for r in range(n_rows):
        y0 = int(r * storey + (storey - wh) * 0.5)
        shop = r == n_rows - 1 and rng.random() < 0.6
        for c in range(n_cols):
            x0 = int(c * spacing + (spacing - ww) * 0.5)
            if shop:
                continue
            if rng.random() < 0.08:  # a wall where a window would be
                continue
            g = glass + rng.uniform(-15, 60) * (rng.random() < 0.3)
            _rect(img, x0 - 3, y0 - 3, int(x0 + ww) + 3, int(y0 + wh) + 3, frame)
            _rect(img, x0, y0, int(x0 + ww), int(y0 + wh), g)
            img[y0:int(y0 + wh), x0:int(x0 + ww)] += 12 * value_noise(rng, size, 64)[y0:int(y0 + wh),
                                                                                      x0:int(x0 + ww)]
            if rng.random() < 0.6:  # mullion
                xm = int(x0 + ww / 2)
                _rect(img, xm - 2, y0, xm + 2, int(y0 + wh), frame)
            _rect(img, x0 - 6, int(y0 + wh) + 3, int(x0 + ww) + 6, int(y0 + wh) + 9, base + 35)  # sill
        if shop:  # shop front: big windows, door, a sign with text-like marks
            y1 = int((r + 1) * storey)
            x = 0
            while x < size:
                w = int(rng.uniform(1.5, 4.0) * px_per_m)
                if rng.random() < 0.3:
                    _rect(img, x + 4, int(y1 - 2.2 * px_per_m), x + int(0.9 * px_per_m), y1, rng.uniform(30, 90))
                else:
                    _rect(img, x + 4, y0, x + w - 4, y1 - 10, glass + rng.uniform(0, 40))
                x += w
            sy = int(y0 - 0.7 * px_per_m)
            sx0 = int(rng.uniform(0, 0.4) * size)
            sx1 = int(sx0 + rng.uniform(0.3, 0.6) * size)
            sv = rng.uniform(200, 250) if rng.random() < 0.5 else rng.uniform(20, 60)
            _rect(img, sx0, sy, sx1, sy + int(0.5 * px_per_m), sv)
            cx = sx0 + 8
            while cx < sx1 - 12:  # glyphs
                gw = int(rng.uniform(6, 14))
                if rng.random() < 0.85:
                    _rect(img, cx, sy + 6, cx + gw, sy + int(0.5 * px_per_m) - 6, 255 - sv)
                cx += gw + int(rng.uniform(3, 8))
    # a cornice band and stains
    y = int(rng.uniform(0.02, 0.15) * size)
    _rect(img, 0, y, size, y + int(0.25 * px_per_m), base + rng.uniform(-40, 40))
    img += 22 * np.clip(value_noise(rng, size, 4), 0, None) * -1
    img += rng.normal(0, 3, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def ground(rng: np.random.Generator, size: int = TEX) -> np.ndarray:
    """Asphalt with cracks, patches and grain, uint8."""
    img = np.full((size, size), rng.uniform(70, 110), np.float32)
    img += 14 * fractal(rng, size, (8, 16, 32, 64, 128, 256))
    for _ in range(int(rng.integers(2, 6))):  # patches
        x, y = rng.integers(0, size, 2)
        w, h = rng.integers(20, 160, 2)
        img[y:y + h, x:x + w] += rng.uniform(-25, 25)
    for _ in range(int(rng.integers(3, 9))):  # cracks: random walks
        p = rng.uniform(0, size, 2)
        a = rng.uniform(0, 2 * np.pi)
        for _s in range(int(rng.integers(30, 120))):
            a += rng.normal(0, 0.4)
            p = (p + 2.0 * np.array([np.cos(a), np.sin(a)])) % size
            cv2.circle(img, (int(p[0]), int(p[1])), 1, float(img.mean() - 45), -1)
    img += 20 * fractal(rng, size, (32, 64, 128, 256))
    img += rng.normal(0, 8, img.shape).astype(np.float32)
    for _ in range(int(rng.integers(150, 300))):  # stones, stains, manhole covers
        x, y = rng.integers(0, size, 2)
        cv2.circle(img, (int(x), int(y)), int(rng.integers(2, 10)), float(rng.uniform(40, 160)), -1)
    return np.clip(img, 0, 255).astype(np.uint8)


def clutter(rng: np.random.Generator, size: int = TEX) -> np.ndarray:
    """Cars, bins, poles: darker, contrasty panels with highlights."""
    img = np.full((size, size), rng.uniform(30, 200), np.float32)
    img += 25 * fractal(rng, size, (2, 4, 8, 16))
    for _ in range(int(rng.integers(3, 10))):
        x, y = rng.integers(0, size, 2)
        w, h = rng.integers(10, 200, 2)
        img[y:y + h, x:x + w] = rng.uniform(10, 245)
    img += rng.normal(0, 4, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def texture_bank(seed: int, n_facades: int = 192, n_ground: int = 4, n_clutter: int = 32) -> np.ndarray:
    """(L, TEX, TEX) uint8 layers: ground first, then clutter, then facades."""
    rng = np.random.default_rng([seed, 7])
    layers = [ground(rng) for _ in range(n_ground)]
    layers += [clutter(rng) for _ in range(n_clutter)]
    layers += [facade(rng) for _ in range(n_facades)]
    return np.stack(layers)


def cache_dir() -> Path | None:
    """Where generated texture banks are kept: ``$MRSLAM_CACHE_DIR`` ("off": nowhere), else
    ``$XDG_CACHE_HOME/mrslam`` (``~/.cache/mrslam``)."""
    d = os.environ.get("MRSLAM_CACHE_DIR")
    if d == "off":
        return None
    if d:
        return Path(d)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "mrslam"


def bank_path(seed: int, n_facades: int, n_ground: int, n_clutter: int, root: Path) -> Path:
    """The bank's file, named by this module's source and the parameters: editing the generator names a new
    file, so a cached bank is always the one :func:`texture_bank` would make now."""
    h = hashlib.sha256(Path(__file__).read_bytes())
    h.update(f"{seed},{n_facades},{n_ground},{n_clutter},{TEX}".encode())
    return root / f"textures-{h.hexdigest()[:20]}.npy"


def cached_texture_bank(seed: int, n_facades: int = 192, n_ground: int = 4, n_clutter: int = 32) -> np.ndarray:
    """:func:`texture_bank`, kept on disk because generating it is slow and every renderer of the same seed
    (each simulate worker, each run) needs it: they load it instead (its time and size: docs/results.md). A
    file that does not load as the expected array is generated again and replaced; a cache that cannot be
    written is only a slower start."""
    root = cache_dir()
    if root is None:
        return texture_bank(seed, n_facades, n_ground, n_clutter)
    path = bank_path(seed, n_facades, n_ground, n_clutter, root)
    shape = (n_ground + n_clutter + n_facades, TEX, TEX)
    try:
        bank = np.load(path, allow_pickle=False)
        if bank.shape == shape and bank.dtype == np.uint8:
            return bank
    except (OSError, ValueError, EOFError):
        pass
    bank = texture_bank(seed, n_facades, n_ground, n_clutter)
    try:
        with atomic_open(path, "wb") as fh:
            np.save(fh, bank, allow_pickle=False)
    except OSError:
        pass
    return bank


def warm_texture_cache(seed: int, n_facades: int = 192, n_ground: int = 4, n_clutter: int = 32) -> None:
    """Generate the bank once before several processes need it (they would each generate it at once)."""
    root = cache_dir()
    if root is not None and not bank_path(seed, n_facades, n_ground, n_clutter, root).is_file():
        cached_texture_bank(seed, n_facades, n_ground, n_clutter)
