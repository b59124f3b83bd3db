"""`mvsa_splat mesh`: a mesh from a trained Splatfacto-family model, or from precomputed MVSA depths.

From a model (``--load-config outputs/.../config.yml``): every selected training view is rendered
(colour + expected depth, masked where the accumulated alpha is low), the cameras and depths are
taken back from nerfstudio's dataparser frame (OpenGL camera, transformed and scaled poses) to the
capture's own frame and units (OpenCV camera, world_T_cam), and the views are fused one at a time
with `mvsa_splat.meshing.fusion` (TSDF or Poisson). The mesh is therefore in the capture's original units
and frame, and the sidecar ``<mesh>.json`` records what was undone.

From depths (``--from-depths CAPTURE/mvsa``): the precomputed MVSA depth maps are fused directly,
the paper's own meshing (TSDF, 4 cm voxels, 3.5 m max depth at metric scale, scaled otherwise).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

from mvsa.camera import flip_opencv_opengl
from mvsa_splat.captures.dataparser import dataparser_map
from mvsa_splat.captures.selection import parse_every
from mvsa_splat.meshing.fusion import DepthView, fuse_depths_tsdf, params_dict, poisson_from_depths, resolve_params, write_mesh
from mvsa_splat.precompute.maps_folder import MapsFolder


class MeshError(ValueError):
    """The inputs of `mvsa_splat mesh` are unusable (named file, and what to do)."""


@dataclass
class MeshConfig:
    """Extract a mesh from a trained Splatfacto-family model or from precomputed MVSA depths."""

    load_config: Path | None = None
    """config.yml of a trained run (outputs/<exp>/<method>/<timestamp>/config.yml)."""
    from_depths: Path | None = None
    """A `mvsa_splat precompute` output folder (CAPTURE/mvsa): fuse its depths directly instead."""
    method: Literal["tsdf", "poisson"] = "tsdf"
    """TSDF fusion (Open3D ScalableTSDFVolume) or screened Poisson on back-projected depth points."""
    voxel_size: float | None = None
    """Voxel size in capture units (default: 4 cm at metric scale, else median depth / 50)."""
    sdf_trunc: float | None = None
    """TSDF truncation in capture units (default: 3 voxels)."""
    max_depth: float | None = None
    """Depths beyond this (capture units) are ignored (default: 3.5 m at metric scale, else 1.75 x median depth)."""
    views: str = "every:1"
    """Which training views to use: ``every:K`` (every K-th view) or ``all``."""
    min_alpha: float = 0.5
    """Rendered pixels whose accumulated opacity is below this carry no depth."""
    min_confidence: float = 0.0
    """With --from-depths: drop pixels whose MVSA confidence is below this."""
    metres_per_unit: float | None = None
    """Metres per capture unit, for the paper's metric defaults (default: what the capture says, if anything)."""
    output: Path | None = None
    """Where to write the mesh (.ply). Default: beside the config (mesh_<method>.ply) or in the depths folder."""


def views_stride(views: str) -> int:
    """``--views``: ``every:K`` -> K, ``all`` -> 1."""
    stride = parse_every(views, "--views", MeshError)
    if stride is None:
        raise MeshError(f"--views {views!r}: expected 'all' or 'every:K' with K >= 1")
    return stride


def capture_from_ns(
    c2w_ns_opengl: np.ndarray,  # [3 or 4, 4] nerfstudio camera_to_worlds (OpenGL, dataparser frame)
    dataparser_transform: np.ndarray,  # [3, 4] or [4, 4]
    dataparser_scale: float,
) -> np.ndarray:
    """world_T_cam (OpenCV, capture frame) of a nerfstudio camera.

    nerfstudio's dataparser maps capture points as ``p_ns = s * (R p + t)`` (``transform = [R | t]``,
    ``s``: :func:`~mvsa_splat.captures.dataparser.dataparser_map`), so ``p = R^-1 (p_ns / s - t)``;
    the rotation of a camera is left-multiplied by ``R``.
    """
    transform = np.eye(4)
    transform[:3, :] = np.asarray(dataparser_transform, dtype=np.float64)[:3, :]
    c2w = np.eye(4)
    c2w[:3, :] = np.asarray(c2w_ns_opengl, dtype=np.float64)[:3, :]
    c2w[:3, 3] /= float(dataparser_scale)
    c2w_capture_opengl = np.linalg.inv(transform) @ c2w
    return flip_opencv_opengl(c2w_capture_opengl)


def _numpy_checkpoint_globals() -> list:
    dtypes = [getattr(np.dtypes, name) for name in dir(np.dtypes) if name.endswith("DType")]
    return [np.core.multiarray.scalar, np.dtype, *dtypes]


