"""Capture readers: nerfstudio and COLMAP agree, conventions round-trip, nerfstudio parses our captures,
true depth is multi-view consistent, Middlebury depth follows its calibration, bad input gets one clear error."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from mvsa.camera import flip_opencv_opengl
from mvsa_splat.captures import (
    Capture,
    CaptureError,
    CaptureFileNotFoundError,
    Frame,
    load_capture,
    undistort_frame,
    undistorted_frame,
    write_colmap_capture,
    write_nerfstudio_capture,
)

VIEWS, WIDTH, HEIGHT = 8, 96, 72


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> Path:
    from mvsa_splat.captures.synthetic.synth import synthesize_capture

    root = tmp_path_factory.mktemp("room") / "capture"
    synthesize_capture(root, scene="room", views=VIEWS, width=WIDTH, height=HEIGHT, points=500, seed=1)
    return root


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    rotation = cv2.Rodrigues(rng.normal(0, 1.5, 3))[0]
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, rng.normal(0, 3, 3)
    return pose


def _tiny_capture(root: Path, frames: int = 2, size: tuple[int, int] = (8, 6)) -> Path:
    """Two small PNGs with a nerfstudio transforms.json (no rendering), for the bad-input tests."""
    rng = np.random.default_rng(0)
    (root / "images").mkdir(parents=True)
    out = []
    for index in range(frames):
        path = root / "images" / f"img_{index}.png"
        cv2.imwrite(str(path), rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))
        K = np.array([[10.0, 0, size[0] / 2], [0, 10.0, size[1] / 2], [0, 0, 1]])
        out.append(Frame(image_path=path, K=K, width=size[0], height=size[1], world_T_cam=_random_pose(rng)))
    write_nerfstudio_capture(Capture(frames=out, root=root))
    return root


# ----------------------------------------------------------------------------- conventions


def test_transforms_json_stores_opengl_poses_and_reads_back_opencv(tmp_path):
    rng = np.random.default_rng(5)
    root = _tiny_capture(tmp_path / "cap", frames=5)
    original = load_capture(root)
    poses = np.stack([_random_pose(rng) for _ in original.frames])
    original.frames = [f.replace(world_T_cam=pose) for f, pose in zip(original.frames, poses)]
    write_nerfstudio_capture(original)
    stored = np.array([f["transform_matrix"] for f in json.loads((root / "transforms.json").read_text())["frames"]])
    # OpenGL looks down -z with y up; OpenCV looks down +z with y down; same centre and x axis
    np.testing.assert_allclose(stored[:, :3, 2], -poses[:, :3, 2])
    np.testing.assert_allclose(stored[:, :3, 1], -poses[:, :3, 1])
    np.testing.assert_allclose(stored[:, :3, 0], poses[:, :3, 0])
    np.testing.assert_allclose(stored[:, :3, 3], poses[:, :3, 3])
    np.testing.assert_allclose(load_capture(root).world_T_cams(), poses, atol=1e-12)
    # a 3x4 transform_matrix (as nerfstudio's own camera_to_worlds) reads the same
    meta = json.loads((root / "transforms.json").read_text())
    for frame in meta["frames"]:
        frame["transform_matrix"] = frame["transform_matrix"][:3]
    (root / "transforms.json").write_text(json.dumps(meta))
    np.testing.assert_allclose(load_capture(root).world_T_cams(), poses, atol=1e-12)


def test_capture_frames_sizes_and_intrinsics(room):
    capture = load_capture(room)
    assert capture.stems == [f"frame_{i:05d}" for i in range(VIEWS)]
    assert capture.image_size == (WIDTH, HEIGHT)
    assert not capture.is_distorted
    np.testing.assert_allclose(capture.Ks()[0][:2, 2], [WIDTH / 2, HEIGHT / 2])  # +0.5 centres: exact middle


def test_distortion_order_is_nerfstudios():
    from nerfstudio.cameras.camera_utils import get_distortion_params

    from mvsa_splat.captures.nerfstudio_reader import _distortion

    values = {"k1": 0.1, "k2": -0.02, "k3": 0.003, "k4": -0.0004, "p1": 0.005, "p2": -0.006}
    np.testing.assert_allclose(_distortion(values, "x"), get_distortion_params(**values).numpy(), rtol=1e-6)


# ----------------------------------------------------------------------------- the two readers


def test_nerfstudio_and_colmap_readers_give_the_same_cameras(room):
    ns, colmap = load_capture(room), load_capture(room, format="colmap")
    assert (ns.source, colmap.source) == ("nerfstudio", "colmap")
    assert ns.stems == colmap.stems
    np.testing.assert_allclose(ns.world_T_cams(), colmap.world_T_cams(), atol=1e-6)
    np.testing.assert_allclose(ns.Ks(), colmap.Ks(), atol=1e-9)
    assert [f.camera_model for f in colmap.frames] == ["PINHOLE"] * VIEWS
    # the model directory itself and the binary format read the same
    binary_dir = write_colmap_capture(colmap, room / "sparse_bin" / "0", binary=True)
    np.testing.assert_allclose(load_capture(binary_dir).world_T_cams(), ns.world_T_cams(), atol=1e-6)


def test_ns_process_data_transforms_match_colmap_through_applied_transform(room, tmp_path):
    """nerfstudio's own colmap_to_json on our COLMAP model: poses = applied_transform @ COLMAP poses."""
    from nerfstudio.process_data.colmap_utils import colmap_to_json

    colmap = load_capture(room, format="colmap")
    model = write_colmap_capture(colmap, tmp_path / "colmap" / "sparse" / "0", binary=True,
                                 points_xyz=np.zeros((3, 3)) + np.arange(3)[:, None], points_rgb=None)
    (tmp_path / "images").symlink_to(room / "images")
    colmap_to_json(recon_dir=model, output_dir=tmp_path)
    ns = load_capture(tmp_path)
    assert ns.applied_transform is not None
    expected = ns.applied_transform @ colmap.world_T_cams()
    np.testing.assert_allclose(ns.world_T_cams(), expected, atol=1e-6)


