"""Numba kernels of the projection stage: `project.project_gaussians` per Gaussian, and its backward.

The forward pass computes, for each camera and Gaussian, what `project_gaussians` computes with
autograd tensors (gsplat's formulas): normalised quaternion -> R, covariance M M^T with M = R diag(s),
camera frame, the EWA Jacobian of the frustum-clamped point, eps2d blur, conic, compensation, radius
and the culling rules. The backward pass is written out by hand (gsplat's fully_fused_projection_bwd
derives the same chain): conic / compensation -> 2D covariance -> Jacobian and camera covariance ->
world covariance -> R, scales -> quaternion. float64 inside; parallel over Gaussians (no two threads
write one Gaussian's gradient). Culled Gaussians (radius 0) get gradients through their depth only,
as with gsplat's CUDA kernels.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np


@nb.njit(cache=True, inline="always")
def _mm(A, B):  # pragma: no cover - jitted
    """A B of 3x3 matrices as row-major 9-tuples (no heap arrays inside the per-Gaussian loops)."""
    return (A[0] * B[0] + A[1] * B[3] + A[2] * B[6], A[0] * B[1] + A[1] * B[4] + A[2] * B[7],
            A[0] * B[2] + A[1] * B[5] + A[2] * B[8], A[3] * B[0] + A[4] * B[3] + A[5] * B[6],
            A[3] * B[1] + A[4] * B[4] + A[5] * B[7], A[3] * B[2] + A[4] * B[5] + A[5] * B[8],
            A[6] * B[0] + A[7] * B[3] + A[8] * B[6], A[6] * B[1] + A[7] * B[4] + A[8] * B[7],
            A[6] * B[2] + A[7] * B[5] + A[8] * B[8])


@nb.njit(cache=True, inline="always")
def _t(A):  # pragma: no cover - jitted
    return (A[0], A[3], A[6], A[1], A[4], A[7], A[2], A[5], A[8])


@nb.njit(cache=True, inline="always")
def _rotation(qw, qx, qy, qz):  # pragma: no cover - jitted
    """(normalised quaternion w, x, y, z, its norm, R) of a wxyz quaternion (F.normalize's 1e-12 floor)."""
    n = max(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz), 1e-12)
    w, x, y, z = qw / n, qx / n, qy / n, qz / n
    R = (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
         2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
         2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))
    return w, x, y, z, n, R


@nb.njit(cache=True, inline="always")
def _covariance(R, s0, s1, s2):  # pragma: no cover - jitted
    """M = R diag(s) and Sigma = M M^T."""
    M = (R[0] * s0, R[1] * s1, R[2] * s2, R[3] * s0, R[4] * s1, R[5] * s2, R[6] * s0, R[7] * s1, R[8] * s2)
    return M, _mm(M, _t(M))


@nb.njit(cache=True, inline="always")
def _camera(viewmats, c):  # pragma: no cover - jitted
    """(R, t) of world -> camera c."""
    V = viewmats[c]
    return ((V[0, 0], V[0, 1], V[0, 2], V[1, 0], V[1, 1], V[1, 2], V[2, 0], V[2, 1], V[2, 2]),
            (V[0, 3], V[1, 3], V[2, 3]))


@nb.njit(cache=True, inline="always")
def _point(means, Rc, tc, g):  # pragma: no cover - jitted
    x, y, z = means[g, 0], means[g, 1], means[g, 2]
    return (Rc[0] * x + Rc[1] * y + Rc[2] * z + tc[0], Rc[3] * x + Rc[4] * y + Rc[5] * z + tc[1],
            Rc[6] * x + Rc[7] * y + Rc[8] * z + tc[2])


