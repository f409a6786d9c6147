"""Rasterizing a ``model3d.Mesh`` through a solved camera with OpenGL (moderngl, headless
through EGL: Mesa's CPU renderer where there is no GPU): perspective from the camera's K, R and
t, depth-tested, anti-aliased (multisampled), lit by a key light and the light measured on the
marker. Returns premultiplied colour and coverage in our pixel convention (row 0 at the top)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SAMPLES = 4                      # multisamples per pixel (anti-aliasing)
MARGIN = 2                       # pixels around the model's projected bounding box that are drawn too
AMBIENT = 0.45                   # the share of the light that reaches every face, from all around
KEY = (-0.35, -0.45, -0.82)      # the key light's default direction, towards the light: up (-Z), from the top left

VERTEX = """
#version 330
uniform mat4 mvp;
in vec3 position;
in vec3 normal;
in vec3 color;
out vec3 v_normal;
out vec3 v_color;
centroid out float v_height;   // at a sample inside the triangle: an edge pixel's centre may lie outside
void main() {
    gl_Position = mvp * vec4(position, 1.0);
    v_normal = normal;
    v_color = color;
    v_height = -position.z;
}
"""

FRAGMENT = """
#version 330
uniform vec3 key;
uniform vec3 gain;
uniform float ambient;
in vec3 v_normal;
in vec3 v_color;
centroid in float v_height;
layout(location = 0) out vec4 f_color;
layout(location = 1) out vec4 f_height;
void main() {
    vec3 n = normalize(v_normal);
    float lit = ambient + (1.0 - ambient) * max(dot(n, key), 0.0);
    f_color = vec4(v_color * lit * gain, 1.0);
    f_height = vec4(v_height, 1.0, 0.0, 1.0);   // (height, coverage): resolved, their ratio is the mean height
}
"""


@dataclass(frozen=True)
class Drawn:
    """One render, over the frame region ``roi`` (x0, y0, x1, y1) that the model's bounding box
    covers: ``rgb`` ``(h, w, 3)`` float32 premultiplied by ``alpha`` ``(h, w)`` in [0, 1] (the
    model's coverage of each pixel), and ``height`` ``(h, w)``: how high above the marker's
    plane the model's visible surface is (world units; 0 where the model is not drawn).
    Nothing is drawn outside ``roi``."""

    rgb: np.ndarray
    alpha: np.ndarray
    height: np.ndarray
    roi: tuple[int, int, int, int]

    def full(self, size: tuple[int, int]) -> "Drawn":
        """The same over the whole frame of ``size`` (w, h)."""
        w, h = size
        x0, y0, x1, y1 = self.roi
        rgb, alpha, height = np.zeros((h, w, 3), np.float32), np.zeros((h, w), np.float32), np.zeros((h, w), np.float32)
        rgb[y0:y1, x0:x1], alpha[y0:y1, x0:x1], height[y0:y1, x0:x1] = self.rgb, self.alpha, self.height
        return Drawn(rgb, alpha, height, (0, 0, w, h))


def gl_projection(K: np.ndarray, width: int, height: int, near: float, far: float) -> np.ndarray:
    """OpenGL's projection ``(4, 4)`` for the intrinsics ``K`` in our pixel convention (integer
    pixel centres, y down), for OpenGL's camera (looking down -z, y up): window pixel centres
    land where K puts them."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return np.array([[2 * fx / width, 0, 1 - 2 * (cx + 0.5) / width, 0],
                     [0, 2 * fy / height, 2 * (cy + 0.5) / height - 1, 0],
                     [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)],
                     [0, 0, -1, 0]])


OPENCV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])    # our camera's axes (y down, looking down +z) -> OpenGL's


def _context():
    import moderngl

    errors = []
    for backend in ("egl", None):
        try:
            return moderngl.create_standalone_context(require=330, **({"backend": backend} if backend else {}))
        except Exception as e:      # moderngl raises plain Exceptions for a missing driver
            errors.append(str(e).splitlines()[0] if str(e) else type(e).__name__)
    raise RuntimeError("3-D rendering needs OpenGL 3.3, headless through EGL (Mesa's libEGL and its "
                       f"llvmpipe driver do on a CPU): {errors[-1]}")


def pixel_region(p: np.ndarray, size: tuple[int, int], margin: int) -> tuple[int, int, int, int] | None:
    """The region (x0, y0, x1, y1), x1 and y1 excluded, of a frame of ``size`` (w, h) that the
    points ``p`` ``(N, 2)`` span, ``margin`` pixels wider each way; None where that is off the
    frame."""
    x0, y0 = np.floor(p.min(0)).astype(int) - margin
    x1, y1 = np.ceil(p.max(0)).astype(int) + margin + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, size[0]), min(y1, size[1])
    return (int(x0), int(y0), int(x1), int(y1)) if x1 > x0 and y1 > y0 else None


def check_gl() -> None:
    """Raise the one-line error ``Rasterizer`` would, where this machine cannot draw."""
    _context().release()


