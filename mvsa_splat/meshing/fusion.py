"""Meshes from depth maps: TSDF fusion (the MVSAnywhere paper's meshing) and screened Poisson.

Input: a stream of views, each a `DepthView` (or a tuple ``(image, depth, K, world_T_cam)``):
``depth`` [H, W] float z-depth in capture units (0, negative or non-finite = invalid), ``K`` [3, 3]
at the depth map's resolution with pixel centres at +0.5, ``world_T_cam`` [4, 4] camera-to-world
in the OpenCV frame, ``image`` optional [h, w, 3] uint8 (resized to the depth's size). Views are
consumed one at a time, so memory does not grow with the number of views (TSDF).

Open3D conventions handled here: ``integrate`` takes the extrinsic ``cam_T_world`` (OpenCV frame)
and a ``PinholeCameraIntrinsic`` whose principal point refers to integer pixel centres, so
``cx_o3d = cx - 0.5``; depth is passed in capture units (``depth_scale = 1``) and cut at
``depth_trunc = max_depth``. Open3D is pinned to 0.19.0 (0.20.0's ScalableTSDFVolume returns empty
meshes).

Scale-free defaults (`fusion_params`): the paper fuses with 4 cm voxels, a truncation of 3 voxels
and a 3.5 m maximum depth at metric scale. With a known ``metres_per_unit`` these are converted to
capture units; otherwise they are derived from the median valid depth ``m`` of the first views:
voxel = m / 50, max depth = 1.75 m (the paper's values for ScanNet's typical 2 m median depth), so
scaling a scene by s scales every default by s. `mvsa_splat mesh` takes these statistics from
the filtered, confident surface of all views instead (`mvsa_splat.meshing.consistency`), with the
max depth at 1.2 x its 98 % depth quantile.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

from mvsa.atomic_io import atomic_path, atomic_write_json
from mvsa.camera import intrinsics_half_to_opencv, pixel_centre, rays_through, resize_intrinsics

PAPER_VOXEL_M = 0.04
PAPER_MAX_DEPTH_M = 3.5
TRUNC_VOXELS = 3.0
MEDIAN_DEPTH_PER_VOXEL = 50.0
MAX_DEPTH_PER_MEDIAN = 1.75
MAX_DEPTH_PER_FAR = 1.2
"""Max depth over the far (98 %) quantile of the surface depths: the last 2 % of the surface is fused too."""
PEEK_VIEWS = 5


class FusionError(ValueError):
    """Fusion cannot produce a mesh from the given views (no views, no valid depth, empty result)."""


@dataclass
class DepthView:
    """One view to fuse (conventions in the module docstring)."""

    depth: np.ndarray
    """[H, W] z-depth, capture units; 0 / negative / non-finite = invalid."""
    K: np.ndarray
    """[3, 3] intrinsics at the depth's resolution, pixel centres at +0.5."""
    world_T_cam: np.ndarray
    """[4, 4] camera-to-world, OpenCV camera frame."""
    image: np.ndarray | None = None
    """Optional [h, w, 3] uint8 colours (resized to the depth's size)."""
    name: str = ""
    """For messages."""
    confidence: np.ndarray | None = None
    """Optional [H, W] confidence in [0, 1] of the depth (precomputed maps)."""


@dataclass
class FusionParams:
    voxel_size: float
    sdf_trunc: float
    max_depth: float
    how: str
    """Where the values came from (given / metres_per_unit / median depth)."""


def as_view(item: DepthView | tuple, index: int = 0) -> DepthView:
    if isinstance(item, DepthView):
        return item
    if isinstance(item, tuple) and len(item) == 4:
        image, depth, K, world_T_cam = item
        return DepthView(np.asarray(depth), np.asarray(K), np.asarray(world_T_cam), image, f"view {index}")
    raise TypeError(f"view {index}: expected a DepthView or a tuple (image, depth, K, world_T_cam), got {type(item).__name__}")


def clean_depth(depth: np.ndarray, max_depth: float | None = None) -> np.ndarray:
    """float32 depth with every invalid value (non-finite, <= 0, > max_depth) set to 0."""
    depth = np.asarray(depth, dtype=np.float32)
    bad = ~np.isfinite(depth) | (depth <= 0)
    if max_depth is not None:
        bad |= depth > max_depth
    return np.where(bad, np.float32(0.0), depth)


