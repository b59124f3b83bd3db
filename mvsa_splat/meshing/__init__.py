"""Meshes from trained splats or depth maps, and their comparison with a reference."""
