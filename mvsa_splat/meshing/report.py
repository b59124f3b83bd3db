"""The comparison report: ``report.md`` and ``report.html`` (self-contained, images referenced
relatively), an F-score-vs-threshold plot and per-mesh renderings coloured by error.

Error colours: the fixed colour map ``viridis`` from 0 (dark blue) to a fixed clamp of
``ERROR_CLAMP_FACTOR`` x threshold (yellow; larger errors stay yellow); surfaces that no camera
saw (with ``--cull-to-views``) are light grey. Each mesh gets one picture of two rows seen from the
same fixed viewpoints around the reference's bounding box (``render.orbit_views``):
the top row is the evaluated mesh coloured by each vertex's distance to the reference surface
(accuracy side), the bottom row the reference coloured by each visible point's distance to the
evaluated mesh (completion side). Back faces are culled so that rooms show their inside.
"""

from __future__ import annotations

import html
import re
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np
import open3d as o3d

from mvsa.atomic_io import atomic_path, atomic_write_text
from mvsa_splat.meshing.metrics import fscore_curve, raycasting_scene, visible_mask
from mvsa_splat.meshing.render import PinholeView, orbit_views, render_mesh

ERROR_CMAP = "viridis"
ERROR_CLAMP_FACTOR = 2.0
UNSEEN_GREY = np.array([0.82, 0.82, 0.82])
METRIC_HEADERS = {
    "accuracy": "accuracy ↓",
    "completion": "completion ↓",
    "chamfer": "chamfer ↓",
    "precision": "precision ↑",
    "recall": "recall ↑",
    "fscore": "F-score ↑",
    "normal_consistency": "normal consistency ↑",
}


def error_colors(distances: np.ndarray, clamp: float) -> np.ndarray:
    """[N] distances -> [N, 3] RGB in [0, 1] with the fixed colour map and clamp."""
    from matplotlib import colormaps

    return colormaps[ERROR_CMAP](np.clip(np.asarray(distances) / clamp, 0.0, 1.0))[:, :3]


def safe_name(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label) or "mesh"


def _save_png(path: Path, image: np.ndarray) -> None:
    from PIL import Image

    with atomic_path(path) as tmp:
        Image.fromarray(image).save(tmp, format="PNG")


def _grid(rows: list[list[np.ndarray]], gap: int = 4) -> np.ndarray:
    """Tile equally sized uint8 images with white gaps."""
    h, w, _ = rows[0][0].shape
    out = np.full((len(rows) * (h + gap) - gap, len(rows[0]) * (w + gap) - gap, 3), 255, np.uint8)
    for i, row in enumerate(rows):
        for j, image in enumerate(row):
            out[i * (h + gap) : i * (h + gap) + h, j * (w + gap) : j * (w + gap) + w] = image
    return out