def test_nerfstudio_dataparser_accepts_the_capture_as_we_read_it(room):
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    outputs = NerfstudioDataParserConfig(data=room, load_3D_points=True).setup().get_dataparser_outputs("train")
    capture = load_capture(room)
    by_name = {f.image_path.name: f for f in capture.frames}
    names = [Path(p).name for p in outputs.image_filenames]
    assert 0 < len(names) <= VIEWS and set(names) <= set(by_name)
    cameras = outputs.cameras
    assert float(cameras.fx[0]) == pytest.approx(capture.frames[0].K[0, 0], rel=1e-6)
    assert int(cameras.width[0]) == WIDTH and int(cameras.height[0]) == HEIGHT
    transform = outputs.dataparser_transform.numpy().astype(np.float64)  # [3, 4] saved -> dataparser frame
    scale = outputs.dataparser_scale
    for name, c2w in zip(names, cameras.camera_to_worlds.numpy()):
        ours = transform @ flip_opencv_opengl(by_name[name].world_T_cam)
        ours[:, 3] *= scale
        np.testing.assert_allclose(c2w, ours, atol=1e-4)
    assert len(outputs.metadata["points3D_xyz"]) == 500
    assert outputs.metadata["depth_filenames"] is None  # true depth is not nerfstudio sensor depth


def test_transforms_json_path_reads_like_its_directory(room):
    np.testing.assert_allclose(load_capture(room / "transforms.json").world_T_cams(), load_capture(room).world_T_cams())


@pytest.mark.parametrize("model,distortion", [
    ("OPENCV", [-0.12, 0.03, 0.0, 0.0, 0.001, -0.002]),
    ("OPENCV_FISHEYE", [0.04, -0.01, 0.002, -0.0005, 0.0, 0.0]),
])
def test_distorted_cameras_round_trip_through_both_formats(model, distortion, tmp_path):
    root = _tiny_capture(tmp_path / "cap")
    original = load_capture(root)
    original.frames = [f.replace(camera_model=model, distortion=np.array(distortion)) for f in original.frames]
    write_nerfstudio_capture(original)
    ns = load_capture(root)
    write_colmap_capture(ns, root / "sparse" / "0", binary=True)
    (root / "transforms.json").unlink()
    colmap = load_capture(root)
    for capture in (ns, colmap):
        assert [f.camera_model for f in capture.frames] == [model, model] and capture.is_distorted
        np.testing.assert_allclose(capture.frames[0].distortion, distortion, atol=1e-12)
        np.testing.assert_allclose(capture.world_T_cams(), original.world_T_cams(), atol=1e-6)
        np.testing.assert_allclose(capture.Ks(), original.Ks(), atol=1e-12)


# ----------------------------------------------------------------------------- ground truth


