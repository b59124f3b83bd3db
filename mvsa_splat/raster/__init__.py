"""A pure-PyTorch tile rasteriser with gsplat's `rasterization` signature (CPU training)."""
