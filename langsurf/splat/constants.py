"""Numbers that the Python code and the C++ kernels in csrc/ share, defined here once.

`kernels.py` passes them to the compiler as `-DLANGSURF_<NAME>=<value>` macros (floats by `repr`, which
round-trips exactly), so each kernel reads them as `constexpr` values and the build changes with them.
"""

from __future__ import annotations

# Rasterizer (rasterize.py's contract; _torch_impl.py, _gsplat.py and csrc/rasterize.cpp)
TILE = 16  # px, side of a square screen tile (csrc/rasterize.cpp's vector code assumes 16)
ALPHA_MIN = 1.0 / 255.0  # a Gaussian contributes to a pixel where its alpha >= this
ALPHA_MAX = 0.99  # a Gaussian's alpha at a pixel is clamped at this
T_MIN = 1e-4  # compositing stops before the Gaussian that would bring the transmittance below this
EPS2D = 0.3  # px², 3DGS's low-pass dilation of the 2D covariance (gsplat's `eps2d`)
CLIP_MARGIN = 0.3  # the EWA Jacobian clamps x/z, y/z at (1 + this) x the half field of view
NEAR = 0.01  # default near plane (camera z) of a RenderCamera
FAR = 1e10  # default far plane

# SSIM (losses.py's _ssim_torch and csrc/ssim.cpp)
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2

# Which constants each kernel in csrc/ reads.
KERNEL_CONSTANTS = {
    "rasterize.cpp": {"TILE": TILE, "ALPHA_MIN": ALPHA_MIN, "ALPHA_MAX": ALPHA_MAX, "T_MIN": T_MIN, "EPS2D": EPS2D,
                      "CLIP_MARGIN": CLIP_MARGIN},
    "ssim.cpp": {"SSIM_C1": SSIM_C1, "SSIM_C2": SSIM_C2},
}  # fmt: skip
