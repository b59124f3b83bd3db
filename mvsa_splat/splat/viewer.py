"""What mvsa-splatfacto shows in nerfstudio's viewer (ns-viewer, ns-train --vis viewer) and renders
for ns-render / ns-eval: the geometry, next to the colour.

- :func:`display_outputs`: the outputs of ``get_outputs_for_camera`` (nerfstudio's render-for-display
  path) besides Splatfacto's: ``gaussian_normals`` (the rendered Gaussian normals as colours,
  ``(1 - n) / 2`` of the OpenCV camera-frame normal, as ``mvsa_splat precompute``'s previews show
  normals: a wall facing the camera is blue-ish, a floor green-ish), ``surface_depth`` (the depth
  ``mvsa_splat mesh`` fuses) and ``depth_normal_consistency`` (cosine between the normals of the
  surface depth and the Gaussian normals, clamped to [0, 1]; 0 where there is no surface). They
  appear in the viewer's "Output type" list and as ``ns-render --rendered-output-names``.
- :class:`MVSAViewerPanel`: a nerfstudio ``ViewerControl`` on the model, set up by the viewer. On a
  CPU rasteriser it lowers the viewer's "Max res" (the static full render) to keep it responsive,
  and it adds an "MVSA prior" folder showing one training view's image, MVSA depth, normal and
  confidence — the view being trained on, while training follows it, or any view picked by index.
"""

from __future__ import annotations

import base64
import time
from typing import TYPE_CHECKING, Dict, Optional

import numpy as np
import torch
from nerfstudio.viewer.viewer_elements import ViewerControl

from mvsa.geometry import normals_from_depth
from mvsa_splat.precompute.maps_folder import colourise_confidence, colourise_depth, colourise_normals

if TYPE_CHECKING:
    from nerfstudio.viewer.viewer import Viewer

CPU_VIEWER_MAX_RES = 256
"""The viewer's "Max res" on a CPU rasteriser (nerfstudio's "Fast" preset; its default, 512, takes 4x
the time per full render). The slider still goes higher."""
PANEL_INTERVAL_S = 1.0
"""At most one refresh of the prior panel per this many seconds while training (decoding and
sending the maps costs the training loop nothing in between)."""
PANEL_MAX_WIDTH = 160
"""Width of each of the panel's four images (the sidebar is about 320 px wide: a 2 x 2 grid)."""


# ----------------------------------------------------------------------------- outputs


