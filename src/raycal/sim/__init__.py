"""Simulated cameras (ray-traced mirrors are models too), scene and pose generators, rendering, presets."""
