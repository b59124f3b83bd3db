# Default regularisers of `ns-train mvsa-splatfacto` (read by mvsa_splat/losses.py::load_loss_defaults;
# every value is also a CLI flag: --pipeline.model.<term>-<key>, e.g. --pipeline.model.depth-weight 0.5).
#
# Each term is multiplied by `weight`; it is off before `start` (training step) and then ramps
# linearly from 0 to `weight` over `ramp` steps. All image terms are averaged over pixels where the
# MVSA depth is valid (> 0, i.e. not sky / not invalid), weighted by the MVSA confidence (see below).
# Lengths are in nerfstudio units (the capture's units times the dataparser scale).

depth:
  # l1 (the official MVSAnywhere regulariser) | log_l1 | edge_aware_log_l1 | scale_invariant
  kind: l1
  weight: 0.25
  start: 0
  ramp: 100
  # edge_aware_log_l1 only: per-pixel weight exp(-edge_gamma * |grad image|), image in [0, 1]
  edge_gamma: 10.0

normal:
  # Gaussian normals (shortest scale axis, rendered) vs MVSA normals: L1 + (1 - cos)
  weight: 0.1
  start: 0
  ramp: 100

depth_normal:
  # normals from the rendered depth's gradients vs MVSA normals: L1 + (1 - cos), per pixel weighted
  # as in VCR-GauS by exp((cos(n_gaussian, n_mvsa) - 1) / temperature) (detached)
  weight: 0.1
  start: 0
  ramp: 100
  temperature: 0.2

flatten:
  # mean over Gaussians of the smallest scale (nerfstudio units), as the official regsplatfacto
  weight: 1.0
  start: 0
  ramp: 0

confidence:
  # pixels whose MVSA confidence is below `threshold` are ignored; with `soft`, the others are
  # weighted by their confidence (else all count 1)
  threshold: 0.0
  soft: true