def normal_colours(normal: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """[H, W, 3] colours in [0, 1] of unit normals [H, W, 3] (OpenCV camera frame, facing the
    camera): ``(1 - n) / 2`` wherever the render's alpha [H, W, 1] is above 1e-3, black elsewhere
    (not faded with alpha: a colour stays the normal it shows)."""
    return torch.where(alpha > 1e-3, ((1.0 - normal) * 0.5).clamp(0.0, 1.0), torch.zeros_like(normal))


def depth_normal_consistency(surface_depth: torch.Tensor, normal: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """[H, W, 1] in [0, 1]: cosine between the normals of the surface depth [H, W, 1] (its gradients,
    ``mvsa.geometry.normals_from_depth``, K [3, 3] of the render, +0.5 pixel centres) and the
    rendered Gaussian normals [H, W, 3]; 0 where either is undefined or they face apart."""
    from_depth = normals_from_depth(surface_depth[..., 0].float(), K.float()).permute(1, 2, 0)  # [H, W, 3], 0 = none
    cos = (from_depth * normal.float()).sum(dim=-1, keepdim=True)  # [H, W, 1]
    return cos.clamp(0.0, 1.0).to(surface_depth.dtype)


def display_outputs(outputs: Dict, K: torch.Tensor) -> Dict[str, torch.Tensor]:
    """The display outputs (module docstring) of one evaluation render: ``outputs`` with "normal"
    [H, W, 3] unit, "surface_depth" [H, W, 1] and "accumulation" [H, W, 1]; K [3, 3] of the render.
    Missing inputs give no output (a model rendering without normals gets none of them)."""
    display: Dict[str, torch.Tensor] = {}
    normal = outputs.get("normal")
    if normal is None:
        return display
    display["gaussian_normals"] = normal_colours(normal, outputs["accumulation"])
    if outputs.get("surface_depth") is not None:
        display["depth_normal_consistency"] = depth_normal_consistency(outputs["surface_depth"], normal, K)
    return display


# ----------------------------------------------------------------------------- the prior panel


def prior_panel_image(image: np.ndarray, depth: np.ndarray, normal: np.ndarray, confidence: np.ndarray,
                      max_width: int = PANEL_MAX_WIDTH) -> np.ndarray:
    """[2h, 2w, 3] uint8 grid ``image | depth`` over ``normal | confidence`` of a training image
    [H, W, 3] (uint8 or float in [0, 1]) and its maps at any size: depth [h, w] (0 = invalid),
    normal [h, w, 3] (OpenCV frame), confidence [h, w]; the precompute preview's colours."""
    import cv2

    height, width = depth.shape
    scale = min(1.0, max_width / width)
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    if image.dtype != np.uint8:
        image = (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    panels = [image[..., :3], colourise_depth(depth), colourise_normals(normal), colourise_confidence(confidence)]
    panels = [cv2.resize(np.ascontiguousarray(p), size, interpolation=cv2.INTER_AREA) for p in panels]
    return np.concatenate([np.concatenate(panels[:2], axis=1), np.concatenate(panels[2:], axis=1)], axis=0)


def _jpeg_data_url(rgb: np.ndarray) -> str:
    import cv2

    ok, encoded = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 85])
    if not ok:
        raise RuntimeError("OpenCV could not encode the viewer's prior panel")
    return "data:image/jpeg;base64," + base64.b64encode(encoded.tobytes()).decode("ascii")


class MVSAViewerPanel(ViewerControl):
    """The model's viewer hooks (module docstring); inert until nerfstudio's viewer sets it up."""

    def __init__(self, cpu_max_res: int = CPU_VIEWER_MAX_RES) -> None:
        self.cpu_max_res = cpu_max_res
        self.viewer: Optional["Viewer"] = None
        self.shown_view: Optional[int] = None
        self._last_refresh = 0.0

    def _setup(self, viewer: "Viewer") -> None:
        super()._setup(viewer)
        model = viewer.get_model()
        if getattr(model, "uses_cpu_rasteriser", lambda: False)():
            viewer.control_panel._max_res.value = min(viewer.control_panel.max_res, self.cpu_max_res)
        dataset = viewer.pipeline.datamanager.train_dataset
        if dataset is None or not hasattr(dataset, "load_maps"):
            return
        gui = viewer.viser_server.gui
        with gui.add_folder("MVSA prior"):
            self._follow = gui.add_checkbox(
                "Follow training", True, hint="Show the view being trained on (refreshed at most once a second)")
            self._view = gui.add_slider("Training view", 0, max(len(dataset) - 1, 0), 1, 0,
                                        hint="Which training view's MVSA maps to show")
            self._markdown = gui.add_markdown("")
        self._view.on_update(lambda _: self.show(int(self._view.value)))
        self.show(0)

    @property
    def ready(self) -> bool:
        return self.viewer is not None and hasattr(self, "_markdown")

    def show(self, index: int) -> bool:
        """Show training view ``index``'s image and MVSA maps; False (and a note) when it has none."""
        if not self.ready:
            return False
        dataset = self.viewer.pipeline.datamanager.train_dataset
        maps = dataset.load_maps(index)
        self.shown_view = index
        name = dataset.image_filenames[index].name
        if maps is None:
            self._markdown.content = f"view {index} ({name}): no MVSA maps"
            return False
        image = dataset.get_image_float32(index).numpy()  # [H, W, 3]
        grid = prior_panel_image(image, maps["mvsa_depth"][..., 0].numpy(), maps["mvsa_normal"].numpy(),
                                 maps["mvsa_confidence"][..., 0].numpy())
        self._markdown.content = (f"view {index} ({name}): image | MVSA depth, normal | confidence\n\n"
                                  f"![MVSA prior of view {index}]({_jpeg_data_url(grid)})")
        return True

    def after_train_step(self, index: Optional[int]) -> None:
        """Training callback: follow the last trained view (``index``), at most once per PANEL_INTERVAL_S."""
        if index is None or not self.ready or not self._follow.value:
            return
        now = time.monotonic()
        if now - self._last_refresh < PANEL_INTERVAL_S or index == self.shown_view:
            return
        self._last_refresh = now
        self._view.value = index  # its on_update shows it


__all__ = ["MVSAViewerPanel", "display_outputs", "prior_panel_image", "normal_colours", "depth_normal_consistency"]