def fusion_params(
    voxel_size: float | None = None,
    sdf_trunc: float | None = None,
    max_depth: float | None = None,
    metres_per_unit: float | None = None,
    median_depth: float | None = None,
    far_depth: float | None = None,
) -> FusionParams:
    """Fill in the parameters not given (see the module docstring for the rules); with ``far_depth``
    (a high quantile of the surface depths) the default max depth is MAX_DEPTH_PER_FAR x far_depth
    instead of MAX_DEPTH_PER_MEDIAN x median_depth."""
    if voxel_size is not None and max_depth is not None:
        how = "given"
        voxel, far = voxel_size, max_depth
    elif metres_per_unit is not None:
        how = f"paper values at {metres_per_unit:g} m per unit"
        voxel = voxel_size if voxel_size is not None else PAPER_VOXEL_M / metres_per_unit
        far = max_depth if max_depth is not None else PAPER_MAX_DEPTH_M / metres_per_unit
    elif median_depth is not None and np.isfinite(median_depth) and median_depth > 0:
        how = f"median depth {median_depth:.4g}"
        voxel = voxel_size if voxel_size is not None else median_depth / MEDIAN_DEPTH_PER_VOXEL
        if far_depth is not None and np.isfinite(far_depth) and far_depth > 0:
            how += f", far depth {far_depth:.4g}"
            far = max_depth if max_depth is not None else MAX_DEPTH_PER_FAR * far_depth
        else:
            far = max_depth if max_depth is not None else MAX_DEPTH_PER_MEDIAN * median_depth
    else:
        raise FusionError("cannot choose fusion parameters: no valid depth and no voxel size / max depth / metres per unit")
    trunc = sdf_trunc if sdf_trunc is not None else TRUNC_VOXELS * voxel
    if voxel <= 0 or trunc <= 0 or far <= 0:
        raise FusionError(f"fusion parameters must be positive: voxel {voxel}, sdf_trunc {trunc}, max_depth {far}")
    return FusionParams(float(voxel), float(trunc), float(far), how)


def _peek(views: Iterable, count: int) -> tuple[list[DepthView], Iterator[DepthView]]:
    iterator = (as_view(v, i) for i, v in enumerate(views))
    head = list(itertools.islice(iterator, count))
    return head, itertools.chain(head, iterator)


def median_valid_depth(views: Iterable[DepthView]) -> float:
    values = [clean_depth(v.depth) for v in views]
    valid = np.concatenate([d[d > 0] for d in values]) if values else np.zeros(0)
    return float(np.median(valid)) if len(valid) else float("nan")


def resolve_params(
    views: Iterable,
    voxel_size: float | None,
    sdf_trunc: float | None,
    max_depth: float | None,
    metres_per_unit: float | None,
    log: Callable[[str], None] | None = print,
) -> tuple[FusionParams, Iterator[DepthView]]:
    """Choose the parameters (peeking at the first views if needed); returns them and the full stream."""
    head, stream = _peek(views, PEEK_VIEWS)
    if not head:
        raise FusionError("no views to fuse")
    need_depth = metres_per_unit is None and (voxel_size is None or max_depth is None)
    median = median_valid_depth(head) if need_depth else None
    params = fusion_params(voxel_size, sdf_trunc, max_depth, metres_per_unit, median)
    if log is not None:
        log(f"fusion: voxel {params.voxel_size:.4g}, sdf_trunc {params.sdf_trunc:.4g}, max depth {params.max_depth:.4g} "
            f"(capture units; {params.how})")
    return params, stream


def o3d_intrinsic(K: np.ndarray, width: int, height: int) -> o3d.camera.PinholeCameraIntrinsic:
    """Open3D intrinsics from a +0.5-convention K: Open3D's pixel centres are integers."""
    K = np.asarray(K, dtype=np.float64)
    if abs(K[0, 1]) > 1e-9 * max(abs(K[0, 0]), 1.0):
        raise FusionError("intrinsics with skew are not supported by Open3D's TSDF integration")
    K_o3d = intrinsics_half_to_opencv(K)
    return o3d.camera.PinholeCameraIntrinsic(int(width), int(height), K_o3d[0, 0], K_o3d[1, 1], K_o3d[0, 2], K_o3d[1, 2])