def _bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample [H, W] at continuous +0.5-convention coords; ok where all four neighbours are > 0."""
    xi, yi = x - 0.5, y - 0.5
    x0, y0 = np.floor(xi).astype(int), np.floor(yi).astype(int)
    h, w = image.shape
    inside = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < w) & (y0 + 1 < h)
    x0, y0, fx, fy = x0[inside], y0[inside], (xi - np.floor(xi))[inside], (yi - np.floor(yi))[inside]
    corners = np.stack([image[y0, x0], image[y0, x0 + 1], image[y0 + 1, x0], image[y0 + 1, x0 + 1]])
    value = (corners[0] * (1 - fx) + corners[1] * fx) * (1 - fy) + (corners[2] * (1 - fx) + corners[3] * fx) * fy
    ok = np.zeros(x.shape, bool)
    out = np.zeros(x.shape)
    ok[inside] = (corners > 0).all(axis=0)
    out[inside] = value
    return out, ok


def test_true_depth_reprojects_consistently_between_views(room):
    capture = load_capture(room)
    truth = capture.ground_truth
    errors = []
    for i, j in ((0, 1), (3, 4), (7, 0)):
        fi, fj = capture.frames[i], capture.frames[j]
        depth_i, depth_j = truth.load_depth(fi.stem), truth.load_depth(fj.stem)
        ys, xs = np.nonzero(depth_i > 0)
        pix = np.stack([xs + 0.5, ys + 0.5, np.ones_like(xs, dtype=float)], axis=1)
        cam_i = (pix @ np.linalg.inv(fi.K).T) * depth_i[ys, xs, None]
        world = cam_i @ fi.world_T_cam[:3, :3].T + fi.world_T_cam[:3, 3]
        cam_j = (world - fj.world_T_cam[:3, 3]) @ fj.world_T_cam[:3, :3]
        uvw = cam_j @ fj.K.T
        x, y = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        sampled, ok = _bilinear(depth_j, x, y)
        ok &= cam_j[:, 2] > 0
        rel = np.abs(sampled[ok] - cam_j[ok, 2]) / cam_j[ok, 2]
        assert ok.sum() > 0.2 * len(xs), f"views {i},{j} barely overlap"
        errors.append(np.median(rel))
    assert max(errors) <= 1e-3, errors


def test_ground_truth_is_described_and_found(room):
    capture = load_capture(room)
    truth = capture.ground_truth
    assert truth.info["conventions"]["depth"].startswith("float32 [H, W] z-depth")
    assert capture.metres_per_unit == pytest.approx(1.0)
    assert truth.mesh_path.is_file() and capture.ply_path.is_file()
    assert set(truth.world_T_cams) == set(capture.stems)
    np.testing.assert_allclose(truth.world_T_cams[capture.stems[2]], capture.frames[2].world_T_cam, atol=1e-9)
    assert truth.load_normals(capture.stems[0]).shape == (HEIGHT, WIDTH, 3)
    assert truth.depth_path("no_such_frame") is None


# ----------------------------------------------------------------------------- Middlebury


def test_middlebury_depth_follows_the_disparity_formula_and_the_cameras(tmp_path):
    import skimage.data

    from mvsa_splat.captures.synthetic.middlebury import middlebury_motorcycle

    capture = middlebury_motorcycle(tmp_path / "mb")
    assert capture.stems == ["motorcycle_left", "motorcycle_right"]
    left, right = capture.frames
    _, _, disparity = skimage.data.stereo_motorcycle()
    depth = capture.ground_truth.load_depth("motorcycle_left")
    known = np.isfinite(disparity)
    f, baseline, doffs = 994.978, 0.193001, 31.086  # scikit-image's docstring calibration
    np.testing.assert_allclose(depth[known], f * baseline / (disparity[known] + doffs), rtol=1e-5)
    assert (depth[~known] == 0).all() and known.mean() > 0.8
    # geometry: a left pixel back-projected with its depth lands d pixels to the left in the right view
    ys, xs = np.nonzero(known)
    pix = np.stack([xs + 0.5, ys + 0.5, np.ones_like(xs, dtype=float)], axis=1)
    world = (pix @ np.linalg.inv(left.K).T) * depth[ys, xs, None] @ left.world_T_cam[:3, :3].T + left.world_T_cam[:3, 3]
    cam_r = (world - right.world_T_cam[:3, 3]) @ right.world_T_cam[:3, :3]
    uvw = cam_r @ right.K.T
    np.testing.assert_allclose(uvw[:, 0] / uvw[:, 2], xs + 0.5 - disparity[ys, xs], atol=1e-3)
    np.testing.assert_allclose(uvw[:, 1] / uvw[:, 2], ys + 0.5, atol=1e-6)
    assert capture.metres_per_unit == 1.0
    assert middlebury_motorcycle(tmp_path / "mb").stems == capture.stems  # cached


def test_middlebury_without_the_data_says_so(tmp_path, monkeypatch):
    import skimage.data

    from mvsa_splat.captures.synthetic.middlebury import middlebury_motorcycle

    def offline():
        raise ConnectionError("no network")

    monkeypatch.setattr(skimage.data, "stereo_motorcycle", offline)
    with pytest.raises(CaptureError, match="stereo_motorcycle data is not available offline"):
        middlebury_motorcycle(tmp_path / "mb")


# ----------------------------------------------------------------------------- undistortion


def _pattern(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth pattern of normalised camera coordinates (period ~15 px at f = 50)."""
    return 0.5 + 0.4 * np.sin(20.0 * x) * np.cos(18.0 * y)


