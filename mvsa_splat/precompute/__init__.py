"""`mvsa_splat precompute`: MVSA (or weights-free) depth, normals and confidence for every view.

`run` is the command line and the orchestration, `phases` the two resumable phases, `estimator` the
model side, `maps_folder` the files on disk.
"""