def _colour_for(view: DepthView, height: int, width: int) -> np.ndarray:
    if view.image is None:
        return np.full((height, width, 3), 178, np.uint8)  # light grey
    image = np.asarray(view.image)
    if image.ndim != 3 or image.shape[2] < 3:
        raise FusionError(f"{view.name}: image must be [H, W, 3], got {image.shape}")
    image = image[..., :3]
    if image.dtype != np.uint8:
        image = (np.clip(image.astype(np.float32), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if image.shape[:2] != (height, width):
        import cv2

        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(image)


def remove_small_clusters(
    mesh: o3d.geometry.TriangleMesh, min_fraction: float, min_triangles: int = 0
) -> o3d.geometry.TriangleMesh:
    """Drop connected pieces holding fewer than ``min_fraction`` of all triangles or fewer than
    ``min_triangles`` triangles (in place)."""
    if (min_fraction <= 0 and min_triangles <= 0) or len(mesh.triangles) == 0:
        return mesh
    cluster_of, cluster_sizes, _ = mesh.cluster_connected_triangles()
    cluster_of, cluster_sizes = np.asarray(cluster_of), np.asarray(cluster_sizes)
    small = cluster_sizes[cluster_of] < max(min_fraction * len(cluster_of), float(min_triangles))
    mesh.remove_triangles_by_mask(small)
    mesh.remove_unreferenced_vertices()
    return mesh


def fuse_depths_tsdf(
    views: Iterable[DepthView | tuple],
    voxel_size: float | None = None,
    sdf_trunc: float | None = None,
    max_depth: float | None = None,
    metres_per_unit: float | None = None,
    min_cluster_fraction: float = 0.002,
    min_cluster_triangles: int = 0,
    progress: Callable[[int], None] | None = None,
    log: Callable[[str], None] | None = print,
) -> o3d.geometry.TriangleMesh:
    """TSDF-fuse depth maps (Open3D ScalableTSDFVolume) into a triangle mesh in the poses' frame.

    Parameters left as None get the scale-free defaults of `fusion_params`. Connected pieces with
    fewer than ``min_cluster_fraction`` of the triangles (or than ``min_cluster_triangles``) are
    removed. ``progress(i)`` is called after each view. Vertex colours come from the images (light grey when none are given).
    """
    params, stream = resolve_params(views, voxel_size, sdf_trunc, max_depth, metres_per_unit, log)
    volume = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=params.voxel_size,
        sdf_trunc=params.sdf_trunc,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8,
    )
    fused = 0
    for i, view in enumerate(stream):
        depth = clean_depth(view.depth, params.max_depth)
        height, width = depth.shape
        if depth.any():
            rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
                o3d.geometry.Image(_colour_for(view, height, width)),
                o3d.geometry.Image(depth),
                depth_scale=1.0,
                depth_trunc=params.max_depth,
                convert_rgb_to_intensity=False,
            )
            extrinsic = np.linalg.inv(np.asarray(view.world_T_cam, dtype=np.float64))  # cam_T_world
            volume.integrate(rgbd, o3d_intrinsic(view.K, width, height), extrinsic)
            fused += 1
        if progress is not None:
            progress(i)
    if fused == 0:
        raise FusionError(f"no view has valid depth below max depth {params.max_depth:.4g}; check the depth units")
    mesh = volume.extract_triangle_mesh()
    remove_small_clusters(mesh, min_cluster_fraction, min_cluster_triangles)
    if len(mesh.triangles) == 0:
        raise FusionError(
            f"TSDF fusion produced an empty mesh (voxel {params.voxel_size:.4g}, max depth {params.max_depth:.4g}); "
            "check depth units and poses, and that open3d is 0.19.0"
        )
    mesh.compute_vertex_normals()
    return mesh


