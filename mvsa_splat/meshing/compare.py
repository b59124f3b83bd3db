"""`mvsa_splat compare`: how close reconstructed meshes are to a reference mesh.

Protocol (the ScanNet / TransformerFusion evaluation that MVSAnywhere reports: 200k points, 5 cm):

* Each mesh (the reference and every prediction) is sampled uniformly by area: ``samples`` points
  (default 200,000), each with the normal of the triangle it lies on. The sampling is seeded and
  uses the same seed for every mesh, so two identical meshes give identical samples.
* Nearest-neighbour distances between the two point sets, both ways (k-d trees):
  ``d_pred`` = for each prediction sample, the distance to the nearest reference sample;
  ``d_ref`` = for each reference sample, the distance to the nearest prediction sample.
* **accuracy** = mean(d_pred) (lower is better: is what was built where it should be?);
  **completion** = mean(d_ref) (lower is better: is everything that should be there built?);
  **chamfer** = (accuracy + completion) / 2;
  **precision** = fraction of d_pred < threshold; **recall** = fraction of d_ref < threshold;
  **fscore** = 2 * precision * recall / (precision + recall) (0 when both are 0);
  **normal_consistency** = mean over both directions of mean |cos| between a sample's normal and
  its nearest neighbour's normal (1 = parallel surfaces; the absolute value ignores orientation).
* All distances and the threshold are in **capture units** (the units of the reference mesh and
  the capture's poses). The default threshold 0.05 is 5 cm only for a metric capture; for another
  scale pass ``--threshold`` = 0.05 m / (metres per unit).
* ``--align icp`` first registers each prediction to the reference by point-to-point ICP of its
  samples to the reference samples (Open3D; rigid, no scale); the transform and fit are reported
  in ``settings.json``.
* ``--cull-to-views CAPTURE`` keeps only samples seen by at least one of the capture's cameras:
  in front of it, projecting inside its image, and not occluded by the reference mesh (a ray from
  the camera centre towards the sample must not hit the reference mesh more than ``cull_margin``
  before the sample), optionally only up to ``cull_max_depth``. Applied to reference and
  prediction samples alike, so that surfaces no camera saw count neither as incomplete nor as
  inaccurate.

Outputs in ``--report DIR``: ``metrics.json`` = ``{label: {accuracy, completion, chamfer,
precision, recall, fscore, normal_consistency}}`` (floats, capture units), ``settings.json`` (the
settings, units, per-mesh sample counts and alignments), ``report.md`` / ``report.html`` (see
``mvsa_splat.meshing.report``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import open3d as o3d

from mvsa.atomic_io import atomic_write_json
from mvsa_splat.meshing.metrics import (
    METRIC_NAMES,
    CullingError,
    MeshFileError,
    MeshMetrics,
    SurfaceSamples,
    compute_metrics,
    kd_tree,
    raycasting_scene,
    sample_mesh,
    triangle_areas,
    visible_mask,
)
from mvsa_splat.meshing.render import PinholeView

@dataclass
class MeshComparison:
    """One prediction against the reference: metrics, the distance arrays behind them, the mesh."""

    label: str
    path: Path
    metrics: MeshMetrics
    dist_pred_to_ref: np.ndarray  # [Np] float32
    dist_ref_to_pred: np.ndarray  # [Nr] float32
    mesh: o3d.geometry.TriangleMesh  # aligned when ICP was used
    alignment: dict | None = None


# ---------------------------------------------------------------------------------------- meshes


def check_ply(path: Path) -> None:
    """Parse the PLY with plyfile first: open3d's reader crashes the process (SIGSEGV) on some
    damaged headers (found by tests/test_fuzz_inputs.py) instead of reporting them."""
    from plyfile import PlyData

    try:
        ply = PlyData.read(str(path))
    except Exception as err:  # noqa: BLE001 - PlyParseError, ValueError, EOFError, ... on a damaged file
        raise MeshFileError(f"{path}: not a readable PLY file ({type(err).__name__}: {err}); export the mesh again") from None
    names = [element.name for element in ply.elements]
    if "vertex" not in names:
        raise MeshFileError(f"{path}: the PLY has no vertex element; export a triangle mesh")
    count = len(ply["vertex"].data)
    if "face" in names and len(ply["face"].data):
        faces = ply["face"].data
        key = next((n for n in ("vertex_indices", "vertex_index") if n in faces.dtype.names), None)
        indices = np.concatenate([np.asarray(f, dtype=np.int64).ravel() for f in faces[key]]) if key else np.zeros(0)
        if key is None or (indices.size and (indices.min() < 0 or indices.max() >= count)):
            raise MeshFileError(f"{path}: the faces refer to vertices the file does not have ({count} vertices); "
                                f"export the mesh again")


def load_mesh(path: str | Path) -> o3d.geometry.TriangleMesh:
    """Read a triangle mesh; a clear error naming the file when it is missing, unreadable or empty."""
    path = Path(path)
    if not path.is_file():
        raise MeshFileError(f"{path}: mesh file not found")
    if path.suffix.lower() == ".ply":
        check_ply(path)
    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        raise MeshFileError(
            f"{path}: no triangles (unreadable, empty or a point cloud); give a triangle mesh (.ply/.obj/.off/.stl)"
        )
    vertices = np.asarray(mesh.vertices)
    if not np.isfinite(vertices).all():
        raise MeshFileError(f"{path}: vertices contain NaN or inf")
    triangles = np.asarray(mesh.triangles)
    if triangles.min() < 0 or triangles.max() >= len(vertices):
        raise MeshFileError(f"{path}: faces refer to vertex {int(triangles.max())} but the file has {len(vertices)} "
                            f"vertices (a damaged or truncated file); export the mesh again")
    if triangle_areas(vertices, np.asarray(mesh.triangles)).sum() <= 0:
        raise MeshFileError(f"{path}: all triangles are degenerate (zero area)")
    return mesh


# ------------------------------------------------------------------------- alignment and culling


def icp_align(
    source: np.ndarray, target: np.ndarray, max_distance: float, max_points: int = 50_000, seed: int = 0
) -> tuple[np.ndarray, float, float]:
    """Rigid point-to-point ICP of ``source`` points onto ``target`` (Open3D).

    Returns (target_T_source [4, 4], fitness, inlier_rmse)."""
    rng = np.random.default_rng(seed)

    def cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
        if len(points) > max_points:
            points = points[rng.choice(len(points), max_points, replace=False)]
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))

    result = o3d.pipelines.registration.registration_icp(
        cloud(source),
        cloud(target),
        max_distance,
        np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=100),
    )
    return np.asarray(result.transformation).copy(), float(result.fitness), float(result.inlier_rmse)


def transform_samples(samples: SurfaceSamples, pose: np.ndarray) -> SurfaceSamples:
    return SurfaceSamples(samples.points @ pose[:3, :3].T + pose[:3, 3], samples.normals @ pose[:3, :3].T)


def views_from_capture(path: str | Path) -> list[PinholeView]:
    """The cameras of a capture (any layout ``mvsa_splat.captures.load_capture`` reads); distorted
    cameras are replaced by the pinhole camera of their undistorted images."""
    from mvsa_splat.captures import load_capture, undistorted_K

    capture = load_capture(Path(path), check_images=False)
    return [
        PinholeView(
            np.asarray(undistorted_K(f) if f.is_distorted else f.K, dtype=np.float64),
            np.asarray(f.world_T_cam, dtype=np.float64),
            int(f.width),
            int(f.height),
        )
        for f in capture.frames
    ]


def camera_up(views: Sequence[PinholeView]) -> np.ndarray:
    """The mean world 'up' of the cameras (OpenCV -y), snapped to a world axis within ~10 degrees;
    a good vertical for rendering."""
    up = -np.mean([v.world_T_cam[:3, 1] for v in views], axis=0)
    norm = np.linalg.norm(up)
    if norm < 1e-6:
        return np.array([0.0, 0.0, 1.0])
    up = up / norm
    axis = int(np.argmax(np.abs(up)))
    if abs(up[axis]) > 0.985:
        up = np.sign(up[axis]) * np.eye(3)[axis]
    return up


# -------------------------------------------------------------------------------------- pipeline


@dataclass
class CompareConfig:
    """Compare meshes with a reference mesh and write a report (metrics in capture units)."""

    reference: Path
    """Reference (ground-truth) mesh."""
    meshes: tuple[Path, ...]
    """Meshes to evaluate."""
    report: Path
    """Output folder for metrics.json, settings.json, report.md, report.html and pictures."""
    labels: tuple[str, ...] = ()
    """One label per mesh (default: the file names without extension)."""
    threshold: float = 0.05
    """Distance threshold of precision / recall / F-score, in capture units (0.05 = 5 cm at metric scale)."""
    samples: int = 200_000
    """Surface samples per mesh."""
    align: Literal["none", "icp"] = "none"
    """Register each mesh to the reference first (rigid point-to-point ICP)."""
    icp_max_distance: float | None = None
    """ICP correspondence distance in capture units (default 10 x threshold)."""
    cull_to_views: Path | None = None
    """Capture whose cameras define what counts: samples no camera saw are ignored."""
    cull_margin: float | None = None
    """Occlusion tolerance of the culling, capture units (default: the threshold)."""
    cull_max_depth: float | None = None
    """With --cull-to-views: a camera sees only up to this z-depth (capture units), e.g. the fusion's max depth."""
    seed: int = 0
    """Seed of the surface sampling (the same for every mesh)."""
    render: bool = True
    """Write error-coloured renderings (CPU ray casting)."""
    render_size: tuple[int, int] = (320, 240)
    """Width and height of each rendering."""
    up: tuple[float, float, float] | None = None
    """World up direction for the renderings (default: the cameras' mean up with --cull-to-views, else +z)."""