@nb.njit(cache=True, inline="always")
def _jacobian(x, y, z, K, width, height):  # pragma: no cover - jitted
    """(j00, j02, j11, j12, tx, ty, in_x, in_y, ux, uy): the EWA Jacobian of the clamped point
    (tx, ty) = z clamp((x, y) / z) and whether each clamp let its value through (its gradient)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    lo_x, hi_x = -(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x
    lo_y, hi_y = -(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y
    ux, uy = x / z, y / z
    in_x, in_y = lo_x <= ux <= hi_x, lo_y <= uy <= hi_y
    ux, uy = min(max(ux, lo_x), hi_x), min(max(uy, lo_y), hi_y)
    tx, ty = z * ux, z * uy
    return fx / z, -fx * tx / (z * z), fy / z, -fy * ty / (z * z), tx, ty, in_x, in_y, ux, uy


@nb.njit(cache=True, inline="always")
def _cov2d(j00, j02, j11, j12, S):  # pragma: no cover - jitted
    """(a, b, d) of J S J^T, J = [[j00, 0, j02], [0, j11, j12]]."""
    a = j00 * j00 * S[0] + 2 * j00 * j02 * S[2] + j02 * j02 * S[8]
    b = j00 * j11 * S[1] + j00 * j12 * S[2] + j02 * j11 * S[5] + j02 * j12 * S[8]
    d = j11 * j11 * S[4] + 2 * j11 * j12 * S[5] + j12 * j12 * S[8]
    return a, b, d


@nb.njit(cache=True, parallel=True, nogil=True)
def project_forward(means, quats, scales, viewmats, Ks, width, height, eps2d, near, far, radius_clip,
                    means2d, depths, conics, comps, radii):  # pragma: no cover - jitted
    """Fills means2d [C, N, 2], depths [C, N], conics [C, N, 3], comps [C, N], radii [C, N] int32
    (viewmats [C, 4, 4] and Ks [C, 3, 3] in float64)."""
    for g in nb.prange(means.shape[0]):
        _forward_one(g, means, quats, scales, viewmats, Ks, width, height, eps2d, near, far, radius_clip,
                     means2d, depths, conics, comps, radii)


# The per-Gaussian bodies are functions of their own: numba's parfor analysis trips over the
# tuple arithmetic when it sits inside the prange loop itself.
@nb.njit(cache=True, nogil=True)
def _forward_one(g, means, quats, scales, viewmats, Ks, width, height, eps2d, near, far, radius_clip,
                 means2d, depths, conics, comps, radii):  # pragma: no cover - jitted
    C = viewmats.shape[0]
    R = _rotation(np.float64(quats[g, 0]), np.float64(quats[g, 1]), np.float64(quats[g, 2]),
                  np.float64(quats[g, 3]))[5]
    S = _covariance(R, np.float64(scales[g, 0]), np.float64(scales[g, 1]), np.float64(scales[g, 2]))[1]
    for c in range(C):
        Rc, tc = _camera(viewmats, c)
        K = Ks[c]
        px, py, pz = _point(means, Rc, tc, g)
        depths[c, g] = pz
        in_depth = near <= pz <= far
        z = pz if in_depth else 1.0  # the safe depth of project_gaussians
        j00, j02, j11, j12 = _jacobian(px, py, z, K, width, height)[:4]
        a0, b, d0 = _cov2d(j00, j02, j11, j12, _mm(_mm(Rc, S), _t(Rc)))
        mx = (K[0, 0] * px + K[0, 1] * py) / z + K[0, 2]
        my = (K[1, 0] * px + K[1, 1] * py) / z + K[1, 2]
        means2d[c, g, 0], means2d[c, g, 1] = mx, my
        a, d = a0 + eps2d, d0 + eps2d
        det = a * d - b * b
        visible = in_depth and det > 0
        det_safe = det if visible else 1.0
        conics[c, g, 0], conics[c, g, 1], conics[c, g, 2] = d / det_safe, -b / det_safe, a / det_safe
        ratio = (a0 * d0 - b * b) / det_safe if visible else 0.0
        comps[c, g] = math.sqrt(max(ratio, 1e-30)) if ratio > 0 else 0.0
        half = 0.5 * (a + d)
        radius = math.ceil(3.0 * math.sqrt(max(half + math.sqrt(max(half * half - det, 0.01)), 0.0)))
        on_image = mx + radius > 0 and mx - radius < width and my + radius > 0 and my - radius < height
        radii[c, g] = int(radius) if visible and radius > radius_clip and on_image else 0


@nb.njit(cache=True, parallel=True, nogil=True)
def project_backward(means, quats, scales, viewmats, Ks, width, height, eps2d, radii, v_means2d, v_depths,
                     v_conics, v_comps, v_means, v_quats, v_scales):  # pragma: no cover - jitted
    """Fills v_means [N, 3], v_quats [N, 4], v_scales [N, 3] from the gradients of the forward's
    outputs (v_comps all zeros when compensations were not asked for)."""
    for g in nb.prange(means.shape[0]):
        _backward_one(g, means, quats, scales, viewmats, Ks, width, height, eps2d, radii, v_means2d, v_depths,
                      v_conics, v_comps, v_means, v_quats, v_scales)


@nb.njit(cache=True, nogil=True)
def _backward_one(g, means, quats, scales, viewmats, Ks, width, height, eps2d, radii, v_means2d, v_depths,
                  v_conics, v_comps, v_means, v_quats, v_scales):  # pragma: no cover - jitted
    C = viewmats.shape[0]
    w, x, y, z, n, R = _rotation(np.float64(quats[g, 0]), np.float64(quats[g, 1]), np.float64(quats[g, 2]),
                                 np.float64(quats[g, 3]))
    s0, s1, s2 = np.float64(scales[g, 0]), np.float64(scales[g, 1]), np.float64(scales[g, 2])
    M, S = _covariance(R, s0, s1, s2)
    V_S = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # dL/dSigma (world), summed over cameras
    vm0 = vm1 = vm2 = 0.0
    for c in range(C):
        Rc, tc = _camera(viewmats, c)
        K = Ks[c]
        vpx, vpy, vpz = 0.0, 0.0, np.float64(v_depths[c, g])  # dL/d(camera point)
        if radii[c, g] > 0:  # visible: in depth range, so the forward used the true depth
            px, py, pz = _point(means, Rc, tc, g)
            Sc = _mm(_mm(Rc, S), _t(Rc))
            j00, j02, j11, j12, tx, ty, in_x, in_y, ux, uy = _jacobian(px, py, pz, K, width, height)
            a0, b, d0 = _cov2d(j00, j02, j11, j12, Sc)
            a, d = a0 + eps2d, d0 + eps2d
            det = a * d - b * b
            det2 = det * det
            # conic (d, -b, a) / det -> (a, b, d)
            vp, vq, vr = v_conics[c, g, 0], v_conics[c, g, 1], v_conics[c, g, 2]
            v_a = -vp * d * d / det2 + vq * b * d / det2 + vr * (1.0 / det - a * d / det2)
            v_d = vp * (1.0 / det - a * d / det2) + vq * a * b / det2 - vr * a * a / det2
            v_b = 2.0 * vp * b * d / det2 - vq * (1.0 / det + 2.0 * b * b / det2) + 2.0 * vr * a * b / det2
            det_orig = a0 * d0 - b * b
            ratio = det_orig / det
            if ratio >= 1e-30 and v_comps[c, g] != 0.0:  # comp = sqrt(ratio); the clamp passes >= 1e-30
                v_ratio = v_comps[c, g] * 0.5 / math.sqrt(ratio)
                v_a += v_ratio * (d0 * det - det_orig * d) / det2
                v_d += v_ratio * (a0 * det - det_orig * a) / det2
                v_b -= v_ratio * 2.0 * b * (det - det_orig) / det2
            # cov2d = J Sc J^T with V_cov2d = [[v_a, v_b / 2], [v_b / 2, v_d]]
            J = (j00, 0.0, j02, 0.0, j11, j12, 0.0, 0.0, 0.0)  # a 3x3 with a zero last row
            Vc = (v_a, 0.5 * v_b, 0.0, 0.5 * v_b, v_d, 0.0, 0.0, 0.0, 0.0)
            V_Sc = _mm(_mm(_t(J), Vc), J)
            V_J = _mm(_mm(Vc, J), Sc)  # half of dL/dJ
            vj00, vj02, vj11, vj12 = 2.0 * V_J[0], 2.0 * V_J[2], 2.0 * V_J[4], 2.0 * V_J[5]
            fx, fy = K[0, 0], K[1, 1]
            z2 = pz * pz
            v_tx, v_ty = -fx / z2 * vj02, -fy / z2 * vj12
            v_z = -fx / z2 * vj00 - fy / z2 * vj11 + 2.0 * fx * tx / (z2 * pz) * vj02 + 2.0 * fy * ty / (z2 * pz) * vj12
            vpx += v_tx if in_x else 0.0
            vpy += v_ty if in_y else 0.0
            v_z += (0.0 if in_x else v_tx * ux) + (0.0 if in_y else v_ty * uy)
            # means2d = K[:2, :2] (x, y) / z + (cx, cy)
            vmx, vmy = v_means2d[c, g, 0], v_means2d[c, g, 1]
            vpx += (vmx * K[0, 0] + vmy * K[1, 0]) / pz
            vpy += (vmx * K[0, 1] + vmy * K[1, 1]) / pz
            v_z -= (vmx * (K[0, 0] * px + K[0, 1] * py) + vmy * (K[1, 0] * px + K[1, 1] * py)) / z2
            vpz += v_z
            V = _mm(_mm(_t(Rc), V_Sc), Rc)
            V_S = (V_S[0] + V[0], V_S[1] + V[1], V_S[2] + V[2], V_S[3] + V[3], V_S[4] + V[4],
                   V_S[5] + V[5], V_S[6] + V[6], V_S[7] + V[7], V_S[8] + V[8])
        # p = Rc mean + t
        vm0 += Rc[0] * vpx + Rc[3] * vpy + Rc[6] * vpz
        vm1 += Rc[1] * vpx + Rc[4] * vpy + Rc[7] * vpz
        vm2 += Rc[2] * vpx + Rc[5] * vpy + Rc[8] * vpz
    v_means[g, 0], v_means[g, 1], v_means[g, 2] = vm0, vm1, vm2
    # Sigma = M M^T -> M (V_S symmetric: dL/dM = 2 V_S M) -> R and s -> normalised quaternion
    V_M = _mm(V_S, M)
    v_scales[g, 0] = 2.0 * (V_M[0] * R[0] + V_M[3] * R[3] + V_M[6] * R[6])
    v_scales[g, 1] = 2.0 * (V_M[1] * R[1] + V_M[4] * R[4] + V_M[7] * R[7])
    v_scales[g, 2] = 2.0 * (V_M[2] * R[2] + V_M[5] * R[5] + V_M[8] * R[8])
    V_R = (2 * V_M[0] * s0, 2 * V_M[1] * s1, 2 * V_M[2] * s2, 2 * V_M[3] * s0, 2 * V_M[4] * s1,
           2 * V_M[5] * s2, 2 * V_M[6] * s0, 2 * V_M[7] * s1, 2 * V_M[8] * s2)
    vw = 2 * (-z * V_R[1] + y * V_R[2] + z * V_R[3] - x * V_R[5] - y * V_R[6] + x * V_R[7])
    vx = 2 * (y * V_R[1] + z * V_R[2] + y * V_R[3] - 2 * x * V_R[4] - w * V_R[5]
              + z * V_R[6] + w * V_R[7] - 2 * x * V_R[8])
    vy = 2 * (-2 * y * V_R[0] + x * V_R[1] + w * V_R[2] + x * V_R[3] + z * V_R[5]
              - w * V_R[6] + z * V_R[7] - 2 * y * V_R[8])
    vz = 2 * (-2 * z * V_R[0] - w * V_R[1] + x * V_R[2] + w * V_R[3] - 2 * z * V_R[4]
              + y * V_R[5] + x * V_R[6] + y * V_R[7])
    if n > 1e-12:  # F.normalize: q / |q| has gradient (v - q_hat (q_hat . v)) / |q|
        dot = w * vw + x * vx + y * vy + z * vz
        vw, vx, vy, vz = vw - w * dot, vx - x * dot, vy - y * dot, vz - z * dot
    v_quats[g, 0], v_quats[g, 1], v_quats[g, 2], v_quats[g, 3] = vw / n, vx / n, vy / n, vz / n