def view_points(view: DepthView, max_depth: float, max_points: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """World points [n, 3], normals [n, 3] (facing the camera) and colours [n, 3] of one depth map."""
    import torch

    from mvsa.geometry import normals_from_depth

    depth = clean_depth(view.depth, max_depth)
    K = np.asarray(view.K, dtype=np.float64)
    normals = normals_from_depth(torch.from_numpy(depth), torch.from_numpy(K).float()).permute(1, 2, 0).numpy()  # [H, W, 3]
    v, u = np.nonzero((depth > 0) & (np.abs(normals).sum(axis=2) > 0))
    if len(v) > max_points:
        keep = rng.choice(len(v), max_points, replace=False)
        v, u = v[keep], u[keep]
    z = depth[v, u].astype(np.float64)
    rays = rays_through(pixel_centre(u, v), K)  # [n, 3], z = 1
    pose = np.asarray(view.world_T_cam, dtype=np.float64)
    points = (rays * z[:, None]) @ pose[:3, :3].T + pose[:3, 3]
    world_normals = normals[v, u].astype(np.float64) @ pose[:3, :3].T
    height, width = depth.shape
    colours = _colour_for(view, height, width)[v, u].astype(np.float64) / 255.0
    return points, world_normals, colours


def poisson_from_depths(
    views: Iterable[DepthView | tuple],
    voxel_size: float | None = None,
    max_depth: float | None = None,
    metres_per_unit: float | None = None,
    octree_depth: int | None = None,
    density_quantile: float = 0.02,
    trim_distance: float | None = None,
    max_points_per_view: int = 50_000,
    max_points: int = 4_000_000,
    min_cluster_fraction: float = 0.002,
    min_cluster_triangles: int = 0,
    seed: int = 0,
    threads: int = 1,
    progress: Callable[[int], None] | None = None,
    log: Callable[[str], None] | None = print,
) -> o3d.geometry.TriangleMesh:
    """Screened Poisson surface from back-projected depth points with depth-derived normals.

    Points are voxel-downsampled at ``voxel_size`` (whenever more than ``max_points`` accumulate and at
    the end), so memory stays bounded. The octree depth defaults to the one whose cells match the
    voxel over the points' extent. Vertices whose Poisson density is below the ``density_quantile``
    quantile, or farther than ``trim_distance`` (default 2 voxels) from every input point, are removed.
    ``threads`` is Open3D's Poisson thread count (default 1: its threads spin badly on a shared CPU).
    """
    from scipy.spatial import cKDTree

    params, stream = resolve_params(views, voxel_size, None, max_depth, metres_per_unit, log)
    rng = np.random.default_rng(seed)
    cloud = o3d.geometry.PointCloud()
    for i, view in enumerate(stream):
        points, normals, colours = view_points(view, params.max_depth, max_points_per_view, rng)
        part = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        part.normals = o3d.utility.Vector3dVector(normals)
        part.colors = o3d.utility.Vector3dVector(colours)
        cloud += part
        if len(cloud.points) > max_points:
            cloud = cloud.voxel_down_sample(params.voxel_size)
        if progress is not None:
            progress(i)
    cloud = cloud.voxel_down_sample(params.voxel_size)
    if len(cloud.points) < 10:
        raise FusionError(f"too few valid depth points ({len(cloud.points)}) for Poisson; check the depth units and max depth")
    cloud.normalize_normals()
    points = np.asarray(cloud.points)
    if octree_depth is None:
        extent = float((points.max(axis=0) - points.min(axis=0)).max())
        octree_depth = int(np.clip(np.ceil(np.log2(max(extent / params.voxel_size, 2.0))), 5, 11))
    mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        cloud, depth=octree_depth, n_threads=threads
    )
    densities = np.asarray(densities)
    drop = densities < np.quantile(densities, density_quantile)
    trim = 2.0 * params.voxel_size if trim_distance is None else trim_distance
    distance, _ = cKDTree(points).query(np.asarray(mesh.vertices), k=1)
    mesh.remove_vertices_by_mask(drop | (distance > trim))
    remove_small_clusters(mesh, min_cluster_fraction, min_cluster_triangles)
    if len(mesh.triangles) == 0:
        raise FusionError("Poisson reconstruction produced an empty mesh after trimming")
    mesh.compute_vertex_normals()
    if log is not None:
        log(f"poisson: octree depth {octree_depth}, {len(points)} points, {len(mesh.triangles)} triangles")
    return mesh


