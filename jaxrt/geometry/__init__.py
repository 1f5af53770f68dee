"""Geometry: transforms and bounds (numpy, host) and intersection kernels (jax, device)."""
