"""Synthetic captures with ground truth (`mvsa_splat synth`) and the Middlebury motorcycle."""
