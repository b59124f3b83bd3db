"""`mvsa_splat synth OUT ...`: render a synthetic capture with ground truth depth, normals and mesh."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Optional

import tyro


@dataclass
class SynthConfig:
    """Render a synthetic capture that `ns-train splatfacto --data OUT` can train on, plus ground truth."""

    out: Annotated[tyro.conf.Positional[Path], tyro.conf.arg(metavar="OUT")]
    """Output capture directory."""
    scene: Literal["room", "objects", "outdoor"] = "room"
    """room: indoor box with furniture (depth 0.5-6); objects: objects on a table (0.3-2); outdoor: street (2-200, sky)."""
    texture: Literal["full", "low", "none"] = "full"
    """full: textured surfaces; low: faint texture with shading from a point light; none: uniform albedo per
    material with Lambertian shading only (as CAD renders). Ground truth is the same for all three."""
    views: int = 40
    """Number of images."""
    width: int = 640
    """Image width in pixels."""
    height: int = 480
    """Image height in pixels."""
    trajectory: Optional[Literal["walk", "orbit"]] = None
    """Camera path; default: walk for room and outdoor, orbit for objects."""
    scale: float = 1.0
    """Multiplies every length written (poses, depths, mesh, points), like COLMAP's arbitrary scale."""
    pose_noise: float = 0.0
    """Std of the translation noise (scene units before --scale) added to the written poses; rotation std is
    pose_noise / typical scene depth radians. Rendering and ground truth use the true poses."""
    seed: int = 0
    """Seed of the layout jitter, trajectory phase, sparse points and pose noise."""
    points: int = 4000
    """Number of SfM-like points in sparse_pc.ply."""
    hfov_deg: float = 65.0
    """Horizontal field of view in degrees."""
    colmap: bool = True
    """Also write the cameras as a COLMAP text model in OUT/sparse/0."""
    overwrite: bool = False
    """Write into OUT even if it already holds a capture."""


def main(argv: list[str] | None = None, prog: str = "mvsa_splat synth") -> None:
    config = tyro.cli(SynthConfig, args=argv, prog=prog)
    from mvsa_splat.captures import CaptureError

    from .synth import synthesize_capture

    try:
        result = _synthesize(synthesize_capture, config)
    except (CaptureError, ValueError, OSError) as err:  # bad options, an existing OUT, an unwritable folder
        print(f"{prog}: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    _report(result, config)


def _synthesize(synthesize_capture, config: SynthConfig):
    return synthesize_capture(
        config.out, scene=config.scene, views=config.views, width=config.width, height=config.height,
        trajectory=config.trajectory, scale=config.scale, pose_noise=config.pose_noise, seed=config.seed,
        points=config.points, hfov_deg=config.hfov_deg, colmap=config.colmap, overwrite=config.overwrite,
        texture=config.texture,
    )


def _report(result, config: SynthConfig) -> None:
    lo, hi = result.depth_range
    print(
        f"wrote {len(result.capture)} views {config.width}x{config.height} of '{config.scene}' "
        f"(texture {config.texture}) to {result.root}: "
        f"render {result.render_seconds:.1f} s, total {result.total_seconds:.1f} s "
        f"({result.total_seconds / len(result.capture) * 1000:.0f} ms/view; + {result.import_seconds:.1f} s imports); "
        f"true depth {lo:.3g}-{hi:.3g} units"
    )


if __name__ == "__main__":
    main()
