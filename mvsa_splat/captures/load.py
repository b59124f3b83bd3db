"""`load_capture`: one entry point for every capture layout we read."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from .capture import Capture, CaptureFileNotFoundError
from .colmap_reader import MODEL_DIRS, find_colmap_model, read_colmap
from .nerfstudio_reader import read_nerfstudio


def load_capture(
    path: str | Path,
    format: Literal["auto", "nerfstudio", "colmap"] = "auto",
    check_images: bool = True,
) -> Capture:
    """Read a capture into a `Capture` (OpenCV world_T_cam, K with +0.5 pixel centres).

    `path` is a transforms.json file, a directory holding transforms.json (nerfstudio; preferred when
    both exist, as ns-train uses it), or a directory with a COLMAP model in sparse/0, sparse/ or
    colmap/sparse/0 and images/ beside it (or the model directory itself). `format` forces one reader.
    `check_images` checks that every image exists and has the size the capture file states.
    """
    path = Path(path).expanduser()
    if not path.exists():
        raise CaptureFileNotFoundError(f"{path} does not exist; pass a capture directory or a transforms.json")
    if format == "nerfstudio" or (format == "auto" and (path.suffix == ".json" or (path / "transforms.json").is_file())):
        return read_nerfstudio(path, check_images=check_images)
    if format == "colmap" or find_colmap_model(path) is not None:
        return read_colmap(path, check_images=check_images)
    raise CaptureFileNotFoundError(
        f"no capture found at {path}: expected transforms.json or a COLMAP model in {', '.join(MODEL_DIRS)} "
        "(run ns-process-data or mvsa_splat synth to make one)"
    )
