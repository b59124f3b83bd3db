"""`mvsa_splat mesh` on really trained (tiny) models: a surface of the right size, in capture units.

Tiny synthetic rooms get oracle maps (ground truth with 3 % MVSA-like noise), are trained with
`ns-train mvsa-splatfacto`, meshed with the default (scale-free) settings and compared with the true
mesh in capture units. The area check trains past the start of densification (step 200 of 400); the x37
round trip (COLMAP's arbitrary scale) stops before it, because splitting and pruning amplify
float rounding differences between the two runs chaotically, which is not what it tests.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from mvsa_splat.captures import load_capture

from mvsa_splat.captures.synthetic.synth import synthesize_capture
from mvsa_splat.meshing.compare import (
    SurfaceSamples,
    compute_metrics,
    load_mesh,
    raycasting_scene,
    sample_mesh,
    views_from_capture,
    visible_mask,
)
from mvsa_splat.splat.datamanager import write_maps_from_ground_truth

SCALE = 37.0


def _train_and_mesh(root: Path, scale: float, work: Path, views: int, width: int, height: int, iterations: int,
                    extra: tuple = ()) -> Path:
    synthesize_capture(root, scene="room", views=views, width=width, height=height, points=800, seed=5, scale=scale, colmap=False)
    write_maps_from_ground_truth(root, relative_noise=0.03, normal_noise_deg=3.0, seed=11)
    bin_dir = Path(sys.executable).parent
    train = [
        str(bin_dir / "ns-train"), "mvsa-splatfacto", "--data", str(root), "--max-num-iterations", str(iterations),
        "--vis", "tensorboard", "--machine.device-type", "cpu", "--output-dir", str(work), "--experiment-name", root.name,
        "--timestamp", "run", "--steps-per-save", str(iterations), "--pipeline.model.num-downscales", "0",
        "--pipeline.datamanager.cache-images", "cpu", *extra,
    ]
    result = subprocess.run(train, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    config = work / root.name / "mvsa-splatfacto" / "run" / "config.yml"
    mesh_path = work / f"{root.name}.ply"
    result = subprocess.run([sys.executable, "-m", "mvsa_splat", "mesh", "--load-config", str(config), "--max-depth", str(8 * scale),
                             "--output", str(mesh_path)], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return mesh_path


@pytest.fixture(scope="module")
def trained_mesh(tmp_path_factory):
    base = tmp_path_factory.mktemp("trained")
    return base / "room", _train_and_mesh(base / "room", 1.0, base / "outputs", views=12, width=96, height=72,
                                          iterations=400, extra=("--pipeline.model.warmup-length", "200"))


@pytest.fixture(scope="module")
def scaled_meshes(tmp_path_factory):
    base = tmp_path_factory.mktemp("scaled")
    return {
        scale: (base / f"room{scale:g}", _train_and_mesh(base / f"room{scale:g}", scale, base / "outputs", 8, 64, 48, 200))
        for scale in (1.0, SCALE)
    }


def _metrics(capture_root: Path, mesh_path: Path, threshold: float):
    truth = load_mesh(load_capture(capture_root).ground_truth.mesh_path)
    views = views_from_capture(capture_root)
    occluder = raycasting_scene(truth)
    ref = sample_mesh(truth, 40_000, seed=0)
    pred = sample_mesh(load_mesh(mesh_path), 40_000, seed=0)
    seen_ref = visible_mask(ref.points, views, occluder, margin=threshold)
    seen_pred = visible_mask(pred.points, views, occluder, margin=threshold)
    metrics, _, _ = compute_metrics(
        SurfaceSamples(pred.points[seen_pred], pred.normals[seen_pred]),
        SurfaceSamples(ref.points[seen_ref], ref.normals[seen_ref]),
        threshold,
    )
    seen_area = truth.get_surface_area() * float(seen_ref.mean())
    return metrics, seen_area


def test_mesh_of_a_trained_model_has_the_seen_surface_area(trained_mesh):
    capture_root, mesh_path = trained_mesh
    mesh = load_mesh(mesh_path)
    assert len(mesh.triangles) > 1000
    _, seen_area = _metrics(capture_root, mesh_path, threshold=0.05)
    area = mesh.get_surface_area()
    sidecar = json.loads(Path(f"{mesh_path}.json").read_text())
    print(f"mesh area {area:.2f}, true surface seen by the cameras {seen_area:.2f}; filters {sidecar['filters']}")
    # a run trained on maps: pixels where the render is no single surface take the prior's depth, and
    # rendered pixels the prior agrees with take the prior's
    assert sidecar["prior"] == "fill-agree" and sidecar["filters"]["removed_by_spread"] > 0
    assert sidecar["filters"]["prior_pixels"] > sidecar["filters"]["removed_by_spread"]
    # spread pixels that neighbour renders confirm are given back, never more than were dropped
    assert sidecar["settings"]["spread_keep_views"] == 2
    # the held-out cameras are rendered too: every view of the capture, once
    assert sidecar["rendered_views"] == 12 and sidecar["held_out_views"] >= 1
    assert sidecar["settings"]["prior_vote"] is True and 0 <= sidecar["filters"]["prior_won_vote"] <= sidecar["filters"]["prior_pixels"]
    assert 0 <= sidecar["filters"]["spread_kept_by_consistency"] <= sidecar["filters"]["removed_by_spread"]
    assert abs(area - seen_area) <= 0.2 * seen_area


def test_scaled_capture_gives_the_same_mesh_scaled(scaled_meshes):
    unit, _ = _metrics(*scaled_meshes[1.0], threshold=0.05)
    scaled, _ = _metrics(*scaled_meshes[SCALE], threshold=0.05 * SCALE)
    print(f"chamfer {unit.chamfer:.4f} vs {scaled.chamfer / SCALE:.4f} (x1/37), F {unit.fscore:.3f} vs {scaled.fscore:.3f}")
    assert scaled.chamfer == pytest.approx(SCALE * unit.chamfer, rel=0.02)
    assert scaled.accuracy == pytest.approx(SCALE * unit.accuracy, rel=0.02)
    assert scaled.fscore == pytest.approx(unit.fscore, abs=0.02)
