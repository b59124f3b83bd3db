"""The compiled CPU rasteriser (`raster.fast`: numba projection and compositing) against the
pure-PyTorch one (`raster.tiles`, the portable fallback): values and gradients, float64 (both
exact there, so any rule or derivative difference shows) and float32 against a float64 truth."""

from __future__ import annotations

import pytest
import torch

from mvsa_splat.raster import fast, project, tiles
from test_raster_cpu import H, W, _camera, _scene

pytestmark = pytest.mark.skipif(not fast.available(), reason="numba kernels unavailable here")
NAMES = ["means", "quats", "scales", "opacities", "colors"]


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _grads(out, params, seed=7):
    colours, alphas = out[0], out[1]
    g = torch.Generator().manual_seed(seed)
    w_c = torch.randn(colours.shape, generator=g, dtype=torch.float64).to(colours.dtype)
    w_a = torch.randn(alphas.shape, generator=g, dtype=torch.float64).to(colours.dtype)
    grads = torch.autograd.grad((colours * w_c).sum() + (alphas * w_a).sum(), params, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads)]  # D / ED: no colours


@pytest.mark.parametrize("kw", [
    dict(sh_degree=3, render_mode="RGB+ED"),
    dict(sh_degree=None, render_mode="RGB+D", rasterize_mode="antialiased", packed=True, C=2, size=(61, 45)),
    dict(sh_degree=None, render_mode="ED", backgrounds=True),
])
def test_fast_matches_torch_values_and_gradients(kw):
    kw = dict(kw)
    C, (w, h) = kw.pop("C", 1), kw.pop("size", (W, H))
    params = [p.requires_grad_(True) for p in _scene(11, sh_degree=kw["sh_degree"])]
    view, K = _camera(torch.float64, C)
    if kw.pop("backgrounds", False):
        kw["backgrounds"] = torch.full((C, 1), 0.4, dtype=torch.float64)
    ref = tiles.rasterization(*params, view, K, w, h, **kw)
    out = fast.rasterization(*params, view, K, w, h, **kw)
    assert 0.3 < ref[1].mean() < 0.999 and (ref[1] > 0.9998).any()  # partly covered, with stopped pixels
    torch.testing.assert_close(out[0], ref[0], rtol=0, atol=1e-10)
    torch.testing.assert_close(out[1], ref[1], rtol=0, atol=1e-10)
    for key in ("radii", "means2d", "depths", "conics", "opacities", "tiles_per_gauss"):
        torch.testing.assert_close(out[2][key], ref[2][key], rtol=0, atol=1e-10, msg=key)
    for name, g_ref, g_out in zip(NAMES, _grads(ref, params), _grads(out, params)):
        assert g_ref.abs().max() > 1e-3 or (name == "colors" and kw["render_mode"] == "ED"), name  # used
        torch.testing.assert_close(g_out, g_ref, rtol=1e-9, atol=1e-9, msg=lambda m: f"{name}: {m}")


def test_fast_absgrad_and_means2d_grad_match_torch():
    params = [p.requires_grad_(True) for p in _scene(12, dtype=torch.float64)]
    view, K = _camera(torch.float64)
    infos = []
    for fn in (tiles.rasterization, fast.rasterization):
        colours, alphas, info = fn(*params, view, K, W, H, render_mode="RGB+ED", absgrad=True)
        info["means2d"].retain_grad()
        (colours.square().sum() + alphas.sum()).backward()
        infos.append(info)
    ref, out = infos
    assert ref["means2d"].absgrad.sum() > ref["means2d"].grad.abs().sum() * 1.01  # real cancellations
    torch.testing.assert_close(out["means2d"].grad, ref["means2d"].grad, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(out["means2d"].absgrad, ref["means2d"].absgrad, rtol=1e-9, atol=1e-9)


def test_fused_projection_matches_autograd_with_clamps_skew_and_compensation():
    """Culled, frustum-clamped and skewed-K Gaussians, two cameras: the hand-written backward
    against autograd through project_gaussians, weighted so that every output matters."""
    means, quats, scales, _, _ = _scene(13)
    means[:30, 0] += 6.0  # far outside the frustum: the EWA clamp engages
    view, K = _camera(torch.float64, C=2)
    K[:, 0, 1], K[:, 1, 0] = 0.4, 0.2
    outs = []
    for fn in (project.project_gaussians, fast.project):
        ps = [t.clone().requires_grad_(True) for t in (means, quats, scales)]
        pr = fn(*ps, view, K, W, H, calc_compensations=True, eps2d=0.3)
        live = (pr.radii > 0).to(torch.float64)
        g = torch.Generator().manual_seed(3)
        rnd = lambda x: torch.randn(x.shape, generator=g, dtype=x.dtype)  # noqa: E731
        loss = ((pr.means2d * rnd(pr.means2d)).sum(-1) * live).sum() + ((pr.conics * rnd(pr.conics)).sum(-1) * live).sum() \
            + (pr.depths * rnd(pr.depths)).sum() + (pr.compensations * rnd(pr.compensations) * live).sum()
        outs.append((pr, torch.autograd.grad(loss, ps)))
    (ref, g_ref), (out, g_out) = outs
    assert (ref.radii == out.radii).all() and (ref.radii > 0).sum() > 300 and (ref.radii == 0).sum() > 10
    live = ref.radii > 0
    for key in ("means2d", "depths", "conics", "compensations"):
        torch.testing.assert_close(getattr(out, key)[live], getattr(ref, key)[live], rtol=1e-12, atol=1e-12)
    for name, a, b in zip(NAMES, g_ref, g_out):
        assert a.abs().max() > 1e-2, name
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-10, msg=lambda m: f"{name}: {m}")


