"""The Middlebury 2014 Motorcycle pair bundled with scikit-image, as a two-view capture with true depth.

`skimage.data.stereo_motorcycle()` ships offline (motorcycle_left.png, motorcycle_right.png,
motorcycle_disp.npz in skimage/data/) at 741x500, a 4x down-sampling of the benchmark images, with
left-image disparity (inf = no ground truth). Its docstring calibration: f = 994.978 px, principal
point (311.193, 254.877) px, doffs = 31.086 px (cx_right - cx_left), baseline 193.001 mm. Then

    depth_left = f * B / (d + doffs)      (metres; z along the optical axis)

Pixel convention: scikit-image divides the full-resolution calibration by 4. Reading Middlebury's
values as 0-based pixel coordinates (pixel centres at integers), the principal point of the
down-sampled image in our +0.5 convention is (c_full + 0.5) / 4 = c_skimage + 0.125. Disparity and
doffs are differences, unaffected. World frame = left camera (OpenCV); the right camera sits at
x = +B. Only the left view has true depth (scikit-image ships no right disparity).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mvsa.camera import intrinsics_opencv_to_half, resize_intrinsics

from ..capture import Capture, CaptureError, Frame, intrinsics_matrix

FOCAL_PX = 994.978
CX_PX, CY_PX = 311.193, 254.877
DOFFS_PX = 31.086
BASELINE_M = 0.193001
VERSION = 1


def load_motorcycle_arrays() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(left [H, W, 3] uint8, right [H, W, 3] uint8, disparity [H, W] float32, inf/nan = unknown)."""
    try:
        import skimage.data

        left, right, disparity = skimage.data.stereo_motorcycle()
    except Exception as err:  # noqa: BLE001 - a fetch error (no network) must become one clear line
        raise CaptureError(
            f"scikit-image's stereo_motorcycle data is not available offline ({type(err).__name__}: {err}); "
            "install a scikit-image that bundles skimage/data/motorcycle_*.png (>= 0.19) or put the files in its data dir"
        ) from err
    return np.asarray(left), np.asarray(right), np.asarray(disparity, dtype=np.float32)


def depth_from_disparity(disparity: np.ndarray) -> np.ndarray:
    """Left-view z-depth in metres from Middlebury disparity: f * B / (d + doffs); 0 where unknown."""
    disparity = np.asarray(disparity, dtype=np.float64)
    valid = np.isfinite(disparity) & (disparity + DOFFS_PX > 0)
    depth = np.zeros(disparity.shape, dtype=np.float64)
    depth[valid] = FOCAL_PX * BASELINE_M / (disparity[valid] + DOFFS_PX)
    return depth.astype(np.float32)


def motorcycle_intrinsics() -> tuple[np.ndarray, np.ndarray]:
    """(K_left, K_right) with +0.5 pixel centres (see the module docstring)."""
    # Middlebury's full-resolution calibration (integer pixel centres), then the 4x down-sampling
    K_full = intrinsics_matrix(4 * FOCAL_PX, 4 * FOCAL_PX, 4 * CX_PX, 4 * CY_PX)
    K_left = resize_intrinsics(intrinsics_opencv_to_half(K_full), (4, 4), (1, 1))  # cx = CX_PX + 0.125
    K_right = K_left.copy()
    K_right[0, 2] += DOFFS_PX  # doffs = cx_right - cx_left, a difference: no pixel-centre shift
    return K_left, K_right


def middlebury_motorcycle(cache_dir: str | Path, overwrite: bool = False) -> Capture:
    """Write the Motorcycle pair to `cache_dir` as a normal capture (transforms.json, images, true depth) and load it.

    Reuses an existing cache unless `overwrite`. Units: metres (metres_per_unit = 1).
    """
    import cv2

    from ..ground_truth import atomic_save_npy, read_ground_truth, write_ground_truth_json
    from ..load import load_capture
    from ..nerfstudio_reader import write_nerfstudio_capture

    root = Path(cache_dir)
    cached = read_ground_truth(root) if (root / "transforms.json").is_file() else None
    if cached is not None and cached.info.get("middlebury_version") == VERSION and not overwrite:
        return load_capture(root)
    left, right, disparity = load_motorcycle_arrays()
    height, width = left.shape[:2]
    K_left, K_right = motorcycle_intrinsics()
    right_pose = np.eye(4)
    right_pose[0, 3] = BASELINE_M
    (root / "images").mkdir(parents=True, exist_ok=True)
    frames = []
    for stem, image, K, pose in (("motorcycle_left", left, K_left, np.eye(4)), ("motorcycle_right", right, K_right, right_pose)):
        path = root / "images" / f"{stem}.png"
        tmp = path.with_name(f".{stem}.tmp.png")
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(image[..., ::-1])):
            raise CaptureError(f"could not write {path}; check that {root} is writable")
        tmp.replace(path)
        frames.append(Frame(image_path=path, K=K, width=width, height=height, world_T_cam=pose))
    atomic_save_npy(root / "ground_truth" / "depth" / "motorcycle_left.npy", depth_from_disparity(disparity))
    disparity_out = np.where(np.isfinite(disparity), disparity, 0.0).astype(np.float32)
    atomic_save_npy(root / "ground_truth" / "disparity" / "motorcycle_left.npy", disparity_out)
    capture = Capture(frames=frames, root=root, source="middlebury", metres_per_unit=1.0)
    write_nerfstudio_capture(capture)
    write_ground_truth_json(root, {
        "middlebury_version": VERSION,
        "source": "Middlebury 2014 Motorcycle via skimage.data.stereo_motorcycle (4x down-sampled)",
        "units": "metres", "metres_per_unit": 1.0, "scale": 1.0,
        "depth_dir": "ground_truth/depth", "disparity_dir": "ground_truth/disparity",
        "calibration": {"focal_px": FOCAL_PX, "cx_px": CX_PX, "cy_px": CY_PX, "doffs_px": DOFFS_PX,
                        "baseline_m": BASELINE_M, "depth": "f * baseline / (disparity + doffs)",
                        "pixel_centres": "K in transforms.json uses +0.5 centres: cx = cx_px + 0.125 (see module docstring)"},
        "disparity": "left view, pixels, 0 = unknown; right pixel of left (x, y) is (x - d, y)",
        "true_world_T_cam": {"motorcycle_left": np.eye(4).tolist(), "motorcycle_right": right_pose.tolist()},
    })
    return load_capture(root)
