"""Rendering a world with open3d's ray caster: color, Kinect v2-like depth with its defects, 2D laser.

Every part of the world becomes a triangle mesh in one :class:`open3d.t.geometry.RaycastingScene`
(Embree on the CPU), so a whole image is one ``cast_rays`` call returning the hit distance, the
surface normal and the geometry id per pixel; a table maps geometry ids to object ids and materials.

Color is shaded from the normal (a sky light, a fill light from the camera, ambient), the part's
material and a procedural texture that is fixed to the object (sampled in the object's own frame, so
it moves with the object and gives the optical-flow tracker real corners), then gamma-encoded with
sensor noise. Depth is the hit's ``z`` in the depth camera's optical frame, then spoiled the way a
Kinect v2 spoils it (see :func:`kinect_defects`). The laser casts its beams in its scan plane.
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    import open3d as o3d

from toolkit.records import CameraIntrinsics
from toolkit.sim.world import Material, Part, World

__all__ = ["CameraView", "KinectDepthModel", "LaserModel", "Renderer", "kinect_defects"]


def _o3d() -> Any:
    """open3d, imported when the first scene is built (it costs ~170 MB and seconds; reading a simulated
    session's truth, as every replay of one does, needs none of it)."""
    return importlib.import_module("open3d")


def _tensor(a: np.ndarray) -> Any:
    """An open3d tensor sharing ``a``'s data (open3d's stubs do not know numpy arrays)."""
    return _o3d().core.Tensor(a)


TEXTURES = ("plain", "noise", "wood", "fabric", "tiles", "screen", "metal")
TEX_SIZE = 256


def _part_mesh(part: Part, xy: tuple[float, float], z0: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(V, 3)`` in the map and triangles ``(T, 3)`` of one part."""
    sx, sy, sz = part.size
    if part.kind == "box":
        m = _o3d().geometry.TriangleMesh.create_box(sx, sy, sz)
        v = np.asarray(m.vertices) - np.array([sx / 2, sy / 2, sz / 2])
    else:
        m = _o3d().geometry.TriangleMesh.create_cylinder(radius=sx / 2, height=sz, resolution=16, split=1)
        v = np.asarray(m.vertices).copy()
    tri = np.asarray(m.triangles).astype(np.uint32)
    v = v + np.array(part.centre)
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    v = v @ R.T + np.array([xy[0], xy[1], z0])
    return v, tri


def _make_texture(kind: str, rng: np.random.Generator) -> np.ndarray:
    """A ``TEX_SIZE`` square, tileable, zero-mean texture in about [-1, 1]."""
    n = TEX_SIZE

    f = np.fft.fftfreq(n)

    def blur_noise(sigma: float, sigma_y: float | None = None) -> np.ndarray:
        """White noise low-passed by a periodic Gaussian (so the texture tiles without seams)."""
        sy = sigma if sigma_y is None else sigma_y
        g = np.exp(-2 * np.pi**2 * ((f[None, :] * sigma) ** 2 + (f[:, None] * sy) ** 2))
        a = np.fft.ifft2(np.fft.fft2(rng.standard_normal((n, n))) * g).real
        return ((a - a.mean()) / (a.std() + 1e-9)).astype(np.float32)

    if kind == "plain":
        t = 0.3 * blur_noise(16)
    elif kind == "noise":
        t = 0.6 * blur_noise(6) + 0.4 * blur_noise(2)
    elif kind == "metal":
        t = 0.5 * blur_noise(1.5) + 0.5 * np.tile(np.sin(np.arange(n) / n * 2 * np.pi * 3)[None, :], (n, 1)).astype(np.float32)
    elif kind == "wood":  # grain along the texture's u axis, planks of 1/4 texture
        a = blur_noise(30, 1.5)
        rows = np.arange(n)[:, None]
        planks = np.where(rows % (n // 4) < 2, -2.5, 0.0) + rng.uniform(-0.6, 0.6, (4, 1)).repeat(n // 4, 0)
        t = 0.7 * a + planks.astype(np.float32)
    elif kind == "fabric":
        weave = np.sin(np.arange(n)[:, None] * 2 * np.pi / 4) * np.sin(np.arange(n)[None, :] * 2 * np.pi / 4)
        t = 0.6 * blur_noise(3) + 0.3 * weave.astype(np.float32) + 0.4 * blur_noise(12)
    elif kind == "tiles":
        r = np.arange(n)
        grout = ((r[:, None] % (n // 2)) < 3) | ((r[None, :] % (n // 2)) < 3)
        tone = rng.uniform(-0.5, 0.5, (2, 2)).repeat(n // 2, 0).repeat(n // 2, 1)
        t = np.where(grout, -2.5, tone + 0.3 * blur_noise(3)).astype(np.float32)
    elif kind == "screen":
        g = np.linspace(-1, 1, n, dtype=np.float32)
        t = 0.8 * (g[:, None] + g[None, :]) / 2 + 0.1 * blur_noise(20)
    else:
        raise ValueError(f"unknown texture {kind!r}")
    return np.clip(t, -3, 3).astype(np.float32)


@dataclass(frozen=True)
class CameraView:
    """One rendered camera image.

    Attributes:
        depth: ``(H, W) float32`` z in the optical frame, metres; ``inf`` where nothing was hit.
        object_id: ``(H, W) int32``: 0 structure or nothing, else the object id.
        material: ``(H, W) int32`` index into :attr:`Renderer.materials` (-1 where nothing was hit).
        triangle: ``(H, W) int64`` index of the hit triangle in the renderer's tables (-1: nothing).
        geometry: ``(H, W) int64`` scene geometry id (-1 where nothing was hit).
        cos_incidence: ``(H, W) float32`` |cos| of the angle between the ray and the surface normal.
        points: ``(H, W, 3) float32`` hit points in the map.
    """

    depth: NDArray[np.float32]
    object_id: NDArray[np.int32]
    material: NDArray[np.int32]
    triangle: NDArray[np.int64]
    geometry: NDArray[np.int64]
    cos_incidence: NDArray[np.float32]
    points: NDArray[np.float32]


_SKY = np.array([0.35, 0.25, 0.9]) / np.linalg.norm([0.35, 0.25, 0.9])
_SRGB_LUT = np.rint(np.linspace(0, 1, 4096) ** (1 / 2.2) * 255.0).astype(np.int16)


class Renderer:
    """A world in a ray-casting scene.

    Per-geometry tables (object id, material, object frame) and per-triangle tables (flat sky
    lighting, texture projection axis) are built once, so shading a frame is a handful of gathers.

    Args:
        world: what to render.
        texture_seed: seed of the procedural textures (fixed per world by default).
    """

    def __init__(self, world: World, texture_seed: int | None = None) -> None:
        self.world = world
        self.scene = _o3d().t.geometry.RaycastingScene()
        materials: list[Material] = list(world.structure_materials)
        geom_obj: list[int] = []
        geom_mat: list[int] = []
        geom_frame: list[tuple[float, float, float, float]] = []  # object frame (x, y, z0, yaw)
        tri_offset: list[int] = []
        tri_light: list[np.ndarray] = []
        tri_axis: list[np.ndarray] = []
        self.object_meshes: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        n_tri = 0

        def add(v: np.ndarray, tri: np.ndarray, oid: int, mat: int, frame: tuple[float, float, float, float]) -> None:
            nonlocal n_tri
            self.scene.add_triangles(_tensor(v.astype(np.float32)), _tensor(tri))
            e1, e2 = v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]]
            nrm = np.cross(e1, e2)
            nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12  # outward: we only ever see outer faces
            c, s = math.cos(frame[3]), math.sin(frame[3])
            nl = np.abs(np.stack([c * nrm[:, 0] + s * nrm[:, 1], -s * nrm[:, 0] + c * nrm[:, 1], nrm[:, 2]], 1))
            axis = np.where((nl[:, 2] >= nl[:, 0]) & (nl[:, 2] >= nl[:, 1]), 0, np.where(nl[:, 1] >= nl[:, 0], 1, 2))
            tri_light.append((0.36 + 0.42 * np.clip(nrm @ _SKY, 0, None)).astype(np.float32))
            tri_axis.append(axis.astype(np.int8))
            tri_offset.append(n_tri)
            n_tri += len(tri)
            geom_obj.append(oid)
            geom_mat.append(mat)
            geom_frame.append(frame)

        for part in world.walls:
            v, tri = _part_mesh(part, (0.0, 0.0), 0.0, 0.0)
            add(v, tri, 0, part.material, (0.0, 0.0, 0.0, 0.0))
        for obj in world.objects:
            base = len(materials)
            materials.extend(obj.materials)
            verts, tris = [], []
            offset = 0
            for part in obj.parts:
                v, tri = _part_mesh(part, obj.xy, obj.z0, obj.yaw)
                add(v, tri, obj.id, base + part.material, (obj.xy[0], obj.xy[1], obj.z0, obj.yaw))
                verts.append(v)
                tris.append(tri + offset)
                offset += len(v)
            self.object_meshes[obj.id] = (np.concatenate(verts), np.concatenate(tris))
        self.materials = materials
        # Index -1 (a miss) maps to the extra last entry of every table.
        self._geom_obj = np.array([*geom_obj, 0], np.int32)
        self._geom_mat = np.array([*geom_mat, -1], np.int32)
        frames = np.array([*geom_frame, (0, 0, 0, 0)], np.float32)
        self._geom_x, self._geom_y, self._geom_z = frames[:, 0], frames[:, 1], frames[:, 2]
        self._geom_c, self._geom_s = np.cos(frames[:, 3]), np.sin(frames[:, 3])
        self._tri_offset = np.array([*tri_offset, n_tri], np.int64)
        self._tri_light = np.concatenate([*tri_light, np.zeros(1, np.float32)])
        self._tri_axis = np.concatenate([*tri_axis, np.zeros(1, np.int8)])
        self._mat_rgb = np.array([m.rgb for m in materials] + [(0.0, 0.0, 0.0)], np.float32)
        self._mat_tex = np.array([TEXTURES.index(m.texture) for m in materials] + [0], np.int32)
        self._mat_inv_scale = np.array([TEX_SIZE / m.scale_m for m in materials] + [1.0], np.float32)
        self._mat_contrast = np.array([m.contrast for m in materials] + [0.0], np.float32)
        self.mat_dropout = np.array([m.dropout for m in materials] + [0.0], np.float32)
        rng = np.random.default_rng(world.seed * 7919 + 17 if texture_seed is None else texture_seed)
        self._textures = np.stack([_make_texture(k, rng) for k in TEXTURES])
        self._iso: dict[int, o3d.t.geometry.RaycastingScene] = {}
        self._dirs_cache: dict[tuple[int, int, bytes], tuple[np.ndarray, np.ndarray]] = {}
        self._noise = np.rint(np.random.default_rng(rng.integers(1 << 31)).normal(0, 1.6, (1 << 21,))).astype(np.int16)

    # ---------------------------------------------------------------------------------------- casting
    def _dirs(self, cam: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel ray directions with unit optical z ``(H*W, 3)``, and their lengths."""
        key = (cam.width, cam.height, cam.K.tobytes())
        got = self._dirs_cache.get(key)
        if got is None:
            u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
            K = cam.K
            d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
            got = (d.astype(np.float32), np.linalg.norm(d, axis=1).astype(np.float32))
            self._dirs_cache[key] = got
        return got

    def view(self, cam: CameraIntrinsics, T_map_cam: np.ndarray) -> CameraView:
        """Cast one ray per pixel of ``cam`` placed at ``T_map_cam`` (optical frame in the map)."""
        d_cam, d_len = self._dirs(cam)
        d = d_cam @ T_map_cam[:3, :3].T.astype(np.float32)
        o = T_map_cam[:3, 3].astype(np.float32)
        rays = np.empty((len(d), 6), np.float32)
        rays[:, :3] = o
        rays[:, 3:] = d
        hit = self.scene.cast_rays(_tensor(rays))
        t = hit["t_hit"].numpy()  # ray directions have unit optical z, so t is the depth z
        gid = hit["geometry_ids"].numpy().astype(np.int64)
        miss = gid == _o3d().t.geometry.RaycastingScene.INVALID_ID
        gid[miss] = -1
        prim = hit["primitive_ids"].numpy().astype(np.int64)
        tri = np.where(miss, -1, self._tri_offset[gid] + prim)
        n = hit["primitive_normals"].numpy()
        cos = np.abs(np.einsum("ij,ij->i", n, d)) / d_len
        pts = o + d * np.where(miss, 0.0, t)[:, None]
        h, w = cam.height, cam.width
        return CameraView(
            depth=t.reshape(h, w),
            object_id=self._geom_obj[gid].reshape(h, w),
            material=self._geom_mat[gid].reshape(h, w),
            triangle=tri.reshape(h, w),
            geometry=gid.reshape(h, w),
            cos_incidence=cos.astype(np.float32).reshape(h, w),
            points=pts.astype(np.float32).reshape(h, w, 3),
        )

    def occluded(self, origin: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Whether the segment from ``origin`` to each of ``points`` (N, 3) is blocked before the point."""
        d = points - origin[None, :].astype(np.float32)
        rays = np.empty((len(d), 6), np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = d
        occ = self.scene.test_occlusions(_tensor(rays), tnear=0.0, tfar=0.985)
        return occ.numpy().astype(bool)

    def cast_distance(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Distance along unit ``dirs`` (N, 3) from ``origin`` to the first hit (``inf`` for none)."""
        rays = np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], 1).astype(np.float32)
        return self.scene.cast_rays(_tensor(rays))["t_hit"].numpy()

    def isolated_hits(self, obj_id: int, cam: CameraIntrinsics, T_map_cam: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Whether the rays through pixels ``uv`` (N, 2) hit object ``obj_id`` alone (no occluders)."""
        scene = self._iso.get(obj_id)
        if scene is None:
            v, tri = self.object_meshes[obj_id]
            scene = _o3d().t.geometry.RaycastingScene()
            scene.add_triangles(_tensor(v.astype(np.float32)), _tensor(tri.astype(np.uint32)))
            self._iso[obj_id] = scene
        K = cam.K
        d = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))], 1)
        d = d @ T_map_cam[:3, :3].T
        rays = np.concatenate([np.broadcast_to(T_map_cam[:3, 3], d.shape), d], 1).astype(np.float32)
        return np.isfinite(scene.cast_rays(_tensor(rays))["t_hit"].numpy())

    # ---------------------------------------------------------------------------------------- shading
    def shade(self, view: CameraView, rng: np.random.Generator) -> np.ndarray:
        """An sRGB ``uint8`` image of ``view``: textured albedo under flat sky light, a camera fill light and noise."""
        h, w = view.geometry.shape
        g = view.geometry.reshape(-1)
        tri = view.triangle.reshape(-1)
        mat = view.material.reshape(-1)
        p = view.points.reshape(-1, 3)
        dx, dy = p[:, 0] - self._geom_x[g], p[:, 1] - self._geom_y[g]
        c, s = self._geom_c[g], self._geom_s[g]
        lx, ly = c * dx + s * dy, c * dy - s * dx  # the hit in its object's frame
        lz = p[:, 2] - self._geom_z[g]
        axis = self._tri_axis[tri]  # texture plane: 0 top (x, y), 1 front/back (x, z), 2 sides (y, z)
        tu = np.where(axis == 2, ly, lx)
        tv = np.where(axis == 0, ly, lz)
        inv = self._mat_inv_scale[mat]
        iu = (tu * inv).astype(np.int64) & (TEX_SIZE - 1)
        iv = (tv * inv).astype(np.int64) & (TEX_SIZE - 1)
        tex = self._textures[self._mat_tex[mat], iv, iu]
        depth = np.minimum(view.depth.reshape(-1), 8.0)
        light = self._tri_light[tri] + 0.3 * view.cos_incidence.reshape(-1) - 0.03 * depth
        shade = np.maximum((1.0 + self._mat_contrast[mat] * tex) * light, 0.0) * 4095.0
        idx = np.minimum(self._mat_rgb[mat] * shade[:, None], 4095.0).astype(np.int16)
        srgb = _SRGB_LUT[idx]
        start = int(rng.integers(0, len(self._noise) - h * w))
        srgb += self._noise[start : start + h * w, None]
        return np.clip(srgb, 0, 255).astype(np.uint8).reshape(h, w, 3)

    def render_color(
        self, cam: CameraIntrinsics, T_map_cam: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, CameraView]:
        """Shaded RGB image and its geometry (object ids) from ``T_map_cam``."""
        view = self.view(cam, T_map_cam)
        return self.shade(view, rng), view


@dataclass(frozen=True)
class KinectDepthModel:
    """How a Kinect v2 spoils depth (all lengths in metres).

    Attributes:
        min_m, max_m: nothing nearer or farther is measured (0 in the image).
        noise_m: range noise sigma at 1 m, growing with the square of the range.
        edge_jump: a relative depth jump in a 3x3 window above this invalidates the pixel (flying pixels).
        grazing_cos: surfaces seen at a cosine of incidence under this return nothing.
        emitter_offset_m: the illuminator's offset along the optical x axis; surfaces it cannot see are
            shadowed (holes beside near edges).
        dropout: scale of the dark/shiny-surface dropouts (0 disables them).
        border_k1: radial distortion of the raw sensor; rectification leaves a black, curved border.
    """

    min_m: float = 0.5
    max_m: float = 4.5
    noise_m: float = 0.0015
    edge_jump: float = 0.05
    grazing_cos: float = 0.12
    emitter_offset_m: float = 0.07
    dropout: float = 1.0
    border_k1: float = 0.09


def kinect_defects(
    view: CameraView,
    cam: CameraIntrinsics,
    T_map_cam: np.ndarray,
    renderer: Renderer,
    rng: np.random.Generator,
    model: KinectDepthModel | None = None,
) -> np.ndarray:
    """``(H, W) uint16`` millimetre depth with Kinect v2 defects from an exact ``view``.

    Invalid pixels (0) come from: the rectification border and corners; range limits; grazing
    incidence; flying pixels at depth discontinuities; the illuminator's shadow; blob-shaped dropouts
    on dark or shiny materials. Valid pixels carry range noise.
    """
    m = model or KinectDepthModel()
    h, w = view.depth.shape
    z = view.depth.astype(np.float64).copy()
    valid = np.isfinite(z)
    z[~valid] = 0.0
    valid &= (z >= m.min_m) & (z <= m.max_m)
    valid &= view.cos_incidence >= m.grazing_cos
    # Flying pixels: a relative jump inside the 3x3 neighbourhood.
    zf = np.where(np.isfinite(view.depth), view.depth, 20.0).astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    zmax, zmin = cv2.dilate(zf, k), cv2.erode(zf, k)
    jump = (zmax - zmin) > m.edge_jump * zmin
    valid &= ~(jump & (zf > zmin + 0.5 * (zmax - zmin)))  # the far side of an edge loses its return
    # Illuminator shadow: points the emitter cannot see.
    if m.emitter_offset_m:
        emitter = T_map_cam[:3, 3] + T_map_cam[:3, 0] * m.emitter_offset_m
        idx = np.flatnonzero(valid.ravel())
        if idx.size:
            occ = renderer.occluded(emitter, view.points.reshape(-1, 3)[idx])
            shadow = np.zeros(h * w, bool)
            shadow[idx[occ]] = True
            valid &= ~shadow.reshape(h, w)
    # Dropouts: low-frequency noise thresholded by how hard the material is for time-of-flight.
    if m.dropout:
        coarse = cv2.GaussianBlur(rng.standard_normal((h // 8 + 2, w // 8 + 2)).astype(np.float32), (0, 0), 1.0)
        up = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
        z_blob = (up - up.mean()) / (up.std() + 1e-6)
        # Uniform in [0, 1] (normal CDF by its logistic approximation): thresholding it at ``prob``
        # drops about that share of the surface, in blobs.
        u_blob = 1.0 / (1.0 + np.exp(-1.702 * z_blob))
        prob = renderer.mat_dropout[view.material] * m.dropout * (1.3 - 0.8 * view.cos_incidence)
        fine = rng.random((h, w), dtype=np.float32)
        valid &= ~((u_blob < prob) | (fine < 0.15 * prob))
    # Rectification border: rectified pixels whose raw (distorted) position falls off the sensor.
    if m.border_k1:
        K = cam.K
        u, v = np.meshgrid(np.arange(w), np.arange(h))
        xn, yn = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
        r2 = xn * xn + yn * yn
        f = 1 + m.border_k1 * r2 + 0.3 * m.border_k1 * r2 * r2
        ur, vr = xn * f * K[0, 0] + K[0, 2], yn * f * K[1, 1] + K[1, 2]
        valid &= (ur >= 1) & (ur <= w - 2) & (vr >= 1) & (vr <= h - 2)
    sigma = m.noise_m * (0.6 + 0.4 * z * z) / np.maximum(view.cos_incidence, 0.3)
    zn = z + rng.standard_normal((h, w)) * sigma
    mm = np.where(valid, np.rint(zn * 1000.0), 0)
    return np.clip(mm, 0, 65535).astype(np.uint16)


@dataclass(frozen=True)
class LaserModel:
    """A Hokuyo URG-04LX-like scanner: 240 degrees, 683 beams, 0.02-5.6 m, 10 Hz."""

    beams: int = 683
    fov_deg: float = 240.0
    range_min: float = 0.02
    range_max: float = 5.6
    rate_hz: float = 10.0
    noise_m: float = 0.01
    dropout: float = 0.005

    @property
    def angle_increment(self) -> float:
        return math.radians(self.fov_deg) / (self.beams - 1)

    @property
    def angle_min(self) -> float:
        return -math.radians(self.fov_deg) / 2

    def angles(self) -> np.ndarray:
        return self.angle_min + self.angle_increment * np.arange(self.beams)

    def scan(self, renderer: Renderer, T_map_laser: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Ranges (float32; ``inf`` = nothing in range, ``NaN`` = a failed reading) of one scan from ``T_map_laser``."""
        a = self.angles()
        local = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1)
        dirs = local @ T_map_laser[:3, :3].T
        r = renderer.cast_distance(T_map_laser[:3, 3], dirs).astype(np.float64)
        r = r + rng.standard_normal(r.shape) * self.noise_m * np.maximum(1.0, r * 0.5)
        r[(r > self.range_max) | (r < self.range_min) | ~np.isfinite(r)] = np.inf  # REP 117: +inf = nothing in range
        r[rng.random(r.shape) < self.dropout] = np.nan  # REP 117: NaN = an erroneous reading
        return r.astype(np.float32)