def test_fast_float32_is_as_close_to_float64_as_the_torch_path():
    """In float32 neither path is exact; the compiled one computes in float64 inside, so it must
    be within 1e-5 of the float64 render (values and gradients, relative to their scale)."""
    params64 = [p.requires_grad_(True) for p in _scene(14, sh_degree=1)]
    params32 = [p.detach().float().requires_grad_(True) for p in params64]
    view, K = _camera(torch.float64)
    kw = dict(sh_degree=1, render_mode="RGB+ED")
    truth = tiles.rasterization(*params64, view, K, W, H, **kw)
    out = fast.rasterization(*params32, view.float(), K.float(), W, H, **kw)
    assert (out[0][..., :3].double() - truth[0][..., :3]).abs().max() < 1e-5
    assert (out[1].double() - truth[1]).abs().max() < 1e-5
    for name, a, b in zip(NAMES, _grads(truth, params64), _grads(out, params32)):
        assert (b.double() - a).abs().max() <= 1e-5 * a.abs().max(), name


def test_camera_gradients_fall_back_to_autograd_projection():
    """A camera optimiser needs d/dviewmats, which the fused projection does not give."""
    params = _scene(15)
    view, K = _camera(torch.float64)
    view.requires_grad_(True)
    colours, alphas, _ = fast.rasterization(*params, view, K, W, H)
    (grad,) = torch.autograd.grad(colours.sum() + alphas.sum(), view)
    assert grad.abs().max() > 1e-3


class _Interrupt(Exception):
    """What nerfstudio's viewer raises from its trace hook to drop a render (its IOChangeException)."""


def test_a_render_interrupted_at_any_line_leaves_the_kernels_usable():
    """The viewer renders under ``sys.settrace`` and raises on a line event when the camera or the
    output type changes. Interrupted at each line in turn (the with statements' exits included),
    a render must give the next render the kernels (no lock left held) and the same image."""
    import sys
    import threading

    params = _scene(13, n=60, dtype=torch.float32)
    view, K = _camera(torch.float32)
    with torch.no_grad():
        reference = fast.rasterization(*params, view, K, W, H)[0]

    def render_interrupted_at(line_event: int) -> bool:
        """True when the render was interrupted (it has more line events than ``line_event``)."""
        count = [0]

        def hook(frame, event, arg):
            if event == "line":
                count[0] += 1
                if count[0] == line_event:
                    raise _Interrupt
            return hook

        grad_enabled = torch.is_grad_enabled()  # an interrupt inside no_grad's exit leaves it off
        sys.settrace(hook)
        try:
            with torch.no_grad():
                fast.rasterization(*params, view, K, W, H)
            return False
        except _Interrupt:
            return True
        finally:
            sys.settrace(None)
            torch.set_grad_enabled(grad_enabled)

    def next_render_in_a_thread() -> torch.Tensor:
        result = {}
        worker = threading.Thread(target=lambda: result.update(image=fast.rasterization(*params, view, K, W, H)[0]),
                                  daemon=True)
        worker.start()
        worker.join(timeout=60)
        assert not worker.is_alive(), "the render after an interrupted one waits forever for the kernels"
        return result["image"]

    line_event = 1
    while render_interrupted_at(line_event):
        assert not fast._KERNEL_LOCK.locked(), f"interrupted at line event {line_event}, the kernel lock stays held"
        line_event += 1
    assert line_event > 50, line_event  # the hook did see the render's lines
    # exact: the same kernels on the same inputs in this process, each pixel composited by one thread
    with torch.no_grad():
        torch.testing.assert_close(next_render_in_a_thread(), reference, rtol=0, atol=0)
