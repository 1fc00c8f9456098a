"""Offscreen OpenGL stereo renderer (moderngl on EGL; Mesa llvmpipe works without a GPU).

The projection matrix reproduces the pinhole model of the calibration
exactly: pixel (u, v) (OpenCV convention, integer = pixel centre) of a point
in the camera frame (x right, y down, z forward) is u = fx x / z + cx,
v = fy y / z + cy. Textures are mipmapped with anisotropic filtering and edges
are smoothed by a small Gaussian blur, as a real camera's optics would.
(Mesa's llvmpipe is fast without anisotropic filtering and MSAA: one
1241x376 view takes about 10 ms; 4x MSAA triples that, and anisotropic
filtering together with MSAA takes minutes per frame, so neither is used.)
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from mrslam.errors import MrslamError
from mrslam.io.common import StereoCalib
from mrslam.sim.textures import cached_texture_bank
from mrslam.sim.world import N_CLUTTER, N_FACADES, N_GROUND, World

VERT = """
#version 330
uniform mat4 mvp;
in vec3 in_pos;
in vec2 in_uv;
in float in_layer;
in float in_shade;
out vec2 uv;
out float layer;
out float shade;
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    uv = in_uv; layer = in_layer; shade = in_shade;
}
"""
FRAG = """
#version 330
uniform sampler2DArray tex;
uniform float gain;
in vec2 uv;
in float layer;
in float shade;
out vec4 color;
void main() {
    float g = texture(tex, vec3(uv, layer)).r * shade * gain;
    color = vec4(g, g, g, 1.0);
}
"""


class RenderError(MrslamError):
    """The offscreen renderer cannot start (no EGL / OpenGL 3.3)."""


def projection(calib: StereoCalib, near: float, far: float) -> np.ndarray:
    W, H = calib.width, calib.height
    P = np.zeros((4, 4))
    P[0, 0] = 2 * calib.fx / W
    P[0, 2] = 1 - (2 * calib.cx + 1) / W
    P[1, 1] = 2 * calib.fy / H
    P[1, 2] = -(1 - (2 * calib.cy + 1) / H)
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2 * far * near / (far - near)
    P[3, 2] = -1
    return P


GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # camera axes: OpenCV (x r, y d, z f) -> OpenGL (x r, y u, z back)


class StereoRenderer:
    def __init__(self, world: World, calib: StereoCalib, seed: int = 0, near: float = 0.5, far: float = 300.0,
                 samples: int = 1, threads: int | None = None, blur_sigma: float = 0.6, noise_sigma: float = 1.0):
        if threads is not None:
            os.environ["LP_NUM_THREADS"] = str(threads)
        import moderngl

        try:
            self.ctx = moderngl.create_standalone_context(backend="egl", require=330)
        except Exception as e:  # noqa: BLE001 - moderngl raises bare Exceptions
            raise RenderError(f"offscreen OpenGL (EGL) is not available: {e}; install libegl1 and "
                              "libgl1-mesa-dri") from None
        self.calib, self.near, self.far = calib, near, far
        ctx = self.ctx
        bank = cached_texture_bank(seed, N_FACADES, N_GROUND, N_CLUTTER)
        L, S, _ = bank.shape
        self.tex = ctx.texture_array((S, S, L), 1, bank.tobytes())
        self.tex.build_mipmaps()
        self.tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        self.tex.repeat_x = self.tex.repeat_y = True
        self.prog = ctx.program(vertex_shader=VERT, fragment_shader=FRAG)
        self.prog["gain"].value = 1.0
        self.vbo = ctx.buffer(world.vertices.astype("f4").tobytes())
        self.ibo = ctx.buffer(world.indices.astype("u4").tobytes())
        self.vao = ctx.vertex_array(self.prog, [(self.vbo, "3f 2f 1f 1f", "in_pos", "in_uv", "in_layer",
                                                 "in_shade")], self.ibo)
        W, H = calib.width, calib.height
        self.ms = ctx.framebuffer(ctx.renderbuffer((W, H), 1, samples=samples),
                                  ctx.depth_renderbuffer((W, H), samples=samples)) if samples > 1 else None
        self.fbo = ctx.framebuffer(ctx.renderbuffer((W, H), 1), ctx.depth_renderbuffer((W, H)))
        self.P = projection(calib, near, far)
        self.sky = 0.93
        self.blur_sigma, self.noise_sigma, self.seed = blur_sigma, noise_sigma, seed

    def render(self, T_world_cam: np.ndarray, depth: bool = False,
               noise_key: tuple[int, ...] | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """Grey image (H, W) uint8 and, optionally, depth along z (H, W) float32 (inf where sky).

        ``noise_key`` seeds the sensor noise (e.g. (frame, camera)), so renders are reproducible.
        """
        ctx = self.ctx
        view = GL_FROM_CV @ np.linalg.inv(T_world_cam)
        mvp = (self.P @ view).astype("f4")
        self.prog["mvp"].write(mvp.T.tobytes())  # column-major
        self.tex.use(0)
        target = self.ms or self.fbo
        target.use()
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)
        target.clear(self.sky, self.sky, self.sky, 1.0, depth=1.0)
        self.vao.render()
        if self.ms is not None:
            ctx.copy_framebuffer(self.fbo, self.ms)
        W, H = self.calib.width, self.calib.height
        img = np.frombuffer(self.fbo.read(components=1, dtype="f1"), np.uint8).reshape(H, W)[::-1].copy()
        if self.blur_sigma > 0 or self.noise_sigma > 0:
            f = img.astype(np.float32)
            if self.blur_sigma > 0:
                f = cv2.GaussianBlur(f, (0, 0), self.blur_sigma)
            if self.noise_sigma > 0:
                rng = np.random.default_rng([self.seed, 99, *(noise_key or (0,))])
                f += rng.normal(0.0, self.noise_sigma, f.shape).astype(np.float32)
            img = np.clip(f + 0.5, 0, 255).astype(np.uint8)
        z = None
        if depth:
            if self.ms is not None:  # depth of the resolved image: render once more without MSAA
                self.fbo.use()
                self.fbo.clear(depth=1.0)
                self.vao.render()
            d = np.frombuffer(self.fbo.read(components=1, attachment=-1, dtype="f4"), np.float32).reshape(H, W)[::-1]
            n, f = self.near, self.far
            zn = 2.0 * d.astype(np.float64) - 1.0
            z = (2.0 * f * n / ((f + n) - zn * (f - n))).astype(np.float32)
            z[d >= 1.0] = np.inf
        return img, z

    def render_stereo(self, T_world_cam0: np.ndarray, depth: bool = False, frame: int = 0):
        """Left and right images (and the left depth map); the right camera is +baseline along x."""
        T1 = T_world_cam0.copy()
        T1[:3, 3] = T_world_cam0[:3, 3] + T_world_cam0[:3, 0] * self.calib.baseline
        left, z = self.render(T_world_cam0, depth, (frame, 0))
        right, _ = self.render(T1, False, (frame, 1))
        return left, right, z

    def release(self) -> None:
        self.ctx.release()