@pytest.mark.parametrize("model,distortion", [
    ("OPENCV", [-0.25, 0.06, 0.0, 0.0, 0.002, -0.001]),
    ("OPENCV_FISHEYE", [0.05, -0.02, 0.004, -0.001, 0.0, 0.0]),
])
def test_undistort_frame_recovers_the_pinhole_view(model, distortion):
    width, height = 120, 90
    K = np.array([[60.0, 0, 61.3], [0, 62.0, 44.1], [0, 0, 1]])
    frame = Frame(image_path=Path("d.png"), K=K, width=width, height=height, world_T_cam=np.eye(4),
                  camera_model=model, distortion=np.array(distortion))
    assert frame.is_distorted
    # render the distorted image analytically: undistort each pixel centre to a ray, evaluate the pattern
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    K_cv = K.copy()
    K_cv[:2, 2] -= 0.5
    pts = np.stack([xs.ravel(), ys.ravel()], 1)[:, None, :]  # OpenCV: integer pixel centres
    if model == "OPENCV":
        dist = np.array([distortion[0], distortion[1], distortion[4], distortion[5], distortion[2]])
        rays = cv2.undistortPointsIter(pts, K_cv, dist, None, None, (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10))
    else:
        rays = cv2.fisheye.undistortPoints(pts, K_cv, np.array(distortion[:4]),
                                           criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10))
    rays = rays.reshape(height, width, 2)
    distorted = _pattern(rays[..., 0], rays[..., 1]).astype(np.float32)
    undistorted, K_new = undistort_frame(frame, distorted)
    np.testing.assert_allclose(undistorted_frame(frame).K, K_new)
    expected = _pattern((xs + 0.5 - K_new[0, 2]) / K_new[0, 0], (ys + 0.5 - K_new[1, 2]) / K_new[1, 1])
    inner = np.zeros((height, width), bool)
    inner[8:-8, 8:-8] = True
    err = np.abs(undistorted - expected)[inner].mean()
    # a principal point off by the half-pixel convention would leave a much larger residual
    shifted = _pattern((xs - K_new[0, 2]) / K_new[0, 0], (ys - K_new[1, 2]) / K_new[1, 1])
    assert err < 0.01 and np.abs(undistorted - shifted)[inner].mean() > 5 * err, err


def test_pinhole_frames_are_not_touched():
    frame = Frame(image_path=Path("p.png"), K=np.eye(3), width=4, height=3, world_T_cam=np.eye(4))
    image = np.arange(12, dtype=np.uint8).reshape(3, 4)
    out, K = undistort_frame(frame, image)
    assert out is image and np.array_equal(K, np.eye(3))
    with pytest.raises(CaptureError, match="p.png"):
        undistort_frame(frame, np.zeros((5, 5)))


# ----------------------------------------------------------------------------- bad input


def _edit_json(root: Path, edit) -> None:
    path = root / "transforms.json"
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))


def _set_pose(meta, value):
    meta["frames"][1]["transform_matrix"] = value


