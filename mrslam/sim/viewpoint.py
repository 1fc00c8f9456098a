"""EuRoC-format loop pairs with a chosen viewpoint change, rendered through a real camera model.

The real EuRoC frames we have (``V1_01_micro``, a few seconds of flight) barely
move, so they cannot test verification across a wide viewpoint change. This module renders
pairs of stereo views of one place seen from two directions ``angle`` degrees
apart (yaw about the facade point both look at), through the cameras of a real
EuRoC ``sensor.yaml`` pair: each physical camera's own intrinsics, its
radial-tangential distortion and its pose in the body (``T_BS``), so the
output is RAW distorted images that go through the same stereoRectify path as
real EuRoC data (:class:`mrslam.io.EurocSequence`).

Output: an ASL folder (``mav0/cam0|cam1/{sensor.yaml,data.csv,data/*.png}``)
plus ``groundtruth_tum.txt`` (the body poses) and ``pairs.json`` (which frames
form a pair and their angle). Frames 2k and 2k+1 are pair k.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np

from mrslam.errors import DatasetError
from mrslam.io.atomic import write_bytes_atomic, write_json_atomic, write_text_atomic
from mrslam.io.common import StereoCalib
from mrslam.io.euroc import CameraYaml, read_sensor_yaml
from mrslam.io.trajectory import Trajectory, format_tum
from mrslam.sim.world import WorldParams, build_world

# a narrow street: facades 4.5-6 m from the path, clutter 2 m from it (EuRoC's room is ~3-8 m deep; the
# city's textures are made for KITTI's 6-30 m and look blurred from closer)
CLOSE_WORLD = WorldParams(road_clearance=3.5, kerb_clearance=2.0, setback=(4.5, 6.0), width=(5.0, 12.0),
                          depth=(5.0, 10.0), height=(5.0, 14.0), gap=(0.3, 2.0))
TARGET_X = 5.0  # lateral distance of the point both views look at


def _yaw(psi: float) -> np.ndarray:
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _small_rotation(rng: np.random.Generator, deg: float) -> np.ndarray:
    return cv2.Rodrigues(rng.normal(0.0, math.radians(deg), 3).reshape(3, 1))[0]


def pair_poses(angle_deg: float, rng: np.random.Generator, target_z: float, target_x: float = 3.0,
               ) -> tuple[np.ndarray, np.ndarray]:
    """Two T_world_cam0 looking at the point (target_x, 0, target_z) from yaws angle_deg apart.

    World axes as the synthetic city's (KITTI camera: x right, y down, z along the street).
    Each camera gets its own small random tilt, height and distance, so the pair is not symmetric.
    """
    out = []
    for sign in (-1.0, 1.0):
        psi = math.radians(90.0 + sign * angle_deg / 2.0 + rng.normal(0.0, 1.0))
        dist = target_x / max(0.3, math.sin(psi)) * rng.uniform(0.9, 1.0)
        P = np.array([target_x, rng.normal(0.0, 0.1), target_z])
        T = np.eye(4)
        T[:3, :3] = _yaw(psi) @ _small_rotation(rng, 2.0)
        T[:3, 3] = P - dist * T[:3, 2]
        out.append(T)
    return out[0], out[1]


def _distortion_map(Kr: np.ndarray, cam: CameraYaml) -> tuple[np.ndarray, np.ndarray]:
    """For every raw pixel of ``cam``, where it lies in the pinhole render with matrix Kr (remap maps)."""
    w, h = cam.size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
    xy = cv2.undistortPoints(pts, cam.K, cam.dist).reshape(h, w, 2)  # ideal normalised coordinates
    return ((Kr[0, 0] * xy[..., 0] + Kr[0, 2]).astype(np.float32),
            (Kr[1, 1] * xy[..., 1] + Kr[1, 2]).astype(np.float32))


def _render_camera(renderer, dmap: tuple[np.ndarray, np.ndarray], T_world_cam: np.ndarray, key) -> np.ndarray:
    """One raw (distorted) image at T_world_cam: a pinhole render resampled through the distortion map."""
    img, _ = renderer.render(T_world_cam, noise_key=key)
    return cv2.remap(img, dmap[0], dmap[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _render_calib(cams: list[CameraYaml]) -> StereoCalib:
    """A pinhole camera wide enough to cover every raw pixel of the given cameras after undistortion."""
    f = max(max(c.K[0, 0], c.K[1, 1]) for c in cams)
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    for c in cams:
        w, h = c.size
        border = np.array([[x, y] for x in np.linspace(0, w - 1, 25) for y in (0, h - 1)]
                          + [[x, y] for y in np.linspace(0, h - 1, 25) for x in (0, w - 1)], np.float64)
        xy = cv2.undistortPoints(border.reshape(-1, 1, 2), c.K, c.dist).reshape(-1, 2)
        lo, hi = np.minimum(lo, xy.min(0)), np.maximum(hi, xy.max(0))
    lo, hi = lo - 0.02, hi + 0.02
    W, H = int(math.ceil((hi[0] - lo[0]) * f)) + 2, int(math.ceil((hi[1] - lo[1]) * f)) + 2
    K = np.array([[f, 0.0, -lo[0] * f + 1.0], [0.0, f, -lo[1] * f + 1.0], [0.0, 0.0, 1.0]])
    return StereoCalib(K=K, baseline=0.0, width=W, height=H)


def _sensor_yaml(cam: CameraYaml, name: str) -> str:
    T = ", ".join(f"{v:.12g}" for v in cam.T_BS.ravel())
    fu, fv, cu, cv = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
    return (f"%YAML:1.0\nsensor_type: camera\ncomment: mrslam viewpoint pairs, {name}\n"
            f"T_BS:\n  cols: 4\n  rows: 4\n  data: [{T}]\nrate_hz: 20\nresolution: [{cam.size[0]}, {cam.size[1]}]\n"
            f"camera_model: pinhole\nintrinsics: [{fu:.6f}, {fv:.6f}, {cu:.6f}, {cv:.6f}]\n"
            f"distortion_model: radial-tangential\n"
            f"distortion_coefficients: [{', '.join(f'{d:.10g}' for d in cam.dist)}]\n")


def render_viewpoint_pairs(out: str | Path, camera_dir: str | Path, angles_deg: list[float], seed: int = 0,
                           pairs_per_angle: int = 1, neighbours: tuple[float, ...] = ()) -> dict:
    """Write an ASL folder of raw stereo pairs seen ``angle`` degrees apart; returns pairs.json's content.
    (Long: one sequential recipe, the cameras, each pair's render and pairs.json.)

    ``neighbours``: offsets (m) along the street of extra views of each pair's first camera (its robot's
    neighbouring keyframes, a candidate's local map), rendered after every pair (the pairs' frames and images
    stay those without them) and listed as the pair's ``neighbours``.

    ``camera_dir``: a real EuRoC folder (holds mav0/cam0|cam1/sensor.yaml) whose cameras are used.
    """
    from mrslam.sim.render import StereoRenderer

    camera_dir = Path(camera_dir)
    bad = [a for a in angles_deg if not 0.0 <= float(a) <= 120.0]
    if bad or not angles_deg or pairs_per_angle < 1:
        raise DatasetError(f"viewpoint pairs: angles must be 0-120 deg (got {list(angles_deg)}) and "
                           f"pairs_per_angle >= 1 (got {pairs_per_angle})")
    mav_in = camera_dir / "mav0" if (camera_dir / "mav0").is_dir() else camera_dir
    cams = [read_sensor_yaml(mav_in / f"cam{i}" / "sensor.yaml") for i in (0, 1)]
    rng = np.random.default_rng(seed)
    n_pairs = len(angles_deg) * pairs_per_angle
    length = 12.0 * n_pairs + 20.0
    path = np.tile(np.eye(4), (int(length) + 1, 1, 1))
    path[:, 2, 3] = np.arange(int(length) + 1, dtype=np.float64)  # a straight street along z
    world = build_world(path, seed, CLOSE_WORLD)
    rcal = _render_calib(cams)
    dmaps = [_distortion_map(rcal.K, c) for c in cams]  # once per camera, not per image
    renderer = StereoRenderer(world, rcal, seed=seed, near=0.1, far=200.0)
    out = Path(out)
    mav = out / "mav0"
    t0_ns = 1_000_000_000_000
    stamps, body, meta, firsts = [], [], [], []
    try:
        frame = 0

        def shoot(T):
            nonlocal frame
            T_world_body = T @ np.linalg.inv(cams[0].T_BS)
            stamp = t0_ns + frame * 50_000_000
            for ci, cam in enumerate(cams):
                img = _render_camera(renderer, dmaps[ci], T_world_body @ cam.T_BS, (frame, ci))
                ok, png = cv2.imencode(".png", img)
                write_bytes_atomic(mav / f"cam{ci}" / "data" / f"{stamp}.png", png.tobytes())
            stamps.append(stamp)
            body.append(T_world_body)
            frame += 1

        for k, angle in enumerate(a for a in angles_deg for _ in range(pairs_per_angle)):
            side = 1.0 if k % 2 == 0 else -1.0  # alternate the street side
            Ta, Tb = pair_poses(float(angle), rng, target_z=10.0 + 12.0 * k, target_x=TARGET_X)
            for j, T in enumerate((Ta, Tb)):
                if side < 0:  # mirror to the other side: look at -x
                    M = np.diag([-1.0, 1.0, 1.0])
                    T = T.copy()
                    T[:3, 3] = M @ T[:3, 3]
                    T[:3, :3] = M @ T[:3, :3] @ M
                if j == 0:
                    firsts.append(T)
                shoot(T)
            meta.append({"frames": [frame - 2, frame - 1], "angle_deg": float(angle)})
        for m, T in zip(meta, firsts, strict=True):
            m["neighbours"] = []
            for off in neighbours:
                Tn = T.copy()
                Tn[2, 3] += float(off)
                m["neighbours"].append(frame)
                shoot(Tn)
    finally:
        renderer.release()
    for ci, cam in enumerate(cams):
        write_text_atomic(mav / f"cam{ci}" / "sensor.yaml", _sensor_yaml(cam, f"cam{ci} of {mav_in}"))
        write_text_atomic(mav / f"cam{ci}" / "data.csv",
                          "#timestamp [ns],filename\n" + "".join(f"{s},{s}.png\n" for s in stamps))
    write_text_atomic(out / "groundtruth_tum.txt",
                      format_tum(Trajectory(np.asarray(body), np.asarray(stamps, np.float64) * 1e-9)))
    info = {"camera_dir": str(camera_dir), "seed": seed, "pairs": meta}
    write_json_atomic(out / "pairs.json", info)
    return info


def load_pairs(root: str | Path) -> list[dict]:
    return json.loads((Path(root) / "pairs.json").read_text())["pairs"]