def write_mesh(mesh: o3d.geometry.TriangleMesh, path: str | Path, metadata: dict | None = None) -> Path:
    """Write a mesh atomically (temp + rename); ``metadata`` goes to ``<path>.json`` beside it."""
    path = Path(path)
    with atomic_path(path) as tmp:  # open3d picks the format from the temporary's suffix
        if not o3d.io.write_triangle_mesh(str(tmp), mesh):
            raise OSError(f"{path}: could not write the mesh (unsupported extension {path.suffix!r}?)")
    if metadata is not None:
        atomic_write_json(path.with_name(path.name + ".json"), metadata, indent=2, default=str)
    return path


def params_dict(params: FusionParams) -> dict:
    return asdict(params)


def same_aspect(map_hw: tuple[int, ...], image_hw: tuple[int, int]) -> bool:
    """Whether a map of (h, w) can be a resized image of (H, W): the aspect ratios agree to within the
    one-pixel rounding a resize to a multiple of the network's stride can cause."""
    (h, w), (H, W) = map_hw[:2], image_hw
    return abs(h * W - w * H) <= max(H, W)


def iter_precomputed_views(
    capture,
    mvsa_dir: str | Path | None = None,
    with_images: bool = True,
    min_confidence: float = 0.0,
    every: int = 1,
) -> Iterator[DepthView]:
    """Views of ``mvsa_splat precompute`` output: ``MVSA_DIR/depth/<stem>.npy`` per frame of a capture.

    ``capture`` is a `Capture` or a path ``load_capture`` reads; ``mvsa_dir`` defaults to
    ``CAPTURE/mvsa``. The depth maps refer to the undistorted pinhole camera (``undistorted_K``),
    rescaled to the depth's resolution. Pixels with confidence below ``min_confidence`` are dropped
    (when confidence maps exist); the confidence map, when there is one, rides along in the view. Frames without a depth file are skipped; none at all is an error.
    Every ``every``-th frame is used.
    """
    import cv2

    from mvsa_splat.captures import load_capture
    from mvsa_splat.captures.undistort import undistort_frame, undistorted_K
    from mvsa_splat.precompute.maps_folder import MapsFolder

    if not hasattr(capture, "frames"):
        capture = load_capture(Path(capture))
    if int(every) < 1:
        raise FusionError(f"every={every}: the frame stride must be >= 1 (every:K with K >= 1)")
    maps = MapsFolder(Path(mvsa_dir)) if mvsa_dir is not None else MapsFolder.of_capture(capture.root)
    if not maps.has_depth_folder():
        raise FusionError(f"{maps.root / 'depth'}: no precomputed depths; run `mvsa_splat precompute --data {capture.root}` first")
    found = 0
    for frame in capture.frames[:: int(every)]:
        if not maps.has("depth", frame.stem):
            continue
        depth = maps.load_depth(frame.stem)  # [H, W]
        if not same_aspect(depth.shape, (frame.height, frame.width)):
            raise FusionError(
                f"{maps.path('depth', frame.stem)}: depth is {depth.shape[1]}x{depth.shape[0]} but the image "
                f"{frame.image_path.name} is {frame.width}x{frame.height} (another aspect ratio), so it is not this "
                f"frame's map; rerun `mvsa_splat precompute --data {capture.root}` (it redoes maps that do not fit)")
        confidence = maps.load_confidence(frame.stem, depth.shape)  # [H, W] or None
        if confidence is not None and min_confidence > 0:
            depth = np.where(confidence >= min_confidence, depth, 0.0).astype(np.float32)
        image = None
        if with_images:
            bgr = cv2.imread(str(frame.image_path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise FusionError(f"{frame.image_path}: cannot read the image")
            image, _ = undistort_frame(frame, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        K = resize_intrinsics(undistorted_K(frame), (frame.height, frame.width), depth.shape)
        found += 1
        yield DepthView(depth, K, frame.world_T_cam, image, frame.stem, confidence)
    if found == 0:
        raise FusionError(f"{maps.root / 'depth'}: no depth file matches a frame of the capture {capture.root}")