def default_labels(paths: Sequence[Path]) -> list[str]:
    labels: list[str] = []
    for p in paths:
        label, n = Path(p).stem, 2
        while label in labels:
            label, n = f"{Path(p).stem}-{n}", n + 1
        labels.append(label)
    return labels


def compare_meshes(config: CompareConfig, log=print) -> tuple[list[MeshComparison], dict]:
    """Run the comparison; returns the per-mesh results and the settings dict."""
    labels = list(config.labels) if config.labels else default_labels(config.meshes)
    if len(labels) != len(config.meshes):
        raise ValueError(f"--labels: got {len(labels)} labels for {len(config.meshes)} meshes; give one per mesh")
    if len(set(labels)) != len(labels):
        raise ValueError(f"--labels: labels must be unique, got {labels}")
    if config.threshold <= 0 or config.samples <= 0:
        raise ValueError("--threshold and --samples must be positive")
    margin = config.threshold if config.cull_margin is None else config.cull_margin
    reference = load_mesh(config.reference)
    meshes = [load_mesh(p) for p in config.meshes]  # fail early on a bad file
    ref_samples = sample_mesh(reference, config.samples, config.seed)
    views: list[PinholeView] = []
    ref_scene = None
    if config.cull_to_views is not None:
        views = views_from_capture(config.cull_to_views)
        ref_scene = raycasting_scene(reference)
        keep = visible_mask(ref_samples.points, views, ref_scene, margin, config.cull_max_depth)
        if not keep.any():
            raise CullingError(f"{config.reference}: no reference sample is seen by the cameras of {config.cull_to_views}")
        ref_samples = SurfaceSamples(ref_samples.points[keep], ref_samples.normals[keep])
        log(f"culling: {keep.mean():.1%} of the reference samples are seen by {len(views)} cameras")
    ref_tree = kd_tree(ref_samples.points)
    results, per_mesh = [], {}
    for label, path, mesh in zip(labels, config.meshes, meshes):
        start = time.perf_counter()
        samples = sample_mesh(mesh, config.samples, config.seed)
        alignment = None
        if config.align == "icp":
            max_distance = config.icp_max_distance or 10.0 * config.threshold
            pose, fitness, rmse = icp_align(samples.points, ref_samples.points, max_distance, seed=config.seed)
            samples = transform_samples(samples, pose)
            mesh = o3d.geometry.TriangleMesh(mesh).transform(pose)
            alignment = {"ref_T_mesh": pose.tolist(), "fitness": fitness, "inlier_rmse": rmse, "max_distance": max_distance}
        sampled = len(samples.points)
        if ref_scene is not None:
            keep = visible_mask(samples.points, views, ref_scene, margin, config.cull_max_depth)
            if not keep.any():
                raise CullingError(f"{path}: no sample of this mesh is seen by the cameras of {config.cull_to_views}")
            samples = SurfaceSamples(samples.points[keep], samples.normals[keep])
        metrics, d_pred, d_ref = compute_metrics(samples, ref_samples, config.threshold, ref_tree)
        results.append(MeshComparison(label, Path(path), metrics, d_pred, d_ref, mesh, alignment))
        per_mesh[label] = {"path": str(path), "samples": sampled, "samples_compared": len(samples.points), "alignment": alignment}
        log(f"{label}: F={metrics.fscore:.3f} chamfer={metrics.chamfer:.4g} ({time.perf_counter() - start:.1f} s)")
    up = config.up
    if up is None:
        up = tuple(camera_up(views)) if views else (0.0, 0.0, 1.0)
    settings = {
        "reference": str(config.reference),
        "threshold": config.threshold,
        "samples": config.samples,
        "seed": config.seed,
        "align": config.align,
        "cull_to_views": None if config.cull_to_views is None else str(config.cull_to_views),
        "cull_margin": margin if config.cull_to_views is not None else None,
        "cull_max_depth": config.cull_max_depth if config.cull_to_views is not None else None,
        "reference_samples_compared": len(ref_samples.points),
        "units": "capture units (those of the reference mesh and the capture poses)",
        "render_up": [float(x) for x in up],
        "meshes": per_mesh,
    }
    return results, settings