def _rendered_views(config_path: Path, every: int, min_alpha: float, info: dict) -> Iterator[DepthView]:
    """Render the training views of a trained model, as views in the capture's frame and units."""
    import torch
    from nerfstudio.utils.eval_utils import eval_setup
    from rich.progress import track

    if not config_path.is_file():
        raise MeshError(f"{config_path}: no such config; pass the config.yml that ns-train wrote")
    try:
        # nerfstudio checkpoints hold numpy scalars, which torch>=2.6's weights-only loading refuses;
        # allow exactly those (still no arbitrary code) instead of weights_only=False.
        with torch.serialization.safe_globals(_numpy_checkpoint_globals()):
            _, pipeline, checkpoint, step = eval_setup(config_path, test_mode="inference")
    except KeyError as err:
        raise MeshError(f"{config_path}: unknown method {err}; is the mvsa-splat plugin installed (pip install -e .)?") from err
    from mvsa_splat.captures import load_capture

    outputs = pipeline.datamanager.train_dataparser_outputs
    capture = load_capture(Path(pipeline.datamanager.config.dataparser.data), check_images=False)
    transform, scale = dataparser_map(capture, outputs)
    info.update(
        checkpoint=str(checkpoint), step=int(step), dataparser_transform=transform.tolist(), dataparser_scale=scale,
        undone="poses mapped back with the inverse dataparser transform, depths divided by the dataparser scale",
    )
    cameras = outputs.cameras
    model = pipeline.model
    device = next(model.parameters()).device
    for index in track(range(0, len(cameras), every), description="rendering views"):
        camera = cameras[index : index + 1].to(device)
        with torch.no_grad():
            rendered = model.get_outputs_for_camera(camera)
        if rendered.get("depth") is None:
            raise MeshError(f"{config_path}: the model renders no depth; mesh extraction needs a Splatfacto-family model")
        depth = rendered["depth"][..., 0].float().cpu().numpy() / scale
        alpha = rendered["accumulation"][..., 0].float().cpu().numpy()
        depth = np.where(alpha >= min_alpha, depth, 0.0).astype(np.float32)
        image = (rendered["rgb"].clamp(0, 1).cpu().numpy() * 255).round().astype(np.uint8)
        K = camera.get_intrinsics_matrices()[0].cpu().numpy().astype(np.float64)  # +0.5 pixel centres
        world_T_cam = capture_from_ns(camera.camera_to_worlds[0].cpu().numpy(), transform, scale)
        yield DepthView(depth, K, world_T_cam, image, f"view {index}")


def _capture_of(mvsa_dir: Path):
    """The capture a precompute folder belongs to (recorded in its index, else the parent folder)."""
    from mvsa_splat.captures import load_capture

    index = MapsFolder(mvsa_dir).read_index() or {}
    recorded = index.get("capture")
    root = Path(recorded) if isinstance(recorded, str) and Path(recorded).exists() else mvsa_dir.parent
    return load_capture(root)


def _metres_per_unit_of_run(config_path: Path) -> float | None:
    """The capture's metres-per-unit, when the trained run's data folder says so."""
    import yaml

    try:
        config = yaml.load(config_path.read_text(), Loader=yaml.Loader)
        data = Path(config.pipeline.datamanager.data or config.data)
    except Exception:  # noqa: BLE001 - a best-effort default; the fusion falls back to depth statistics
        return None
    try:
        from mvsa_splat.captures import load_capture

        return load_capture(data).metres_per_unit
    except Exception:  # noqa: BLE001
        return None


def run(config: MeshConfig) -> Path:
    if (config.load_config is None) == (config.from_depths is None):
        raise MeshError("give exactly one of --load-config (a trained model) or --from-depths (CAPTURE/mvsa)")
    every = views_stride(config.views)
    info: dict = {"method": config.method, "units": "capture units", "frame": "capture world frame"}
    metres_per_unit = config.metres_per_unit
    if config.from_depths is not None:
        from mvsa_splat.meshing.fusion import iter_precomputed_views

        mvsa_dir = config.from_depths
        if not MapsFolder(mvsa_dir).has_depth_folder():
            raise MeshError(f"{mvsa_dir}: no depth/ folder; run `mvsa_splat precompute --data CAPTURE` and pass CAPTURE/mvsa")
        capture = _capture_of(mvsa_dir)
        metres_per_unit = metres_per_unit if metres_per_unit is not None else capture.metres_per_unit
        views = iter_precomputed_views(capture, mvsa_dir, min_confidence=config.min_confidence, every=every)
        info.update(source=f"precomputed depths {mvsa_dir}", capture=str(capture.root))
        output = config.output or mvsa_dir / f"mesh_{config.method}.ply"
    else:
        assert config.load_config is not None
        if metres_per_unit is None:
            metres_per_unit = _metres_per_unit_of_run(config.load_config)
        views = _rendered_views(config.load_config, every, config.min_alpha, info)
        info.update(source=f"trained model {config.load_config}", min_alpha=config.min_alpha)
        output = config.output or config.load_config.parent / f"mesh_{config.method}.ply"

    params, views = resolve_params(views, config.voxel_size, config.sdf_trunc, config.max_depth, metres_per_unit)
    if config.method == "tsdf":
        mesh = fuse_depths_tsdf(views, params.voxel_size, params.sdf_trunc, params.max_depth, log=None)
    else:
        mesh = poisson_from_depths(views, params.voxel_size, params.max_depth, log=None)
    info.update(params_dict(params), metres_per_unit=metres_per_unit, vertices=len(mesh.vertices), triangles=len(mesh.triangles))
    write_mesh(mesh, output, info)
    print(f"mesh: {len(mesh.triangles)} triangles -> {output} (capture units; settings in {output}.json)")
    return output


def main(argv: list[str] | None = None, prog: str = "mvsa_splat mesh") -> None:
    config = tyro.cli(MeshConfig, args=argv, prog=prog)
    try:
        run(config)
    except (MeshError, FileNotFoundError, ValueError) as err:
        raise SystemExit(f"mvsa_splat mesh: {err}") from None
