"""Gaussian splatting: the rasterizer (`rasterize`), its backends, and the Gaussian model's helpers."""