def metrics_dict(results: Sequence[MeshComparison]) -> dict[str, dict[str, float]]:
    return {r.label: {k: float(v) for k, v in asdict(r.metrics).items()} for r in results}


def write_json(path: Path, payload: dict) -> None:
    atomic_write_json(path, payload, indent=2)


def print_table(results: Sequence[MeshComparison], threshold: float) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"Mesh comparison (capture units, threshold {threshold:g})")
    table.add_column("mesh")
    for name in METRIC_NAMES:
        table.add_column(name.replace("_", " "), justify="right")
    for r in results:
        m = asdict(r.metrics)
        table.add_row(r.label, *[f"{m[name]:.4f}" for name in METRIC_NAMES])
    console = Console()
    if not console.is_terminal:  # a log file: do not squeeze the columns to 80 characters
        console = Console(width=140)
    console.print(table)


def check_report_folder(folder: Path) -> None:
    """--report names a folder that exists or can be made, and can be written to."""
    import tempfile

    from mvsa.atomic_io import describe_write_error

    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"--report {folder}: exists and is not a folder; pass a folder (it gets metrics.json, "
                         f"report.html, ...) or remove the file")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".write-check-"):
            pass
    except OSError as err:
        raise ValueError(f"--report {describe_write_error(folder, err)}") from None


