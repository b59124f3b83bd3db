"""mvsa-splat: MVSAnywhere depths and normals as priors for nerfstudio's Splatfacto."""

__version__ = "0.1.0"
