"""Vectorized multi-agent environments with ground-truth safety (numpy only, no torch)."""