def run(config: CompareConfig) -> dict[str, dict[str, float]]:
    """Compare, write the report folder, print the table; returns metrics.json's content."""
    from mvsa_splat.meshing import report

    check_report_folder(config.report)  # before the comparison, which can take minutes
    results, settings = compare_meshes(config)
    config.report.mkdir(parents=True, exist_ok=True)
    metrics = metrics_dict(results)
    write_json(config.report / "metrics.json", metrics)
    write_json(config.report / "settings.json", settings)
    renders = None
    if config.render:
        views = views_from_capture(config.cull_to_views) if config.cull_to_views is not None else None
        renders = report.write_renders(
            config.report, results, load_mesh(config.reference), settings, config.render_size, cull_views=views
        )
    report.write_report(config.report, results, settings, renders)
    print_table(results, config.threshold)
    print(f"report: {config.report / 'report.html'}")
    return metrics


def main(argv: list[str] | None = None, prog: str = "mvsa_splat compare") -> None:
    import tyro

    config = tyro.cli(CompareConfig, args=argv, prog=prog, description=__doc__.split("\n\n")[0])
    try:
        run(config)
    except (MeshFileError, CullingError, FileNotFoundError, ValueError, OSError) as error:
        raise SystemExit(f"{prog}: error: {error}") from None


if __name__ == "__main__":
    main()