BAD_NERFSTUDIO = {
    "missing image": (lambda root: (root / "images" / "img_1.png").unlink(), CaptureFileNotFoundError, r"img_1\.png.*not found"),
    "unknown camera model": (lambda root: _edit_json(root, lambda m: m.update(camera_model="EQUIRECTANGULAR")),
                             CaptureError, r"transforms\.json.*camera_model 'EQUIRECTANGULAR' is not supported"),
    "missing intrinsics": (lambda root: _edit_json(root, lambda m: m.pop("fl_x")), CaptureError, r"img_0\.png.*'fl_x'"),
    "nan pose": (lambda root: _edit_json(root, lambda m: _set_pose(m, np.full((4, 4), np.nan).tolist())),
                 CaptureError, r"img_1\.png.*NaN"),
    "non-rigid pose": (lambda root: _edit_json(root, lambda m: _set_pose(m, (2 * np.eye(4)).tolist())),
                       CaptureError, r"img_1\.png.*not rigid"),
    "zero frames": (lambda root: _edit_json(root, lambda m: m.update(frames=[])), CaptureError, r"transforms\.json.*no frames"),
    "image size": (lambda root: _edit_json(root, lambda m: m.update(w=16)), CaptureError, r"img_0\.png is 8x6 on disk.*16x6"),
    "broken json": (lambda root: (root / "transforms.json").write_text("{"), CaptureError, r"transforms\.json: not valid JSON"),
}


@pytest.mark.parametrize("case", list(BAD_NERFSTUDIO))
def test_bad_nerfstudio_input_gets_one_clear_error(case, tmp_path):
    root = _tiny_capture(tmp_path / "cap")
    assert len(load_capture(root)) == 2  # the unbroken capture reads
    breaker, error, pattern = BAD_NERFSTUDIO[case]
    breaker(root)
    with pytest.raises(error, match=pattern) as info:
        load_capture(root)
    assert "\n" not in str(info.value)


def _colmap_copy(root: Path) -> Path:
    capture = load_capture(root)
    shutil.rmtree(root / "sparse", ignore_errors=True)
    (root / "transforms.json").unlink()
    write_colmap_capture(capture, root / "sparse" / "0")
    return root / "sparse" / "0"


def _edit_lines(path: Path, edit) -> None:
    lines = path.read_text().splitlines()
    data = [i for i, line in enumerate(lines) if line and not line.startswith("#")]
    edit(lines, data)
    path.write_text("\n".join(lines) + "\n")


def _replace_field(lines, data, row, column, value):
    fields = lines[data[row]].split()
    fields[column] = value
    lines[data[row]] = " ".join(fields)


BAD_COLMAP = {
    "unknown camera": (lambda m: _edit_lines(m / "images.txt", lambda l, d: _replace_field(l, d, 0, 8, "7")),
                       r"image 1 \(img_0\.png\).*camera 7"),
    "unsupported model": (lambda m: _edit_lines(m / "cameras.txt", lambda l, d: _replace_field(l, d, 0, 1, "FOV")),
                          r"model 'FOV'.*not supported"),
    "nan pose": (lambda m: _edit_lines(m / "images.txt", lambda l, d: _replace_field(l, d, 1, 5, "nan")),
                 r"img_1\.png.*NaN"),
    "image size": (lambda m: _edit_lines(m / "cameras.txt", lambda l, d: _replace_field(l, d, 0, 2, "9")),
                   r"img_\d\.png is 8x6 on disk but the capture says 9x6"),
    "no images": (lambda m: (m / "images.txt").write_text("# empty\n"), r"no registered images"),
}


@pytest.mark.parametrize("case", list(BAD_COLMAP))
def test_bad_colmap_input_gets_one_clear_error(case, tmp_path):
    root = _tiny_capture(tmp_path / "cap")
    model = _colmap_copy(root)
    assert load_capture(root).source == "colmap"
    breaker, pattern = BAD_COLMAP[case]
    breaker(model)
    with pytest.raises(CaptureError, match=pattern) as info:
        load_capture(root)
    assert "\n" not in str(info.value)


def test_no_capture_at_all(tmp_path):
    with pytest.raises(CaptureFileNotFoundError, match="no capture found"):
        load_capture(tmp_path)
    with pytest.raises(CaptureFileNotFoundError, match="does not exist"):
        load_capture(tmp_path / "missing")


def test_duplicate_stems_are_refused(tmp_path):
    root = _tiny_capture(tmp_path / "cap")
    (root / "images" / "sub").mkdir()
    shutil.copy(root / "images" / "img_0.png", root / "images" / "sub" / "img_0.png")
    _edit_json(root, lambda m: m["frames"][1].update(file_path="images/sub/img_0.png"))
    with pytest.raises(CaptureError, match="share the stem 'img_0'"):
        load_capture(root)
