"""Render synthetic captures with ground truth on the CPU (Open3D RaycastingScene, no GPU, no display).

Colour: the hit's primitive id and barycentric (u, v) give the texture coordinate; the texture is
sampled bilinearly from the mip level that matches the pixel footprint, then shaded with a fixed
two-light Lambert model using the surface's own (outward) normal, so colour does not depend on the
viewpoint. ``--texture low`` keeps a faint texture and adds a point light whose Lambert term and
distance falloff vary over every face (smooth shading, the only other cue); ``--texture none`` uses
each material's mean colour with the fixed lights only (uniform per face, as a CAD render). Depth: rays are K^-1 [x+0.5, y+0.5, 1] (unit z), so Open3D's hit distance *is* the
z-depth. Normals: face normals rotated into the OpenCV camera frame and flipped to face the camera.
Rays that miss (outdoor sky) get depth 0, normal 0 and a sky colour.

A capture directory OUT holds:
  transforms.json       nerfstudio (OpenGL c2w, PINHOLE, shared intrinsics, ply_file_path)
  images/frame_XXXXX.png
  sparse_pc.ply         SfM-like sparse, noisy visible-surface points with colours
  sparse/0/*.txt        the same cameras as a COLMAP text model (+ the sparse points)
  ground_truth.json     units, conventions, true poses, what each file below is
  ground_truth/depth/<stem>.npy    float32 z-depth, capture units, 0 = invalid
  ground_truth/normals/<stem>.npy  float16 [H, W, 3], OpenCV camera frame, facing the camera
  ground_truth/mesh.ply            the scene in capture units
True depth is deliberately not referenced from transforms.json (nerfstudio would load it as sensor
depth in millimetres).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mvsa.camera import camera_rays, pixel_centre, rays_through
from mvsa.geometry import look_at

from ..capture import Capture, CaptureError, Frame, intrinsics_matrix
from ..colmap_reader import write_colmap_capture
from ..ground_truth import atomic_save_npy, atomic_write_text, read_ground_truth, write_ground_truth_json
from ..nerfstudio_reader import write_nerfstudio_capture
from .scenes import Scene, SceneMesh, build_scene
from .textures import TEXTURE_MODES, mip_pyramid, styled_texture

LIGHTS = ((np.array([0.4, 0.3, 0.85]), 0.55), (np.array([-0.5, -0.6, 0.4]), 0.25))  # (direction to light, weight)
AMBIENT = 0.35
SKY_HORIZON = np.array([0.85, 0.90, 0.95], dtype=np.float32)
SKY_ZENITH = np.array([0.35, 0.55, 0.90], dtype=np.float32)
MISS_COLOUR = np.array([0.5, 0.5, 0.5], dtype=np.float32)
POINT_LIGHT = (0.45, 0.35)
"""--texture low: (weight of the point light, height above the scene's centre as a fraction of its extent)."""
FACE_LIGHT_SHARE = 0.75
"""--texture low: the fixed lights' share of the shading (the point light brings the rest)."""


def pinhole_K(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """Square-pixel K with a centred principal point, +0.5 pixel-centre convention (centre = (W/2, H/2))."""
    focal = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    return intrinsics_matrix(focal, focal, width / 2.0, height / 2.0)


class Renderer:
    """Ray casts one SceneMesh; `render` returns image, z-depth, camera-frame normals."""

    def __init__(self, mesh: SceneMesh, sky: bool = False, nthreads: int = 0, texture: str = "full") -> None:
        import open3d as o3d

        if texture not in TEXTURE_MODES:
            raise ValueError(f"--texture {texture!r}: use one of {', '.join(TEXTURE_MODES)}")
        self.texture = texture
        corners = mesh.vertices.reshape(-1, 3)
        low, high = corners.min(axis=0), corners.max(axis=0)
        # the point light of --texture low: above the middle of the scene, falloff over a quarter of its extent
        self.light_position = (0.5 * (low + high) + np.array([0.0, 0.0, POINT_LIGHT[1] * (high[2] - low[2])]))
        self.light_falloff = 0.25 * float(np.linalg.norm(high - low))

        count = len(mesh.vertices)
        self.scene = o3d.t.geometry.RaycastingScene(nthreads=nthreads)
        self.scene.add_triangles(
            o3d.core.Tensor(mesh.vertices.reshape(-1, 3).astype(np.float32)),
            o3d.core.Tensor(np.arange(3 * count, dtype=np.uint32).reshape(count, 3)),
        )
        self.nthreads = nthreads
        self.sky = sky
        normals = mesh.normals.astype(np.float32)  # [T, 3] world, outward
        uv = mesh.uvs.astype(np.float32)
        shade = np.full(count, AMBIENT, dtype=np.float32)
        for direction, weight in LIGHTS:
            shade += weight * np.clip(normals @ (direction / np.linalg.norm(direction)).astype(np.float32), 0, None)
        # one row per triangle, gathered once per pixel:
        # uv0 (2) | uv1 - uv0 (2) | uv2 - uv0 (2) | normal (3) | log2 texel density (1) | shade (1) | material (1)
        self.attributes = np.concatenate([
            uv[:, 0], uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0], normals,
            np.log2(mesh.texel_density).astype(np.float32)[:, None], np.minimum(shade, 1.0)[:, None],
            mesh.material.astype(np.float32)[:, None],
        ], axis=1).astype(np.float32)  # [T, 12]
        pyramids = [mip_pyramid(styled_texture(m.name, texture)) for m in mesh.materials]
        self.sizes = np.array([p.shape[0] for p in pyramids[0]], dtype=np.int64)  # 256, 128, ..., 1
        blocks = [np.stack([p[level] for p in pyramids]).reshape(-1, 3) for level in range(len(self.sizes))]
        self.offsets = np.cumsum([0] + [len(b) for b in blocks[:-1]]).astype(np.int64)
        rgba = np.zeros((sum(len(b) for b in blocks), 4), dtype=np.uint8)
        rgba[:, :3] = np.rint(np.concatenate(blocks) * 255.0).clip(0, 255)
        self.atlas = rgba.view(np.uint32).ravel()  # all levels of all materials, RGBA8 packed: 1 gather per texel
        self._rays_cache: dict = {}

    def _cached_camera_rays(self, K: np.ndarray, height: int, width: int) -> np.ndarray:
        """``mvsa.camera.camera_rays`` [H*W, 3] float32, kept for the next view of the same camera."""
        key = (width, height, tuple(K.ravel()))
        if key not in self._rays_cache:
            rays = camera_rays(np.asarray(K, dtype=np.float64), height, width)  # [H, W, 3], z = 1
            self._rays_cache = {key: rays.reshape(-1, 3).astype(np.float32)}
        return self._rays_cache[key]

    def _sample(self, material: np.ndarray, u: np.ndarray, v: np.ndarray, level: np.ndarray) -> np.ndarray:
        """Bilinear texture lookup with wrap-around at per-pixel mip levels -> [N, 4] float32 in [0, 255]."""
        size = np.take(self.sizes, level)  # [N] texels per side at the chosen level (a power of two)
        mask = size - 1
        x = u * size - 0.5
        y = -v * size - 0.5  # v grows upwards on surfaces, image rows grow downwards
        x0f, y0f = np.floor(x), np.floor(y)
        fx, fy = (x - x0f)[:, None], (y - y0f)[:, None]
        x0 = x0f.astype(np.int64) & mask
        y0 = y0f.astype(np.int64) & mask
        x1, y1 = (x0 + 1) & mask, (y0 + 1) & mask
        base = np.take(self.offsets, level) + material * size * size
        r0, r1 = base + y0 * size, base + y1 * size

        def texel(index: np.ndarray) -> np.ndarray:
            return np.take(self.atlas, index).view(np.uint8).reshape(-1, 4).astype(np.float32)

        c00, c01, c10, c11 = texel(r0 + x0), texel(r0 + x1), texel(r1 + x0), texel(r1 + x1)
        top = c00 + (c01 - c00) * fx
        bottom = c10 + (c11 - c10) * fx
        return top + (bottom - top) * fy

    def _point_light(self, rays: np.ndarray, depth: np.ndarray, dirs_world: np.ndarray,
                     normal_world: np.ndarray) -> np.ndarray:
        """[N, 1] Lambert term x distance falloff of the point light at every hit (two-sided surfaces)."""
        points = rays[:, :3] + depth[:, None] * dirs_world  # [N, 3] world hits (rays have unit z)
        to_light = self.light_position.astype(np.float32) - points
        distance = np.sqrt(np.einsum("ij,ij->i", to_light, to_light))
        facing = np.where(np.einsum("ij,ij->i", normal_world, dirs_world) > 0, np.float32(-1.0), np.float32(1.0))
        cos = np.clip(facing * np.einsum("ij,ij->i", normal_world, to_light) / np.maximum(distance, 1e-6), 0.0, None)
        return (POINT_LIGHT[0] * cos / (1.0 + (distance / self.light_falloff) ** 2))[:, None].astype(np.float32)

    def render(self, K: np.ndarray, world_T_cam: np.ndarray, width: int, height: int) -> dict[str, np.ndarray]:
        """-> image [H, W, 3] uint8 RGB, depth [H, W] float32 (0 = miss), normals [H, W, 3] float32, valid [H, W]."""
        import open3d as o3d

        dirs_cam = self._cached_camera_rays(K, height, width)  # [N, 3], z = 1
        rotation = world_T_cam[:3, :3].astype(np.float32)
        dirs_world = dirs_cam @ rotation.T
        rays = np.empty((len(dirs_cam), 6), dtype=np.float32)
        rays[:, :3] = world_T_cam[:3, 3]
        rays[:, 3:] = dirs_world
        hits = self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=self.nthreads)
        t_hit = hits["t_hit"].numpy()
        valid = np.isfinite(t_hit)
        all_valid = bool(valid.all())
        # shade every pixel (misses use triangle 0 and are overwritten below): cheaper than gather/scatter
        prim = hits["primitive_ids"].numpy().astype(np.int64)
        depth = t_hit if all_valid else np.where(valid, t_hit, np.float32(0.0))  # z-depth: the rays have unit z
        if not all_valid:
            prim[~valid] = 0
        attr = np.take(self.attributes, prim, axis=0)  # [N, 12]
        bary = hits["primitive_uvs"].numpy()

        uv = attr[:, 0:2] + bary[:, :1] * attr[:, 2:4] + bary[:, 1:] * attr[:, 4:6]
        normal_world = attr[:, 6:9]
        # mip level from the footprint: texels per pixel = z * ray length / (f |cos|) * texels per unit
        ray_len = np.sqrt(np.einsum("ij,ij->i", dirs_world, dirs_world))
        dot = np.einsum("ij,ij->i", normal_world, dirs_world)
        cos = np.maximum(np.abs(dot) / ray_len, 0.2)
        footprint = np.log2(np.maximum(depth, 1e-6) * ray_len / (cos * np.float32(K[0, 0]))) + attr[:, 9]
        level = np.clip(np.rint(footprint), 0, len(self.sizes) - 1).astype(np.int64)
        albedo = self._sample(attr[:, 11].astype(np.int64), uv[:, 0], uv[:, 1], level)
        shade = attr[:, 10:11]
        if self.texture == "low":
            shade = np.minimum(FACE_LIGHT_SHARE * shade + self._point_light(rays, depth, dirs_world, normal_world), 1.0)
        colour = albedo[:, :3] * (shade / 255.0)
        if not all_valid:
            miss = np.nonzero(~valid)[0]
            if self.sky:
                elevation = np.clip(dirs_world[miss, 2] / ray_len[miss], 0.0, 1.0)[:, None]
                colour[miss] = SKY_HORIZON * (1 - elevation) + SKY_ZENITH * elevation
            else:
                colour[miss] = MISS_COLOUR
        normals_cam = normal_world @ rotation  # R^T n as row vectors
        normals_cam *= np.where(dot > 0, np.float32(-1.0), np.float32(1.0))[:, None]  # face the camera
        if not all_valid:
            normals_cam[~valid] = 0.0
        image = (np.clip(colour, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
        return {
            "image": image.reshape(height, width, 3),
            "depth": depth.reshape(height, width),
            "normals": normals_cam.reshape(height, width, 3),
            "valid": valid.reshape(height, width),
        }


def trajectory_poses(scene: Scene, trajectory: str, views: int, seed: int) -> list[np.ndarray]:
    """True OpenCV camera-to-world poses (scale 1) along the scene's walk or orbit."""
    if trajectory not in ("walk", "orbit"):
        raise ValueError(f"unknown trajectory {trajectory!r}; use walk or orbit")
    rng = np.random.default_rng([seed, 1])
    path = (scene.walk if trajectory == "walk" else scene.orbit)(views, rng)
    return [look_at(position, target) for position, target in path]


def perturb_pose(pose: np.ndarray, rng: np.random.Generator, translation_std: float, rotation_std: float) -> np.ndarray:
    """Pose with a random rotation (axis-angle ~ N(0, rotation_std^2) per axis) and translation noise."""
    rvec = rng.normal(0.0, rotation_std, 3)
    delta = cv2.Rodrigues(rvec)[0]
    noisy = pose.copy()
    noisy[:3, :3] = pose[:3, :3] @ delta
    noisy[:3, 3] = pose[:3, 3] + rng.normal(0.0, translation_std, 3)
    return noisy


def sample_surface_points(render: dict, K: np.ndarray, world_T_cam: np.ndarray, count: int,
                          rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """SfM-like points: textured pixels (chosen by gradient), back-projected with true depth, plus noise."""
    gray = render["image"].astype(np.float32).mean(axis=2)
    grad = np.abs(cv2.Sobel(gray, cv2.CV_32F, 1, 0)) + np.abs(cv2.Sobel(gray, cv2.CV_32F, 0, 1))
    weight = (grad * render["valid"]).ravel() + 1e-6 * render["valid"].ravel()
    if weight.sum() <= 0 or count <= 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    count = min(count, int((weight > 0).sum()))
    picks = rng.choice(len(weight), size=count, replace=False, p=weight / weight.sum())
    ys, xs = np.divmod(picks, render["depth"].shape[1])
    depth = render["depth"][ys, xs].astype(np.float64)
    cam = rays_through(pixel_centre(xs, ys), np.asarray(K, dtype=np.float64)) * depth[:, None]
    world = cam @ world_T_cam[:3, :3].T + world_T_cam[:3, 3]
    sigma = 0.002 + 0.003 * depth
    sigma[rng.random(count) < 0.02] *= 15.0  # a few outliers, as triangulation leaves them
    world += rng.normal(0.0, 1.0, world.shape) * sigma[:, None]
    return world, render["image"][ys, xs]


def _write_point_cloud(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """ASCII PLY with float xyz and uchar rgb (what nerfstudio writes and reads)."""
    lines = ["ply", "format ascii 1.0", f"element vertex {len(xyz)}", "property float x", "property float y",
             "property float z", "property uchar red", "property uchar green", "property uchar blue", "end_header"]
    body = [f"{x:.6f} {y:.6f} {z:.6f} {r} {g} {b}" for (x, y, z), (r, g, b) in zip(xyz, rgb.astype(int))]
    atomic_write_text(path, "\n".join(lines + body) + "\n")


def _write_mesh(path: Path, mesh: SceneMesh, scale: float) -> None:
    import open3d as o3d

    count = len(mesh.vertices)
    legacy = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(mesh.vertices.reshape(-1, 3) * scale),
        o3d.utility.Vector3iVector(np.arange(3 * count, dtype=np.int32).reshape(count, 3)),
    )
    legacy.remove_duplicated_vertices()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.ply")
    if not o3d.io.write_triangle_mesh(str(tmp), legacy, write_ascii=False):
        raise CaptureError(f"could not write {path}; check the directory is writable")
    tmp.replace(path)


@dataclass
class SynthResult:
    """What `synthesize_capture` wrote and how long it took."""

    root: Path
    capture: Capture
    render_seconds: float
    """Ray casting + shading."""
    total_seconds: float
    """Everything after the imports: scene, rendering, writing every file."""
    depth_range: tuple[float, float]
    """True depth range over all views (capture units)."""
    import_seconds: float = 0.0
    """Importing open3d (not included in total_seconds)."""


def synthesize_capture(
    out: Path,
    scene: str = "room",
    views: int = 40,
    width: int = 640,
    height: int = 480,
    trajectory: str | None = None,
    scale: float = 1.0,
    pose_noise: float = 0.0,
    seed: int = 0,
    points: int = 4000,
    hfov_deg: float = 65.0,
    colmap: bool = True,
    overwrite: bool = False,
    nthreads: int = 0,
    texture: str = "full",
) -> SynthResult:
    """Render and write a synthetic capture with ground truth to `out` (layout in the module docstring).

    `scale` multiplies every length written (poses, depths, mesh, points); `pose_noise` is the std of
    the translation noise in scene units before scaling (rotation std = pose_noise / typical scene
    depth, in radians) added to the *written* poses only; everything is deterministic for a `seed`.
    `texture` (full, low, none) changes the images only (module docstring); ground truth is the same.
    """
    tick = time.perf_counter()
    import open3d  # noqa: F401  - seconds on a loaded machine; timed apart from the rendering

    import_seconds = time.perf_counter() - tick
    start = time.perf_counter()
    out = Path(out)
    if views < 1 or width < 8 or height < 8 or scale <= 0 or pose_noise < 0:
        raise ValueError(f"need views >= 1, width/height >= 8, scale > 0, pose_noise >= 0 (got {views}, {width}x{height}, {scale}, {pose_noise})")
    if texture not in TEXTURE_MODES:
        raise ValueError(f"--texture {texture!r}: use one of {', '.join(TEXTURE_MODES)}")
    if (out / "transforms.json").exists() and not overwrite:
        raise CaptureError(f"{out} already holds a capture (transforms.json); pass --overwrite or choose another OUT")
    world = build_scene(scene, seed)
    trajectory = trajectory or world.default_trajectory
    true_poses = trajectory_poses(world, trajectory, views, seed)
    K = pinhole_K(width, height, hfov_deg)
    renderer = Renderer(world.mesh, sky=world.sky, nthreads=nthreads, texture=texture)
    rng_points = np.random.default_rng([seed, 2])
    per_view = int(np.ceil(points / views))
    images_dir, depth_dir, normals_dir = out / "images", out / "ground_truth" / "depth", out / "ground_truth" / "normals"
    for directory in (images_dir, depth_dir, normals_dir):
        directory.mkdir(parents=True, exist_ok=True)

    render_seconds, cloud_xyz, cloud_rgb = 0.0, [], []
    depth_min, depth_max = np.inf, 0.0
    stems = [f"frame_{index:05d}" for index in range(views)]
    for stem, pose in zip(stems, true_poses):
        tick = time.perf_counter()
        result = renderer.render(K, pose, width, height)
        render_seconds += time.perf_counter() - tick
        valid_depth = result["depth"][result["valid"]]
        if valid_depth.size:
            depth_min, depth_max = min(depth_min, float(valid_depth.min())), max(depth_max, float(valid_depth.max()))
        tmp = images_dir / f".{stem}.tmp.png"
        cv2.imwrite(str(tmp), result["image"][..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1])
        tmp.replace(images_dir / f"{stem}.png")
        atomic_save_npy(depth_dir / f"{stem}.npy", result["depth"] * np.float32(scale))
        atomic_save_npy(normals_dir / f"{stem}.npy", result["normals"].astype(np.float16))
        xyz, rgb = sample_surface_points(result, K, pose, per_view, rng_points)
        cloud_xyz.append(xyz)
        cloud_rgb.append(rgb)
    xyz = np.concatenate(cloud_xyz)[:points] * scale
    rgb = np.concatenate(cloud_rgb)[:points]

    scaled_true = [np.concatenate([np.concatenate([p[:3, :3], p[:3, 3:] * scale], 1), p[3:]], 0) for p in true_poses]
    rng_noise = np.random.default_rng([seed, 3])
    typical_depth = float(np.sqrt(world.depth_range[0] * world.depth_range[1]))
    rotation_std = pose_noise / typical_depth
    written = [perturb_pose(p, rng_noise, pose_noise * scale, rotation_std) if pose_noise > 0 else p for p in scaled_true]
    frames = [Frame(image_path=images_dir / f"{stem}.png", K=K.copy(), width=width, height=height, world_T_cam=pose)
              for stem, pose in zip(stems, written)]
    capture = Capture(frames=frames, root=out, source="synthetic", metres_per_unit=1.0 / scale,
                      ply_path=out / "sparse_pc.ply")
    _write_point_cloud(out / "sparse_pc.ply", xyz, rgb)
    _write_mesh(out / "ground_truth" / "mesh.ply", world.mesh, scale)
    write_nerfstudio_capture(capture, ply_file_path="sparse_pc.ply")
    if colmap:
        write_colmap_capture(capture, out / "sparse" / "0", points_xyz=xyz, points_rgb=rgb)
    write_ground_truth_json(out, {
        "scene": scene, "texture": texture, "trajectory": trajectory, "seed": seed, "views": views, "width": width, "height": height,
        "scale": scale, "metres_per_unit": 1.0 / scale,
        "units": "capture units = metres x scale (every length: poses, depth, mesh, points)",
        "depth_dir": "ground_truth/depth", "normals_dir": "ground_truth/normals", "mesh": "ground_truth/mesh.ply",
        "nominal_depth_range": [world.depth_range[0] * scale, world.depth_range[1] * scale],
        "measured_depth_range": [depth_min * scale, depth_max * scale],
        "sky": world.sky,
        "K": K.tolist(),
        "pose_noise": {"translation_std": pose_noise * scale, "rotation_std_rad": rotation_std,
                       "note": "noise is in the poses of transforms.json and sparse/0 only; depth, normals and "
                               "mesh are rendered from true_world_T_cam"},
        "true_world_T_cam": {stem: pose.tolist() for stem, pose in zip(stems, scaled_true)},
        "files": {"transforms.json": "nerfstudio capture (OpenGL c2w, no depth_file_path on purpose)",
                  "sparse/0": "COLMAP text model of the same cameras and points" if colmap else None,
                  "sparse_pc.ply": "SfM-like sparse points (true surface + noise + 2% outliers), capture units",
                  "ground_truth/mesh.ply": "scene mesh, capture units, world frame"},
    })
    capture.ground_truth = read_ground_truth(out)
    return SynthResult(root=out, capture=capture, render_seconds=render_seconds,
                       total_seconds=time.perf_counter() - start,
                       depth_range=(depth_min * scale, depth_max * scale), import_seconds=import_seconds)
