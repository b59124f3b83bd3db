"""The tile rasteriser against gsplat's own autograd rasteriser (independent), the dense
every-Gaussian-every-pixel oracle (shares our projection), and known answers."""

from __future__ import annotations

import math

import pytest
import torch
from gsplat.cuda._torch_impl import _fully_fused_projection, _quat_scale_to_covar_preci, _spherical_harmonics

from mvsa_splat.raster.tiles import RasterizationError, rasterization, rasterize_dense_reference
from mvsa_splat.raster.project import project_gaussians, sh_colors

W, H, F = 64, 48, 55.0


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Small batched matmuls are far slower with 2 threads on this shared 2-core machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _camera(dtype, C=1):
    K = torch.tensor([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]], dtype=dtype)
    view = torch.eye(4, dtype=dtype)[None].repeat(C, 1, 1)
    if C > 1:  # second camera: rotated 10 degrees about y and shifted
        a = math.radians(10)
        view[1, :3, :3] = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]], dtype=dtype)
        view[1, :3, 3] = torch.tensor([0.2, -0.1, 0.3], dtype=dtype)
    return view, K[None].repeat(C, 1, 1)


def _scene(seed: int, n: int = 300, dtype=torch.float64, sh_degree=None, channels: int = 3):
    """Random Gaussians in front of the camera, plus ones centred on tile borders, ones behind
    the camera or across the near plane, large ones and ones partly off the image."""
    g = torch.Generator().manual_seed(seed)
    rand = lambda *s: torch.rand(*s, generator=g, dtype=dtype)  # noqa: E731
    z = rand(n) * 3 + 1.5
    uv = torch.stack([rand(n) * (W + 20) - 10, rand(n) * (H + 20) - 10], -1)
    n_border = n // 5  # projected centres exactly on tile borders (multiples of 16 px)
    uv[:n_border, 0] = 16.0 * torch.randint(1, W // 16, (n_border,), generator=g)
    uv[n_border // 2 : n_border, 1] = 16.0 * torch.randint(1, H // 16, (n_border - n_border // 2,), generator=g)
    uv[n_border : n_border + 40] = uv[n_border : n_border + 40] * 0.3 + torch.tensor([W / 3, H / 3], dtype=dtype)
    xy = (uv - torch.tensor([W / 2, H / 2], dtype=dtype)) / F * z[:, None]
    means = torch.cat([xy, z[:, None]], -1)
    means[-10:-5, 2] = -rand(5) * 2 - 0.1  # behind the camera
    means[-5:, 2] = rand(5) * 0.01  # just before the near plane (0.01)
    scales = torch.exp(rand(n, 3) * 2.5 - 3.7)  # 0.025 .. 0.3
    scales[:5] *= 6  # a few large ones spanning several tiles
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    opacities = rand(n) * 0.9 + 0.05
    opacities[n_border : n_border + 40] = 0.9  # an opaque cluster where pixels hit the T stop
    opacities[:3] = 0.9995  # exercises the 0.999 alpha clamp
    if sh_degree is None:
        colors = rand(n, channels)
    else:
        colors = torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g, dtype=dtype) * 0.3
    return [means, quats, scales, opacities, colors]


def _both(params, C=1, **kw):
    view, K = _camera(params[0].dtype, C)
    tile = rasterization(*params, view, K, W, H, **kw)
    dense = rasterize_dense_reference(*params, view, K, W, H, **kw)
    return tile, dense


@pytest.mark.parametrize("render_mode", ["RGB", "D", "ED", "RGB+D", "RGB+ED"])
def test_forward_matches_dense_float32(render_mode):
    params = _scene(0, dtype=torch.float32)
    bg = torch.tensor([[0.2, 0.5, 0.9]])
    (c1, a1, m1), (c2, a2, _) = _both(params, render_mode=render_mode, backgrounds=bg)
    assert c1.shape == (1, H, W, {"RGB": 3, "D": 1, "ED": 1}.get(render_mode, 4))
    assert a1.shape == (1, H, W, 1)
    assert (c1 - c2).abs().max() <= 1e-5 and (a1 - a2).abs().max() <= 1e-5
    assert 0.3 < a1.mean() < 0.999  # a real scene, neither empty nor saturated everywhere
    radii = m1["radii"]
    assert radii.dtype == torch.int32 and (radii[0, -10:] == 0).all()  # behind / at the near plane
    if "D" in render_mode:
        depth = c1[..., -1]
        assert depth.max() > 1.5 and (depth >= 0).all()


@pytest.mark.parametrize("sh_degree", [None, 0, 1, 2, 3])
def test_gradients_match_dense(sh_degree):
    params = _scene(1 + (sh_degree or 0), sh_degree=sh_degree)
    for p in params:
        p.requires_grad_(True)
    kw = dict(sh_degree=sh_degree, render_mode="RGB+ED", backgrounds=torch.tensor([[0.1, 0.2, 0.3]], dtype=torch.float64))
    (c1, a1, m1), (c2, a2, _) = _both(params, **kw)
    assert (c1 - c2).abs().max() <= 1e-5 and (a1 - a2).abs().max() <= 1e-5
    g = torch.Generator().manual_seed(7)
    w_c, w_a = torch.randn(c1.shape, generator=g, dtype=c1.dtype), torch.randn(a1.shape, generator=g, dtype=c1.dtype)
    m1["means2d"].retain_grad()
    grads1 = torch.autograd.grad((c1 * w_c).sum() + (a1 * w_a).sum(), params, retain_graph=True)
    grads2 = torch.autograd.grad((c2 * w_c).sum() + (a2 * w_a).sum(), params)
    for name, g1, g2 in zip(["means", "quats", "scales", "opacities", "colors"], grads1, grads2):
        assert g2.abs().max() > 1e-3, name  # the loss does depend on it
        assert (g1 - g2).abs().max() <= 1e-5, (name, (g1 - g2).abs().max())


def test_antialiased_multi_camera_packed_and_odd_size():
    params = _scene(5)
    for p in params:
        p.requires_grad_(True)
    view, K = _camera(torch.float64, C=2)
    w, h = 61, 45  # partial tiles at the right and bottom borders
    kw = dict(render_mode="RGB+D", rasterize_mode="antialiased", eps2d=0.3)
    c1, a1, m1 = rasterization(*params, view, K, w, h, packed=False, **kw)
    c2, a2, m2 = rasterization(*params, view, K, w, h, packed=True, **kw)
    c3, a3, _ = rasterize_dense_reference(*params, view, K, w, h, **kw)
    assert c1.shape == (2, h, w, 4) and m1["n_cameras"] == 2 and m1["means2d"].shape == (2, 300, 2)
    assert (c1 - c3).abs().max() <= 1e-5 and (a1 - a3).abs().max() <= 1e-5
    assert (c1 - c2).abs().max() <= 1e-12 and (a1 - a2).abs().max() <= 1e-12
    nnz = int((m1["radii"] > 0).sum())
    assert m2["means2d"].shape == (nnz, 2) and m2["gaussian_ids"].shape == (nnz,) and m2["camera_ids"].max() == 1
    assert (m2["radii"] == m1["radii"][m2["camera_ids"], m2["gaussian_ids"]]).all()
    grads = [torch.autograd.grad((c * c).sum() + a.sum(), params) for c, a in ((c1, a1), (c3, a3))]
    for g1, g3 in zip(*grads):
        assert (g1 - g3).abs().max() <= 1e-5


def test_projection_matches_gsplat_torch_reference():
    means, quats, scales, _, coeffs = _scene(2, sh_degree=3)
    view, K = _camera(torch.float64, C=2)
    ours = project_gaussians(means, quats, scales, view, K, W, H, calc_compensations=True)
    covars, _ = _quat_scale_to_covar_preci(quats, scales, True, False, triu=False)
    radii, means2d, depths, conics, comp = _fully_fused_projection(means, covars, view, K, W, H, calc_compensations=True)
    assert (ours.radii == radii).all() and (radii > 0).sum() > 400
    ok = radii > 0
    for a, b in ((ours.means2d, means2d), (ours.depths, depths), (ours.conics, conics), (ours.compensations, comp)):
        assert torch.allclose(a[ok], b[ok], rtol=1e-9, atol=1e-9)
    colours = sh_colors(3, coeffs, means, view, ours.radii)
    dirs = means[None] - torch.inverse(view)[:, None, :3, 3]
    expected = torch.clamp_min(_spherical_harmonics(3, dirs, coeffs.expand(2, -1, -1, -1)) + 0.5, 0.0)
    assert torch.allclose(colours[ok], expected[ok], atol=1e-12)


@pytest.mark.parametrize("mode", ["classic", "antialiased"])
def test_single_gaussian_known_profile(mode):
    """An isotropic Gaussian of world sigma s at depth z is a 2D Gaussian of variance
    (f s / z)^2 + eps2d; antialiasing scales its opacity by var / (var + eps2d)."""
    s, z, o, eps2d = 0.05, 2.0, 0.8, 0.3
    means = torch.tensor([[0.0, 0.0, z]], dtype=torch.float64)  # projects to the image centre
    view, K = _camera(torch.float64)
    var = (F * s / z) ** 2
    colours, alphas, _ = rasterization(
        means, torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64), torch.full((1, 3), s, dtype=torch.float64),
        torch.tensor([o], dtype=torch.float64), torch.ones(1, 1, dtype=torch.float64), view, K, W, H,
        eps2d=eps2d, rasterize_mode=mode)
    peak = o * (var / (var + eps2d) if mode == "antialiased" else 1.0)
    y, x = torch.meshgrid(torch.arange(H).double() + 0.5, torch.arange(W).double() + 0.5, indexing="ij")
    d2 = (x - W / 2) ** 2 + (y - H / 2) ** 2
    expected = peak * torch.exp(-0.5 * d2 / (var + eps2d))
    radius = math.ceil(3 * math.sqrt(var + eps2d))
    near = expected > 1 / 255
    assert (alphas[0, ..., 0][near] - expected[near]).abs().max() < 1e-9
    assert torch.allclose(colours[0, ..., 0], alphas[0, ..., 0])
    assert alphas[0, H // 2, W // 2 + radius + 12, 0] == 0  # beyond the 3-sigma tile box


def test_transmittance_stop_rule():
    """Gaussians of alpha 0.92 stacked on one pixel: T goes 0.08, 0.0064, 0.000512, and gsplat
    stops before the fourth (it would take T to 4.1e-5 <= 1e-4), so only three are composited."""
    n = 8
    z = torch.arange(n, dtype=torch.float64) * 0.1 + 2.0
    means = torch.stack([0.5 / F * z, 0.5 / F * z, z], -1)  # all project to pixel centre (32.5, 24.5)
    view, K = _camera(torch.float64)
    quats = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64).repeat(n, 1)
    scales = torch.full((n, 3), 1e-4, dtype=torch.float64)
    out, alpha, _ = rasterization(means, quats, scales, torch.full((n,), 0.92, dtype=torch.float64),
                                  torch.eye(n, dtype=torch.float64), view, K, W, H)
    a = 0.92
    expected = torch.tensor([a, a * (1 - a), a * (1 - a) ** 2] + [0.0] * (n - 3), dtype=torch.float64)
    assert torch.allclose(out[0, H // 2, W // 2], expected, atol=1e-9), out[0, H // 2, W // 2]
    assert abs(float(alpha[0, H // 2, W // 2, 0]) - (1 - (1 - a) ** 3)) < 1e-9


def test_plane_of_gaussians_renders_its_normal_and_depth():
    """Flat Gaussians tiling a tilted plane, coloured with the plane normal as extra feature
    channels: the rendered normal is the plane's and the expected depth the ray-plane depth."""
    normal = torch.tensor([0.3, -0.2, -1.0], dtype=torch.float64)
    normal = normal / normal.norm()
    point = torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)
    away = -normal  # the Gaussians' thin axis; its sign is irrelevant to the covariance
    u = torch.linalg.cross(torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), away)
    u = u / u.norm()
    v = torch.linalg.cross(away, u)
    grid = torch.linspace(-3.5, 3.5, 90, dtype=torch.float64)
    gu, gv = torch.meshgrid(grid, grid, indexing="ij")
    means = point + gu.reshape(-1, 1) * u + gv.reshape(-1, 1) * v
    n = len(means)
    rot = torch.stack([u, v, away], dim=1)  # columns: the Gaussian's axes in the world, near identity
    quats = _rotmat_to_quat(rot).expand(n, 4)
    scales = torch.tensor([0.06, 0.06, 1e-4], dtype=torch.float64).expand(n, 3)
    feats = torch.cat([normal.expand(n, 3), torch.ones(n, 1, dtype=torch.float64)], -1)  # + alpha check
    view, K = _camera(torch.float64)
    out, alpha, _ = rasterization(means, quats, scales, torch.full((n,), 0.9, dtype=torch.float64), feats,
                                  view, K, W, H, render_mode="RGB+ED")
    assert (alpha > 0.99).all()
    rendered = out[0, ..., :3] / alpha[0]
    cos = (rendered / rendered.norm(dim=-1, keepdim=True) * normal).sum(-1)
    assert cos.min() > math.cos(math.radians(0.5))
    assert torch.allclose(out[0, ..., 3:4], alpha[0], atol=1e-9)  # the channel of ones
    y, x = torch.meshgrid(torch.arange(H).double() + 0.5, torch.arange(W).double() + 0.5, indexing="ij")
    rays = torch.stack([(x - W / 2) / F, (y - H / 2) / F, torch.ones_like(x)], -1)
    true_depth = (point @ normal) / (rays @ normal)
    assert ((out[0, ..., 4] - true_depth).abs() / true_depth).max() < 0.01


def _rotmat_to_quat(R: torch.Tensor) -> torch.Tensor:
    w = torch.sqrt(1.0 + R[0, 0] + R[1, 1] + R[2, 2]) / 2
    return torch.stack([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)])


def test_means2d_grad_absgrad_and_densification_strategy():
    from gsplat.strategy import DefaultStrategy

    w, h = 16, 10  # gsplat's strategy keeps float32 state
    params = _scene(3, n=40, dtype=torch.float32)
    params[0] = params[0] * torch.tensor([0.35, 0.3, 1.0])  # into the small view
    view, K = _camera(torch.float32)
    K = K.clone()
    K[:, 0, 2], K[:, 1, 2] = w / 2, h / 2
    names = ["means", "quats", "scales", "opacities", "colors"]
    gparams = torch.nn.ParameterDict({k: torch.nn.Parameter(p) for k, p in zip(names, params)})
    optimizers = {k: torch.optim.Adam([p], lr=1e-3) for k, p in gparams.items()}
    strategy = DefaultStrategy(absgrad=True, refine_start_iter=0, verbose=False)
    state = strategy.initialize_state()
    colours, alphas, info = rasterization(*[gparams[k] for k in names], view, K, w, h, render_mode="RGB+ED", absgrad=True)
    strategy.step_pre_backward(gparams, optimizers, state, 0, info)
    weights = torch.randn(colours.shape, generator=torch.Generator().manual_seed(0), dtype=colours.dtype)
    per_pixel = (colours * weights).sum(-1) + alphas[..., 0]  # [1, h, w]
    per_pixel.sum().backward(retain_graph=True)
    grad, absgrad = info["means2d"].grad.clone(), info["means2d"].absgrad.clone()
    culled = info["radii"] == 0
    assert grad.shape == absgrad.shape == (1, 40, 2) and grad[~culled].abs().sum() > 0
    assert (grad[culled] == 0).all() and (absgrad >= grad.abs() * (1 - 1e-5) - 1e-7).all()
    strategy.step_post_backward(gparams, optimizers, state, 0, info)
    visible = int((~culled).sum())
    assert int((state["count"] > 0).sum()) == visible and state["grad2d"].sum() > 0
    # absgrad = sum over pixels of |d loss_p / d means2d|, checked pixel by pixel with autograd
    expected = torch.zeros_like(absgrad)
    for p in per_pixel.reshape(-1):
        expected += torch.autograd.grad(p, info["means2d"], retain_graph=True)[0].abs()
    assert torch.allclose(absgrad, expected, rtol=1e-4, atol=1e-6) and absgrad.sum() > grad.abs().sum() * 1.01


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(camera_model="fisheye"), "pinhole"),
        (dict(render_mode="RGB+N"), "render_mode"),
        (dict(rasterize_mode="fancy"), "rasterize_mode"),
        (dict(distributed=True), "CUDA"),
        (dict(sh_degree=3), "SH coefficients"),
    ],
)
def test_unsupported_arguments_raise_clear_errors(kwargs, message):
    params = _scene(4, n=20, dtype=torch.float32)
    view, K = _camera(torch.float32)
    with pytest.raises(RasterizationError, match=message):
        rasterization(*params, view, K, W, H, **kwargs)
    with pytest.raises(RasterizationError, match=r"opacities \(19,\)"):
        rasterization(params[0], params[1], params[2], params[3][:19], params[4], view, K, W, H)