class Rasterizer:
    """Renders one mesh into frames of ``size`` (w, h), again and again: the mesh goes to the GL
    once, each ``draw`` takes a camera and a light."""

    def __init__(self, mesh, size: tuple[int, int], samples: int = SAMPLES):
        self.size = tuple(size)
        w, h = self.size
        self.ctx = _context()
        self.prog = self.ctx.program(vertex_shader=VERTEX, fragment_shader=FRAGMENT)
        data = np.concatenate([mesh.positions, mesh.normals, mesh.colors], axis=1).astype("f4")
        self.vbo = self.ctx.buffer(data.tobytes())
        self.ibo = self.ctx.buffer(np.ascontiguousarray(mesh.faces, "i4").tobytes())
        self.vao = self.ctx.vertex_array(self.prog, [(self.vbo, "3f 3f 3f", "position", "normal", "color")],
                                         self.ibo)
        self.msaa = self.ctx.framebuffer(
            [self.ctx.renderbuffer((w, h), 4, samples=samples, dtype="f1"),
             self.ctx.renderbuffer((w, h), 2, samples=samples, dtype="f4")],
            self.ctx.depth_renderbuffer((w, h), samples=samples))
        self.out = self.ctx.framebuffer([self.ctx.renderbuffer((w, h), 4, dtype="f1"),
                                         self.ctx.renderbuffer((w, h), 2, dtype="f4")])
        lo, hi = mesh.positions.min(0).astype(np.float64), mesh.positions.max(0).astype(np.float64)
        self.box = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        self.extent = float(np.linalg.norm(hi - lo))
        self.centre = mesh.positions.mean(0).astype(np.float64)

    def region(self, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[int, int, int, int] | None:
        """The frame region (x0, y0, x1, y1) the model's bounding box covers through the camera
        (the whole frame where the box reaches behind the camera), None where that is off the
        frame."""
        w, h = self.size
        c = self.box @ R.T + t
        if (c[:, 2] <= 1e-9).any():
            return 0, 0, w, h
        return pixel_region(c[:, :2] / c[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2], self.size, MARGIN)

    def draw(self, K: np.ndarray, R: np.ndarray, t: np.ndarray, gain=(1.0, 1.0, 1.0),
             key=KEY) -> Drawn:
        """The mesh seen by the camera ``K [R | t]``, lit by ``key`` (a direction in the world,
        towards the light) and tinted by ``gain`` (the light measured on the marker, per
        channel). Only the region the model covers is drawn (``region``)."""
        import moderngl

        roi = self.region(K, R, t)
        if roi is None:
            return Drawn(np.zeros((0, 0, 3), np.float32), np.zeros((0, 0), np.float32),
                         np.zeros((0, 0), np.float32), (0, 0, 0, 0))
        x0, y0, x1, y1 = roi
        w, h = x1 - x0, y1 - y0
        Kr = K.copy()
        Kr[0, 2], Kr[1, 2] = K[0, 2] - x0, K[1, 2] - y0     # the region drawn at the viewport's corner
        depth = float((R @ self.centre + t)[2])
        near = max(depth - self.extent, depth * 0.01, 1e-6)
        far = depth + 2 * self.extent
        view = np.eye(4)
        view[:3, :3], view[:3, 3] = R, t
        mvp = gl_projection(Kr, w, h, near, far) @ OPENCV_TO_GL @ view
        self.prog["mvp"].write(mvp.T.astype("f4").tobytes())     # column-major
        k = np.asarray(key, np.float64)
        self.prog["key"].value = tuple(k / np.linalg.norm(k))
        self.prog["gain"].value = tuple(float(g) for g in gain)
        self.prog["ambient"].value = AMBIENT
        self.msaa.use()
        self.msaa.viewport = (0, 0, w, h)
        self.ctx.clear(0.0, 0.0, 0.0, 0.0, depth=1.0, viewport=(0, 0, w, h))
        self.ctx.enable(moderngl.DEPTH_TEST)
        self.ctx.disable(moderngl.CULL_FACE)
        self.vao.render(moderngl.TRIANGLES)
        self.ctx.copy_framebuffer(self.out, self.msaa)      # resolves the samples: edges' coverage
        color = np.frombuffer(self.out.read(viewport=(0, 0, w, h), components=4, attachment=0, dtype="f1"),
                              np.uint8).reshape(h, w, 4)[::-1]          # OpenGL's rows run from the bottom
        hgt = np.frombuffer(self.out.read(viewport=(0, 0, w, h), components=2, attachment=1, dtype="f4"),
                            np.float32).reshape(h, w, 2)[::-1]
        alpha = color[..., 3].astype(np.float32) / 255.0
        drawn = hgt[..., 1] > 1e-3
        height = np.zeros((h, w), np.float32)
        height[drawn] = hgt[..., 0][drawn] / hgt[..., 1][drawn]      # the samples' mean height
        return Drawn(color[..., :3].astype(np.float32) / 255.0, alpha, height, roi)

    def release(self) -> None:
        for obj in (self.vao, self.vbo, self.ibo, self.msaa, self.out, self.prog):
            obj.release()
        self.ctx.release()
