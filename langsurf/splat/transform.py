"""A rigid-plus-scale transform of Gaussians: positions, covariances (quaternions, scales) and SH colours.

x' = s R x + t. Each covariance R_i S_i^2 R_i^T becomes (R R_i)(s S_i)^2 (R R_i)^T: the quaternion is
left-multiplied by R's, the log-scales grow by log s. A Gaussian's colour seen from direction d after the
rotation must be its old colour seen from R^T d; real SH bands are closed under rotation, so the coefficients
map by a (K x K) matrix M with Y(d) M = Y(R^T d), solved here by least squares over many directions with the
same `eval_sh` the rasterizer uses (exact to float precision, any degree 0-3, no Wigner formulas to get wrong).
"""

from __future__ import annotations

import numpy as np
import torch

from langsurf.splat.sh import eval_sh


def rotation_matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """[3, 3] rotation -> [4] unit quaternion w x y z."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(r).as_quat()
    return np.array([w, x, y, z])


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of quaternions w x y z; a [4] or [N, 4], b [N, 4] -> [N, 4]."""
    aw, ax, ay, az = np.moveaxis(np.broadcast_to(a, b.shape), -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)  # fmt: skip


def _basis(degree: int, dirs: np.ndarray) -> np.ndarray:
    """[D, K] real SH basis values at unit directions [D, 3] (K = (degree + 1)^2)."""
    k = (degree + 1) ** 2
    d = torch.as_tensor(dirs, dtype=torch.float64)
    cols = []
    for i in range(k):
        c = torch.zeros(len(d), k, 3, dtype=torch.float64)
        c[:, i, 0] = 1.0
        cols.append(eval_sh(degree, c, d)[:, 0])
    return torch.stack(cols, dim=1).numpy()


def sh_rotation(degree: int, r: np.ndarray) -> np.ndarray:
    """[K, K] matrix M: coefficients c [K] of a colour become M @ c after rotating it by r [3, 3]."""
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(256, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    a, b = _basis(degree, dirs), _basis(degree, dirs @ r)  # dirs @ r: each row is R^T d
    m, *_ = np.linalg.lstsq(a, b, rcond=None)
    return m


def transform(
    means: np.ndarray,  # [N, 3]
    quats: np.ndarray,  # [N, 4] w x y z
    log_scales: np.ndarray,  # [N, 3]
    sh: np.ndarray,  # [N, K, 3] DC first
    r: np.ndarray,  # [3, 3] rotation
    t: np.ndarray,  # [3]
    s: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(means, quats, log_scales, sh) after x' = s R x + t."""
    degree = int(round(np.sqrt(sh.shape[1]))) - 1
    m = sh_rotation(degree, r)
    new_sh = np.einsum("kj,njc->nkc", m, sh.astype(np.float64))
    new_quats = quat_multiply(rotation_matrix_to_quat(r), quats / np.linalg.norm(quats, axis=1, keepdims=True))
    return (
        (s * means @ r.T + t).astype(np.float32), new_quats.astype(np.float32),
        (log_scales + np.log(s)).astype(np.float32), new_sh.astype(np.float32),
    )
