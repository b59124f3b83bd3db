"""`python -m mvsa_splat ...` (what torchrun launches for multi-process precompute)."""

from mvsa_splat.cli import main

main()