def plot_fscore_curves(results: Sequence, threshold: float, path: Path) -> None:
    """F-score against threshold (0 .. 4 x threshold) for every mesh; the chosen threshold dashed."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    thresholds = np.linspace(0.0, 4.0 * threshold, 161)[1:]
    figure = Figure(figsize=(6.0, 4.0), dpi=100)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot(1, 1, 1)
    for r in results:
        axes.plot(thresholds, fscore_curve(r.dist_pred_to_ref, r.dist_ref_to_pred, thresholds), label=r.label)
    axes.axvline(threshold, color="grey", linestyle="--", linewidth=1, label=f"threshold {threshold:g}")
    axes.set_xlabel("threshold (capture units)")
    axes.set_ylabel("F-score")
    axes.set_ylim(0.0, 1.02)
    axes.set_xlim(0.0, thresholds[-1])
    axes.grid(alpha=0.3)
    axes.legend(loc="lower right")
    figure.tight_layout()
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png")


def plot_colorbar(clamp: float, path: Path) -> None:
    from matplotlib import colormaps
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colorbar import ColorbarBase
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    figure = Figure(figsize=(5.0, 0.8), dpi=100)
    FigureCanvasAgg(figure)
    axes = figure.add_axes([0.05, 0.55, 0.9, 0.3])
    bar = ColorbarBase(axes, cmap=colormaps[ERROR_CMAP], norm=Normalize(0.0, clamp), orientation="horizontal")
    bar.set_label(f"distance (capture units), clamped at {clamp:g}")
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png")


def _distance_to(scene: o3d.t.geometry.RaycastingScene, points: np.ndarray) -> np.ndarray:
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, dtype=np.float32))).numpy()


def write_renders(
    report_dir: Path,
    results: Sequence,
    reference: o3d.geometry.TriangleMesh,
    settings: dict,
    size: tuple[int, int] = (320, 240),
    num_views: int = 3,
    cull_views: Sequence[PinholeView] | None = None,
) -> dict[str, str]:
    """Error-coloured renderings, one PNG per mesh; returns {label: path relative to report_dir}."""
    threshold = float(settings["threshold"])
    clamp = ERROR_CLAMP_FACTOR * threshold
    margin = settings.get("cull_margin") or threshold
    render_dir = report_dir / "renders"
    render_dir.mkdir(parents=True, exist_ok=True)
    plot_colorbar(clamp, render_dir / "colorbar.png")
    ref_vertices, ref_triangles = np.asarray(reference.vertices), np.asarray(reference.triangles)
    views = orbit_views(
        ref_vertices.min(axis=0), ref_vertices.max(axis=0), num_views, size[0], size[1], up=np.array(settings["render_up"])
    )
    ref_scene = raycasting_scene(reference)

    def shade_seen(points: np.ndarray, colours: np.ndarray) -> np.ndarray:
        if cull_views:
            colours = colours.copy()
            colours[~visible_mask(points, cull_views, ref_scene, margin, settings.get("cull_max_depth"))] = UNSEEN_GREY
        return colours

    written = {}
    for r in results:
        vertices, triangles = np.asarray(r.mesh.vertices), np.asarray(r.mesh.triangles)
        mesh_colours = shade_seen(vertices, error_colors(_distance_to(ref_scene, vertices), clamp))
        mesh_scene = raycasting_scene(r.mesh)
        mesh_views = [render_mesh(vertices, triangles, mesh_colours, v, cull_backfaces=True) for v in views]

        def ref_colour(points: np.ndarray) -> np.ndarray:
            return shade_seen(points, error_colors(_distance_to(mesh_scene, points), clamp))

        ref_views = [
            render_mesh(ref_vertices, ref_triangles, None, v, cull_backfaces=True, scene=ref_scene, hit_color_fn=ref_colour)
            for v in views
        ]
        name = f"renders/{safe_name(r.label)}.png"
        _save_png(report_dir / name, _grid([mesh_views, ref_views]))
        written[r.label] = name
    return written


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|")


def _fmt(value: float) -> str:
    return f"{value:.4f}"


def write_report(report_dir: Path, results: Sequence, settings: dict, renders: dict[str, str] | None = None) -> None:
    """``report.md`` and ``report.html`` with the table, the F-score plot and the renderings."""
    renders = renders or {}
    threshold = float(settings["threshold"])
    plot_fscore_curves(results, threshold, report_dir / "fscore_vs_threshold.png")
    rows = [(r.label, asdict(r.metrics)) for r in results]
    setting_lines = [
        f"reference: `{settings['reference']}`",
        f"threshold: {threshold:g} capture units; samples per mesh: {settings['samples']}; seed {settings['seed']}",
        f"alignment: {settings['align']}; visibility culling: {settings['cull_to_views'] or 'none'}",
    ]
    clamp = ERROR_CLAMP_FACTOR * threshold
    pictures_note = (
        f"Top row: the mesh coloured by distance to the reference (accuracy); bottom row: the reference coloured "
        f"by distance to the mesh (completion). Colour map {ERROR_CMAP}, 0 to {clamp:g} capture units"
        f" ({ERROR_CLAMP_FACTOR:g} x threshold), grey = not seen by any camera."
    )

    md = ["# Mesh comparison", "", *[f"- {line}" for line in setting_lines], ""]
    md += ["| mesh | " + " | ".join(METRIC_HEADERS.values()) + " |", "|---" * (len(METRIC_HEADERS) + 1) + "|"]
    md += [f"| {_md_cell(label)} | " + " | ".join(_fmt(m[k]) for k in METRIC_HEADERS) + " |" for label, m in rows]
    md += ["", "Distances (accuracy, completion, chamfer) in capture units. Definitions: `mvsa_splat/meshing/compare.py`.", ""]
    md += ["## F-score against threshold", "", "![F-score against threshold](fscore_vs_threshold.png)", ""]
    if renders:
        md += ["## Error renderings", "", pictures_note, "", "![colour bar](renders/colorbar.png)", ""]
        for label, path in renders.items():
            md += [f"### {label}", "", f"![{label}]({path})", ""]
    atomic_write_text(report_dir / "report.md", "\n".join(md))

    e = html.escape
    head = "".join(f"<th>{e(h)}</th>" for h in ["mesh", *METRIC_HEADERS.values()])
    body = "".join(
        f"<tr><td>{e(label)}</td>" + "".join(f"<td>{_fmt(m[k])}</td>" for k in METRIC_HEADERS) + "</tr>"
        for label, m in rows
    )
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>Mesh comparison</title><style>",
        "body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}",
        "table{border-collapse:collapse}td,th{border:1px solid #bbb;padding:4px 8px;text-align:right}",
        "td:first-child,th:first-child{text-align:left}img{max-width:100%}</style></head><body>",
        "<h1>Mesh comparison</h1><ul>",
        *[f"<li>{e(line).replace('`', '')}</li>" for line in setting_lines],
        f"</ul><table><tr>{head}</tr>{body}</table>",
        "<p>Distances (accuracy, completion, chamfer) in capture units.</p>",
        "<h2>F-score against threshold</h2><img src='fscore_vs_threshold.png' alt='F-score against threshold'>",
    ]
    if renders:
        parts += [f"<h2>Error renderings</h2><p>{e(pictures_note)}</p><img src='renders/colorbar.png' alt='colour bar'>"]
        parts += [f"<h3>{e(label)}</h3><img src='{e(path)}' alt='{e(label)}'>" for label, path in renders.items()]
    parts.append("</body></html>\n")
    atomic_write_text(report_dir / "report.html", "\n".join(parts))

