"""Synthetic scenes (room, objects, outdoor) as textured triangle soups, and their camera trajectories.

World frame: z up, units = metres at --scale 1. Every triangle carries its own texture coordinates
(in texture repeats), material and texel density, so the renderer can colour a hit from its
primitive id and barycentric coordinates. Solids are wound counter-clockwise seen from outside
(normals point outwards); enclosures (room walls, backdrop) point inwards.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .textures import TEXTURE_SIZE, Material

UP = np.array([0.0, 0.0, 1.0])


@dataclass
class SceneMesh:
    """Triangle soup with per-corner texture coordinates."""

    vertices: np.ndarray  # [T, 3, 3] world coordinates of each triangle's corners
    uvs: np.ndarray  # [T, 3, 2] texture coordinates in repeats
    material: np.ndarray  # [T] index into `materials`
    texel_density: np.ndarray  # [T] level-0 texels per world unit
    materials: list[Material]
    name: str = "scene"

    @property
    def normals(self) -> np.ndarray:
        """Unit face normals [T, 3] from the winding (CCW = front)."""
        v = self.vertices
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return n / np.linalg.norm(n, axis=1, keepdims=True)


@dataclass
class Scene:
    """A mesh plus what the trajectories and the capture metadata need."""

    mesh: SceneMesh
    walk: callable  # (n, rng) -> list[(position, target)]
    orbit: callable  # (n, rng) -> list[(position, target)]
    default_trajectory: str
    depth_range: tuple[float, float]  # nominal true depth range at scale 1
    sky: bool = False
    info: dict = field(default_factory=dict)


class SceneBuilder:
    """Accumulates textured primitives into a SceneMesh."""

    def __init__(self) -> None:
        self.materials: list[Material] = []
        self._index: dict[str, int] = {}
        self._tris: list[np.ndarray] = []
        self._uvs: list[np.ndarray] = []
        self._mat: list[int] = []
        self._density: list[float] = []

    def material(self, name: str, tile: float) -> int:
        key = f"{name}@{tile:g}"
        if key not in self._index:
            self._index[key] = len(self.materials)
            self.materials.append(Material(name=name, tile=tile))
        return self._index[key]

    def triangle(self, corners, uvs, material: int, tile: float | None = None) -> None:
        corners = np.asarray(corners, dtype=np.float64)
        if np.linalg.norm(np.cross(corners[1] - corners[0], corners[2] - corners[0])) < 1e-12:
            return  # degenerate (sphere poles)
        self._tris.append(corners)
        self._uvs.append(np.asarray(uvs, dtype=np.float64))
        self._mat.append(material)
        self._density.append(TEXTURE_SIZE / (tile if tile is not None else self.materials[material].tile))

    def quad(self, p0, p1, p2, p3, material: int, uvs=None, tile: float | None = None) -> None:
        """Quad p0..p3 counter-clockwise seen from its front; uv from edge lengths unless given."""
        p0, p1, p2, p3 = (np.asarray(p, dtype=np.float64) for p in (p0, p1, p2, p3))
        if uvs is None:
            size = tile if tile is not None else self.materials[material].tile
            eu, ev = p1 - p0, p3 - p0
            lu, lv = np.linalg.norm(eu), np.linalg.norm(ev)
            uvs = [(0, 0), (lu / size, 0), (lu / size, lv / size), (0, lv / size)]
        uvs = np.asarray(uvs, dtype=np.float64)
        self.triangle([p0, p1, p2], uvs[[0, 1, 2]], material, tile)
        self.triangle([p0, p2, p3], uvs[[0, 2, 3]], material, tile)

    def poster(self, center, normal, width: float, height: float, material: int) -> None:
        """A picture hung on a wall: one texture repeat stretched over width x height, facing `normal`."""
        n = np.asarray(normal, dtype=np.float64)
        right = np.cross(UP, n) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        right /= np.linalg.norm(right)
        up = np.cross(n, right)
        c = np.asarray(center, dtype=np.float64) + 0.005 * n
        hw, hh = right * width / 2, up * height / 2
        self.quad(c - hw - hh, c + hw - hh, c + hw + hh, c - hw + hh, material,
                  uvs=[(0, 0), (1, 0), (1, 1), (0, 1)], tile=max(width, height))

    def box(self, center, size, material: int, yaw: float = 0.0, inward: bool = False, skip=()) -> None:
        """Axis-aligned (then yawed about z) box; `skip` names faces to leave out ("+z", "-x", ...)."""
        c, half = np.asarray(center, dtype=np.float64), np.asarray(size, dtype=np.float64) / 2
        cos, sin = np.cos(yaw), np.sin(yaw)
        rot = np.array([[cos, -sin, 0], [sin, cos, 0], [0, 0, 1]])
        axes = np.eye(3)
        for axis in range(3):
            for sign in (1.0, -1.0):
                label = ("+" if sign > 0 else "-") + "xyz"[axis]
                if label in skip:
                    continue
                n = sign * axes[axis]
                if axis == 2:
                    t1, t2 = axes[0], sign * axes[1]
                else:
                    t1, t2 = np.cross(UP, n), UP
                h1, h2, hn = (np.abs(t1) @ half), (np.abs(t2) @ half), half[axis]
                local = [n * hn - t1 * h1 - t2 * h2, n * hn + t1 * h1 - t2 * h2, n * hn + t1 * h1 + t2 * h2,
                         n * hn - t1 * h1 + t2 * h2]
                pts = [c + rot @ p for p in local]
                if inward:
                    pts = [pts[0], pts[3], pts[2], pts[1]]
                self.quad(*pts, material)

    def frustum(self, base, radius_bottom: float, radius_top: float, height: float, material: int,
                segments: int = 40, caps: bool = True, inward: bool = False, cap_material: int | None = None) -> None:
        """Cylinder (equal radii) or truncated cone standing on `base`; uv = (arc length, height) / tile."""
        base = np.asarray(base, dtype=np.float64)
        tile = self.materials[material].tile
        angles = np.linspace(0.0, 2 * np.pi, segments + 1)
        ring = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
        mean_r = 0.5 * (radius_bottom + radius_top)
        for k in range(segments):
            b0, b1 = base + radius_bottom * ring[k], base + radius_bottom * ring[k + 1]
            t0, t1 = base + radius_top * ring[k] + UP * height, base + radius_top * ring[k + 1] + UP * height
            u0, u1 = mean_r * angles[k] / tile, mean_r * angles[k + 1] / tile
            v1 = height / tile
            if inward:
                self.quad(b1, b0, t0, t1, material, uvs=[(u1, 0), (u0, 0), (u0, v1), (u1, v1)])
            else:
                self.quad(b0, b1, t1, t0, material, uvs=[(u0, 0), (u1, 0), (u1, v1), (u0, v1)])
        if caps:
            cap = material if cap_material is None else cap_material
            ctile = self.materials[cap].tile
            top_c = base + UP * height
            for k in range(segments):
                t0, t1 = top_c + radius_top * ring[k], top_c + radius_top * ring[k + 1]
                uv = [(p[0] / ctile, p[1] / ctile) for p in (top_c, t0, t1)]
                self.triangle([top_c, t0, t1], uv, cap)
                b0, b1 = base + radius_bottom * ring[k], base + radius_bottom * ring[k + 1]
                uv = [(p[0] / ctile, p[1] / ctile) for p in (base, b1, b0)]
                self.triangle([base, b1, b0], uv, cap)

    def sphere(self, center, radius: float, material: int, n_lat: int = 16, n_lon: int = 32) -> None:
        c = np.asarray(center, dtype=np.float64)
        tile = self.materials[material].tile
        lat = np.linspace(-np.pi / 2, np.pi / 2, n_lat + 1)
        lon = np.linspace(0.0, 2 * np.pi, n_lon + 1)

        def point(i: int, j: int) -> np.ndarray:
            return c + radius * np.array([np.cos(lat[i]) * np.cos(lon[j]), np.cos(lat[i]) * np.sin(lon[j]), np.sin(lat[i])])

        for i in range(n_lat):
            for j in range(n_lon):
                uv = [(radius * lon[jj] / tile, radius * (lat[ii] + np.pi / 2) / tile) for ii, jj in
                      ((i, j), (i, j + 1), (i + 1, j + 1), (i + 1, j))]
                self.quad(point(i, j), point(i, j + 1), point(i + 1, j + 1), point(i + 1, j), material, uvs=uv)

    def build(self, name: str) -> SceneMesh:
        return SceneMesh(
            vertices=np.stack(self._tris), uvs=np.stack(self._uvs), material=np.asarray(self._mat, dtype=np.int64),
            texel_density=np.asarray(self._density, dtype=np.float64), materials=list(self.materials), name=name,
        )


def _ellipse_walk(n, rng, radii, height, target_radius, target_height, phase_jitter=True):
    """A loop around the middle, looking across it at the far side (like a handheld room scan)."""
    phase = rng.uniform(0, 2 * np.pi) if phase_jitter else 0.0
    out = []
    for k in range(n):
        phi = phase + 2 * np.pi * k / n
        pos = np.array([radii[0] * np.cos(phi), radii[1] * np.sin(phi), height + 0.08 * np.sin(3 * phi)])
        look = phi + np.pi + 0.45 * np.sin(2 * phi)
        target = np.array([target_radius * np.cos(look), target_radius * np.sin(look), target_height])
        out.append((pos, target))
    return out


def _orbit(n, rng, center, radius, height, arc=2 * np.pi):
    phase = rng.uniform(0, 2 * np.pi)
    center = np.asarray(center, dtype=np.float64)
    out = []
    for k in range(n):
        phi = phase + arc * k / max(n if arc >= 2 * np.pi else n - 1, 1)
        pos = center + np.array([radius * np.cos(phi), radius * np.sin(phi), height])
        out.append((pos, center))
    return out


def room_scene(rng: np.random.Generator) -> Scene:
    """Indoor box 6 x 5 x 2.7 m with furniture; walk loop inside; true depth ~0.5-6 m."""
    b = SceneBuilder()
    jitter = lambda s: rng.uniform(-s, s)  # noqa: E731
    walls = [b.material(n, 1.2) for n in ("plaster_warm", "plaster_blue", "plaster_green", "brick")]
    # walls one by one (each its own texture) facing inwards, then floor and ceiling
    b.quad([3, 2.5, 0], [3, -2.5, 0], [3, -2.5, 2.7], [3, 2.5, 2.7], walls[0])  # +x wall facing -x
    b.quad([-3, -2.5, 0], [-3, 2.5, 0], [-3, 2.5, 2.7], [-3, -2.5, 2.7], walls[1])  # -x wall facing +x
    b.quad([-3, 2.5, 0], [3, 2.5, 0], [3, 2.5, 2.7], [-3, 2.5, 2.7], walls[2])  # +y wall facing -y
    b.quad([3, -2.5, 0], [-3, -2.5, 0], [-3, -2.5, 2.7], [3, -2.5, 2.7], walls[3])  # -y wall facing +y
    floor, ceiling = b.material("wood", 1.5), b.material("plaster_warm", 2.0)
    b.quad([-3, -2.5, 0], [3, -2.5, 0], [3, 2.5, 0], [-3, 2.5, 0], floor)
    b.quad([-3, -2.5, 2.7], [-3, 2.5, 2.7], [3, 2.5, 2.7], [3, -2.5, 2.7], ceiling)
    # pictures on the walls
    for photo, center, normal, size in (
        ("astronaut", [2.99, 0.3 + jitter(0.3), 1.5], [-1, 0, 0], (1.2, 1.2)),
        ("rocket", [-2.99, -0.5 + jitter(0.3), 1.6], [1, 0, 0], (1.4, 1.0)),
        ("coffee", [0.8 + jitter(0.3), 2.49, 1.5], [0, -1, 0], (1.3, 0.9)),
        ("chelsea", [-1.6 + jitter(0.3), -2.49, 1.7], [0, 1, 0], (1.0, 0.75)),
        ("immunohistochemistry", [-1.2, 2.49, 1.4], [0, -1, 0], (0.9, 0.9)),
    ):
        b.poster(center, normal, size[0], size[1], b.material(photo, 1.0))
    # central table with legs, a sofa, a cabinet, a barrel, a box stack
    table, leg = b.material("checker", 0.6), b.material("camera", 0.5)
    tx, ty = jitter(0.1), jitter(0.1)
    b.box([tx, ty, 0.72], [1.2, 0.8, 0.05], table, yaw=jitter(0.2))
    for sx in (-0.5, 0.5):
        for sy in (-0.3, 0.3):
            b.frustum([tx + sx, ty + sy, 0.0], 0.03, 0.03, 0.7, leg, segments=12)
    b.box([tx + 0.1, ty, 0.845], [0.3, 0.2, 0.2], b.material("coffee", 0.3), yaw=0.4)
    sofa = b.material("fabric", 0.5)
    b.box([0.0, -2.1, 0.22], [2.0, 0.7, 0.44], sofa)
    b.box([0.0, -2.4, 0.6], [2.0, 0.2, 0.75], sofa)
    b.box([2.75, -0.2 + jitter(0.2), 0.9], [0.45, 1.4, 1.8], b.material("wood", 0.8))
    b.frustum([-2.5, 2.0, 0.0], 0.3, 0.3, 0.9, b.material("gravel", 0.6), segments=40, cap_material=b.material("coins", 0.6))
    stack = b.material("chelsea", 0.5)
    b.box([-2.4, -1.9, 0.25], [0.5, 0.5, 0.5], stack, yaw=0.2)
    b.box([-2.4, -1.9, 0.7], [0.4, 0.4, 0.4], b.material("retina", 0.4), yaw=0.6)
    b.frustum([2.4, 2.0, 0.0], 0.2, 0.12, 1.0, b.material("colorwheel", 0.5), segments=32)
    mesh = b.build("room")
    return Scene(
        mesh=mesh,
        walk=lambda n, r: _ellipse_walk(n, r, (1.7, 1.3), 1.45, 2.4, 0.95),
        orbit=lambda n, r: _orbit(n, r, [0, 0, 0.75], 1.5, 0.8),
        default_trajectory="walk",
        depth_range=(0.5, 6.0),
    )


def objects_scene(rng: np.random.Generator) -> Scene:
    """Objects on a round table in a studio backdrop; orbit around them; true depth ~0.3-2 m."""
    b = SceneBuilder()
    jitter = lambda s: rng.uniform(-s, s)  # noqa: E731
    b.frustum([0, 0, -0.04], 0.75, 0.75, 0.04, b.material("wood", 0.6), segments=64, cap_material=b.material("checker", 0.4))
    b.frustum([0, 0, -0.75], 0.06, 0.06, 0.71, b.material("camera", 0.3), segments=16, caps=False)
    b.frustum([0, 0, -0.75], 1.2, 1.2, 2.2, b.material("plaster_blue", 0.8), segments=64, caps=False, inward=True)
    b.quad([-1.3, -1.3, -0.75], [1.3, -1.3, -0.75], [1.3, 1.3, -0.75], [-1.3, 1.3, -0.75], b.material("gravel", 0.8))
    b.quad([-1.3, -1.3, 1.45], [-1.3, 1.3, 1.45], [1.3, 1.3, 1.45], [1.3, -1.3, 1.45], b.material("plaster_warm", 1.0))
    b.box([0.15 + jitter(0.05), 0.1, 0.15], [0.25, 0.18, 0.3], b.material("coffee", 0.3), yaw=0.3 + jitter(0.2))
    b.frustum([-0.2, 0.2 + jitter(0.05), 0.0], 0.07, 0.07, 0.22, b.material("chelsea", 0.25), cap_material=b.material("coins", 0.2))
    b.sphere([-0.15 + jitter(0.05), -0.22, 0.1], 0.1, b.material("astronaut", 0.3))
    b.frustum([0.3, -0.25, 0.0], 0.09, 0.04, 0.28, b.material("rocket", 0.3), segments=32)
    b.box([-0.4, -0.05, 0.06], [0.16, 0.3, 0.12], b.material("brick", 0.2), yaw=-0.5)
    b.box([0.05, -0.45, 0.05], [0.2, 0.12, 0.1], b.material("retina", 0.2), yaw=0.9)
    b.box([0.42, 0.3, 0.04], [0.12, 0.12, 0.08], b.material("colorwheel", 0.15), yaw=0.2)
    mesh = b.build("objects")
    return Scene(
        mesh=mesh,
        walk=lambda n, r: _orbit(n, r, [0, 0, 0.08], 0.8, 0.4, arc=np.pi),
        orbit=lambda n, r: _orbit(n, r, [0, 0, 0.08], 0.9, 0.45),
        default_trajectory="orbit",
        depth_range=(0.3, 2.0),
    )


def outdoor_scene(rng: np.random.Generator) -> Scene:
    """A street between buildings with far towers, trees and cars; walk along it; depth ~2-200 m; sky."""
    b = SceneBuilder()
    # one ground plane under road, sidewalks and buildings: rays slipping through an edge still land on it
    b.quad([-60, -60, 0], [260, -60, 0], [260, 60, 0], [-60, 60, 0], b.material("asphalt", 3.0))
    for side in (1.0, -1.0):
        y0, y1 = 5.0 * side, 8.0 * side
        b.box([95, (y0 + y1) / 2, 0.075], [270, 3.0, 0.15], b.material("brick", 1.0), skip=("-z",))
        x = -40.0
        facades = [b.material(n, t) for n, t in (("facade", 6.0), ("facade", 8.0), ("brick", 2.0), ("plaster_warm", 3.0))]
        while x < 200:
            width, depth, height = rng.uniform(8, 20), rng.uniform(8, 15), rng.uniform(8, 40)
            b.box([x + width / 2, side * (8.0 + depth / 2), height / 2], [width, depth, height],
                  facades[int(rng.integers(len(facades)))], skip=("-z",))
            x += width + rng.uniform(0.0, 3.0)
        for k in range(14):  # trees on the sidewalk
            tx = 5 + 14 * k + rng.uniform(-2, 2)
            b.frustum([tx, side * 6.8, 0.15], 0.18, 0.14, 3.0, b.material("wood", 0.8), segments=12, caps=False)
            b.sphere([tx, side * 6.8, 4.2], 1.6, b.material("grass", 1.0), n_lat=10, n_lon=16)
        for k in range(6):  # parked cars
            cx = 12 + 22 * k + rng.uniform(-3, 3)
            colour = b.material(("checker", "colorwheel", "coffee")[k % 3], 1.5)
            b.box([cx, side * 3.9, 0.75], [4.2, 1.8, 1.1], colour)
            b.box([cx - 0.2, side * 3.9, 1.6], [2.2, 1.6, 0.6], b.material("camera", 1.5))
    # far structures closing the street: a tower block and two towers
    b.box([200, 0, 35], [14, 60, 70], b.material("facade", 10.0), skip=("-z",))
    b.box([150, 30, 60], [20, 20, 120], b.material("facade", 12.0), skip=("-z",))
    b.frustum([170, -35, 0], 12, 8, 90, b.material("plaster_blue", 10.0), segments=32)
    mesh = b.build("outdoor")

    def walk(n, r):
        out = []
        for k in range(n):
            s = k / max(n - 1, 1)
            pos = np.array([25.0 * s, 0.3 * np.sin(6 * s), 1.6])
            yaw = 0.25 * np.sin(2 * np.pi * s * 1.5)
            out.append((pos, pos + np.array([np.cos(yaw), np.sin(yaw), 0.05])))
        return out

    return Scene(
        mesh=mesh,
        walk=walk,
        orbit=lambda n, r: _orbit(n, r, [40, 0, 2.0], 3.5, -0.4),
        default_trajectory="walk",
        depth_range=(2.0, 200.0),
        sky=True,
    )


SCENES = {"room": room_scene, "objects": objects_scene, "outdoor": outdoor_scene}


def build_scene(name: str, seed: int) -> Scene:
    """The scene `name` with its layout jitter drawn from `seed`."""
    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; choose one of {', '.join(SCENES)}")
    return SCENES[name](np.random.default_rng(seed))