def test_get_rasterization_picks_ours_without_a_working_gsplat_cuda(monkeypatch):
    from mvsa_splat.raster import fast
    from mvsa_splat.raster.select import get_rasterization, gsplat_cuda_works

    cpu = fast.rasterization if fast.available() else rasterization  # compiled where numba works
    assert get_rasterization("cpu") is cpu and get_rasterization(torch.device("cpu")) is cpu
    assert get_rasterization("mps") is rasterization  # the portable pure-PyTorch path
    monkeypatch.setattr(fast, "available", lambda: False)
    assert get_rasterization("cpu") is rasterization
    if not gsplat_cuda_works():
        assert get_rasterization("cuda") is rasterization
    else:
        import gsplat

        assert get_rasterization("cuda:0") is gsplat.rasterization


def test_tiles_that_saturate_in_the_first_chunk_end_cleanly():
    """More Gaussians on a tile than one chunk holds, all opaque: every pixel stops in the first
    chunk, so no tile is left for the next one (this once crashed on an empty tile batch)."""
    n = 80
    z = torch.linspace(2.0, 3.0, n, dtype=torch.float64)
    means = torch.stack([torch.zeros(n, dtype=torch.float64), torch.zeros(n, dtype=torch.float64), z], -1)
    view, K = _camera(torch.float64)
    quats = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64).repeat(n, 1)
    scales = torch.full((n, 3), 5.0, dtype=torch.float64)  # each covers the whole image
    colors = torch.rand(n, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)).requires_grad_(True)
    out, alpha, _ = rasterization(means, quats, scales, torch.full((n,), 0.99, dtype=torch.float64), colors, view, K, W, H)
    assert torch.isfinite(out).all() and float(alpha[0, H // 2, W // 2, 0]) > 0.98
    out.sum().backward()
    assert colors.grad is not None and float(colors.grad[40:].abs().sum()) == 0.0  # stopped long before these


# ----------------------------------------------------------------------------- gsplat's own autograd rasteriser
# The independent oracle: gsplat 1.4's `gsplat.rendering._rasterization` (projection by
# `_torch_impl._fully_fused_projection`, compositing by `_torch_impl._rasterize_to_pixels` and
# `accumulate`), nothing of ours. Four pieces inside it are CUDA only and are swapped for CPU ones:
# - `isect_tiles` / `isect_offset_encode` (CUDA wrappers) -> gsplat's torch `_isect_tiles` / `_isect_offset_encode`;
# - `rasterize_to_indices_in_range`, the CUDA kernel `_rasterize_to_pixels` asks which Gaussians reach
#   which pixel (1/255 skip, 1e-4 stop) -> `_indices_in_range_cpu`, a transcription of
#   gsplat/cuda/csrc/rasterize_to_indices_in_range.cu with the tile's pixels as its threads;
# - nerfacc's `pack_info` and packed `exclusive_prod` (both refuse CPU tensors) -> the same sums on the CPU.


def _indices_in_range_cpu(range_start, range_end, transmittances, means2d, conics, opacities,
                          image_width, image_height, tile_size, isect_offsets, flatten_ids):
    """(gaussian ids, pixel ids, camera ids) [M] the kernel emits, grouped by pixel (camera-major)
    and front to back within a pixel, as its chunk_starts / chunk_cnts lay them out."""
    C, N = means2d.shape[:2]
    tile_height, tile_width = isect_offsets.shape[1:]
    block = tile_size * tile_size
    offsets = torch.cat([isect_offsets.flatten().long(), torch.tensor([len(flatten_ids)])])
    flat_xy, flat_conic, flat_opacity = means2d.reshape(-1, 2), conics.reshape(-1, 3), opacities.reshape(-1)
    gauss, pixel = [], []
    for cam in range(C):
        for tile in range(tile_height * tile_width):
            start, end = (int(o) for o in offsets[cam * tile_height * tile_width + tile:][:2])
            ty, tx = divmod(tile, tile_width)
            i, j = torch.meshgrid(torch.arange(tile_size) + ty * tile_size, torch.arange(tile_size) + tx * tile_size, indexing="ij")
            inside = (i < image_height) & (j < image_width)
            i, j = i[inside], j[inside]  # [P] the threads that draw a pixel
            px, py = j.to(means2d.dtype) + 0.5, i.to(means2d.dtype) + 0.5
            pix_id = i * image_width + j
            trans = transmittances[cam].reshape(-1)[pix_id].clone()  # [P]
            done = torch.zeros_like(pix_id, dtype=torch.bool)
            for idx in range(start + block * range_start, min(end, start + block * range_end)):
                g = int(flatten_ids[idx])  # in [C * N]
                conic, opac = flat_conic[g], flat_opacity[g]
                dx, dy = flat_xy[g, 0] - px, flat_xy[g, 1] - py
                sigma = 0.5 * (conic[0] * dx * dx + conic[2] * dy * dy) + conic[1] * dx * dy
                alpha = torch.clamp_max(opac * torch.exp(-sigma), 0.999)
                live = ~done & (sigma >= 0) & (alpha >= 1.0 / 255.0)
                next_trans = trans * (1.0 - alpha)
                done = done | (live & (next_trans <= 1e-4))  # the pixel is done, exclusive
                emit = live & ~done
                gauss.append(torch.full((int(emit.sum()),), g % N))
                pixel.append(pix_id[emit] + cam * image_height * image_width)
                trans = torch.where(emit, next_trans, trans)
    gauss, pixel = torch.cat(gauss), torch.cat(pixel)
    order = torch.argsort(pixel, stable=True)  # stable: the front-to-back order within a pixel stays
    gauss, pixel = gauss[order], pixel[order]
    return gauss, pixel % (image_width * image_height), pixel // (image_width * image_height)


def _pack_info_cpu(ray_indices, n_rays=None):
    """nerfacc.pack_info's CUDA branch, on the CPU: (start, count) [R, 2] of each ray's chunk."""
    n_rays = int(ray_indices.max()) + 1 if n_rays is None else n_rays
    counts = torch.zeros(n_rays, dtype=ray_indices.dtype).index_add_(0, ray_indices, torch.ones_like(ray_indices))
    return torch.stack([counts.cumsum(0) - counts, counts], dim=-1)


def _exclusive_prod_cpu(inputs, packed_info):
    """nerfacc.exclusive_prod over packed rays: torch.cumprod along a ones-padded [R, K + 1] table."""
    starts, counts = packed_info.unbind(-1)
    ray = torch.repeat_interleave(torch.arange(len(counts)), counts)  # [M]
    slot = torch.arange(len(inputs)) - starts[ray]  # [M] position within its ray
    table = inputs.new_ones(len(counts), int(counts.max()) + 1).index_put((ray, slot + 1), inputs)
    return torch.cumprod(table, dim=-1)[ray, slot]


@pytest.fixture
def gsplat_torch_rasterization(monkeypatch):
    """gsplat.rendering._rasterization, runnable on the CPU (see above), and counts of the swapped calls."""
    import gsplat.cuda._wrapper
    import gsplat.rendering
    import nerfacc.volrend
    from gsplat.cuda._torch_impl import _isect_offset_encode, _isect_tiles

    calls = {"indices": 0, "exclusive_prod": 0}

    def isect_tiles(means2d, radii, depths, tile_size, tile_width, tile_height, sort=True, packed=False, **_):
        assert not packed, "the oracle runs unpacked"
        return _isect_tiles(means2d, radii, depths, tile_size, tile_width, tile_height, sort=sort)

    def indices(*args):
        calls["indices"] += 1
        return _indices_in_range_cpu(*args)

    def exclusive_prod(inputs, packed_info=None):
        calls["exclusive_prod"] += 1
        return _exclusive_prod_cpu(inputs, packed_info)

    monkeypatch.setattr(gsplat.rendering, "isect_tiles", isect_tiles)
    monkeypatch.setattr(gsplat.rendering, "isect_offset_encode", _isect_offset_encode)
    monkeypatch.setattr(gsplat.cuda._wrapper, "rasterize_to_indices_in_range", indices)
    monkeypatch.setattr(nerfacc.volrend, "pack_info", _pack_info_cpu)
    monkeypatch.setattr(nerfacc.volrend, "exclusive_prod", exclusive_prod)
    return gsplat.rendering._rasterization, calls


@pytest.mark.parametrize("mode", ["classic", "antialiased"])
def test_matches_gsplat_torch_reference_in_colour_depth_alpha_and_gradients(mode, gsplat_torch_rasterization):
    """Against gsplat's autograd rasteriser on _scene's 300 Gaussians in a 40x32 view (partial tiles,
    culled, large and opaque ones), RGB+ED over a background. Both in float64, so only the order of
    additions differs (1e-15 measured forward, 1e-12 on gradients of order 100); 1e-9 is far below what
    any rule difference gives (a 1/255 skip, 0.999 clamp or 1e-4 stop changed moves some pixel by > 1e-4)."""
    reference, calls = gsplat_torch_rasterization
    w, h = 40, 32
    params = _scene(6)
    for p in params:
        p.requires_grad_(True)
    view, K = _camera(torch.float64)
    kw = dict(render_mode="RGB+ED", rasterize_mode=mode, backgrounds=torch.tensor([[0.1, 0.6, 0.3]], dtype=torch.float64))
    c1, a1, _ = rasterization(*params, view, K, w, h, **kw)
    c2, a2, _ = reference(*params, view, K, w, h, **kw)
    assert calls["indices"] >= 1 and calls["exclusive_prod"] >= 1  # the swapped kernels did run
    assert c1.shape == c2.shape == (1, h, w, 4) and a2.shape == (1, h, w, 1)
    assert 0.2 < a2.mean() < 0.99 and (a2 > 0.9998).any()  # a real scene, with pixels that reach the stop
    torch.testing.assert_close(c1[..., :3], c2[..., :3], rtol=0, atol=1e-9)  # colour
    torch.testing.assert_close(a1, a2, rtol=0, atol=1e-9)
    covered = a2[..., 0] > 1e-3  # expected depth = accumulated depth / alpha: ill-conditioned where alpha ~ 0
    torch.testing.assert_close(c1[..., 3][covered], c2[..., 3][covered], rtol=1e-9, atol=1e-9)
    g = torch.Generator().manual_seed(8)
    w_c, w_a = torch.randn(c1.shape, generator=g, dtype=c1.dtype), torch.randn(a1.shape, generator=g, dtype=c1.dtype)
    w_c[..., 3] *= covered
    grads1 = torch.autograd.grad((c1 * w_c).sum() + (a1 * w_a).sum(), params)
    grads2 = torch.autograd.grad((c2 * w_c).sum() + (a2 * w_a).sum(), params)
    for name, g1, g2 in zip(["means", "quats", "scales", "opacities", "colors"], grads1, grads2):
        assert g2.abs().max() > 1e-2, name  # the loss does depend on it
        torch.testing.assert_close(g1, g2, rtol=1e-9, atol=1e-9, msg=lambda m: f"{name}: {m}")
