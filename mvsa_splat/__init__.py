"""mvsa-splat: MVSAnywhere depths and normals as priors for nerfstudio's Splatfacto."""

import os

# OpenMP worker threads spin while waiting for work; when the cores are shared (2-core machines,
# a second process) that spinning made CPU training ~20x slower. Must be set before torch loads
# libgomp, so it only helps when mvsa_splat is imported first (the CLI); `make` exports it too.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
