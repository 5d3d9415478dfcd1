"""The Gaussian model: raw (pre-activation) parameters as plain tensors, their activations, initialisation.

Parametrisation as in 3DGS: log-scales, unnormalised wxyz quaternions, logit opacity, spherical-harmonic
colour coefficients split into the DC term and the rest. Stages 2 and 3 add per-Gaussian feature vectors
(`lang`, `ins`), created with `add_feature`. `PARAM_NAMES` is the one list of parameter names: the optimiser,
densification, the PLY and the checkpoint all iterate over the parameters present in `Gaussians.params`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from langsurf.errors import LangsurfError
from langsurf.splat.sh import rgb_to_sh

# Order matters only for printing; every consumer looks parameters up by name.
PARAM_NAMES = ("means", "log_scales", "quats", "opacity_logits", "sh_dc", "sh_rest", "lang", "ins")
FEATURE_NAMES = ("lang", "ins")


def num_sh_bases(degree: int) -> int:
    return (degree + 1) ** 2


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """[N, 4] wxyz (any non-zero norm) -> [N, 3, 3] rotation matrices; column k is the Gaussian's local axis k."""
    w, x, y, z = (quats / quats.norm(dim=-1, keepdim=True)).unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(-1, 3, 3)  # fmt: skip


@dataclass
class Gaussians:
    """N Gaussians; `params` holds the raw parameters, the properties their activated values.

    params["means"]           [N, 3] world position
    params["log_scales"]      [N, 3] log of the standard deviations along the local axes
    params["quats"]           [N, 4] rotation, wxyz, not necessarily normalised
    params["opacity_logits"]  [N]    logit of the opacity
    params["sh_dc"]           [N, 1, 3] SH degree-0 coefficient
    params["sh_rest"]         [N, K-1, 3] higher SH coefficients, K = (sh_degree + 1)^2
    params["lang"], ["ins"]   [N, C] optional feature vectors of any width C (stages 2 and 3)
    """

    params: nn.ParameterDict
    sh_degree: int

    def __len__(self) -> int:
        return int(self.params["means"].shape[0])

    @property
    def means(self) -> Tensor:  # [N, 3]
        return self.params["means"]

    @property
    def scales(self) -> Tensor:  # [N, 3]
        return torch.exp(self.params["log_scales"])

    @property
    def quats(self) -> Tensor:  # [N, 4] normalised wxyz
        return nn.functional.normalize(self.params["quats"], dim=-1)

    @property
    def opacities(self) -> Tensor:  # [N]
        return torch.sigmoid(self.params["opacity_logits"])

    @property
    def sh(self) -> Tensor:  # [N, K, 3]
        return torch.cat([self.params["sh_dc"], self.params["sh_rest"]], dim=1)

    def features(self) -> list[str]:
        return [name for name in FEATURE_NAMES if name in self.params]

    def add_feature(self, name: str, values: Tensor) -> None:
        """Add (or replace) a per-Gaussian feature vector `values` [N, C]."""
        if name not in FEATURE_NAMES:
            raise LangsurfError(f"unknown Gaussian feature {name!r}: use one of {', '.join(FEATURE_NAMES)}")
        self.params[name] = nn.Parameter(values.to(self.means).clone())

    @staticmethod
    def from_tensors(tensors: dict[str, Tensor], sh_degree: int) -> "Gaussians":
        unknown = set(tensors) - set(PARAM_NAMES)
        if unknown:
            raise LangsurfError(
                f"unknown Gaussian parameters {sorted(unknown)}: expected some of {', '.join(PARAM_NAMES)}; "
                "was the file written by another tool or version?"
            )
        params = nn.ParameterDict({name: nn.Parameter(tensors[name].detach().float().clone()) for name in PARAM_NAMES if name in tensors})
        return Gaussians(params, sh_degree)


def init_from_points(
    xyz: np.ndarray,  # [P, 3] world
    rgb: np.ndarray,  # [P, 3] uint8 or float in [0, 1]
    sh_degree: int,
    init_opacity: float = 0.1,
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
    random_points: int = 10_000,
    seed: int = 0,
    orient: bool = False,
) -> Gaussians:
    """Initialise as 3DGS does: one isotropic Gaussian per point, scale = mean distance to its 3 nearest
    neighbours, identity rotation, opacity `init_opacity`, colour from the point.

    With `orient` (for the flatten loss), each Gaussian's third axis is instead the normal of the plane through
    its 8 nearest points (PCA) and that axis starts at half the scale: the flatten loss, which shrinks the
    shortest axis, then flattens along the local surface normal rather than along the same world axis for all.
    With no points, `random_points` uniform points in `bounds` (lo [3], hi [3]) with random colours.
    """
    from scipy.spatial import cKDTree  # scipy only here: the rasterizer backends import this module
    from scipy.spatial.transform import Rotation

    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    rgb = np.asarray(rgb).reshape(-1, 3)
    colours = rgb.astype(np.float64) / 255.0 if rgb.dtype == np.uint8 else rgb.astype(np.float64)
    if len(xyz) == 0:
        if bounds is None:
            raise LangsurfError("no points to initialise the Gaussians from and no bounds to draw random points in: pass bounds")
        rng = np.random.default_rng(seed)
        lo, hi = (np.asarray(b, dtype=np.float64) for b in bounds)
        xyz = lo + rng.random((random_points, 3)) * (hi - lo)
        colours = rng.random((random_points, 3))
    n = len(xyz)
    if n > 1:
        k = min(4, n)
        dist, _ = cKDTree(xyz).query(xyz, k=k)
        mean_dist = np.mean(dist[:, 1:] ** 2, axis=1) ** 0.5  # 3DGS: sqrt of the mean squared distance
    else:
        mean_dist = np.ones(1)
    mean_dist = np.maximum(mean_dist, 1e-7)
    k_sh = num_sh_bases(sh_degree)
    log_scales = np.repeat(np.log(mean_dist)[:, None], 3, axis=1)
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    if orient and n >= 8:
        _, idx = cKDTree(xyz).query(xyz, k=8)
        local = xyz[idx] - xyz[idx].mean(axis=1, keepdims=True)  # [n, 8, 3]
        _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", local, local))  # ascending eigenvalues
        rot = np.stack([vecs[:, :, 2], vecs[:, :, 1], vecs[:, :, 0]], axis=2)  # columns: tangents, normal
        rot[:, :, 2] = np.cross(rot[:, :, 0], rot[:, :, 1])  # a proper rotation (det +1)
        xyzw = Rotation.from_matrix(rot).as_quat()
        quats = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
        log_scales[:, 2] -= np.log(2.0)
    tensors = {
        "means": torch.from_numpy(xyz).float(),
        "log_scales": torch.from_numpy(log_scales).float(),
        "quats": torch.from_numpy(quats).float(),
        "opacity_logits": torch.full((n,), math.log(init_opacity / (1 - init_opacity))),
        "sh_dc": rgb_to_sh(torch.from_numpy(colours).float())[:, None, :],
        "sh_rest": torch.zeros(n, k_sh - 1, 3),
    }
    return Gaussians.from_tensors(tensors, sh_degree)
