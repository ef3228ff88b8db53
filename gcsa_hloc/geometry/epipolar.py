"""Epipolar geometry (numpy): fundamental matrices and Sampson errors of matches.

The Sampson error of a match is its first-order distance to the epipolar constraint of the
known relative pose, in pixels; it scores ground-truth pairs (`ground_truth`) and verifies
the matches of the map before triangulation (`triangulation`).
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Mapping, Sequence

import numpy as np

from ..errors import FormatError
from .poses import invert_pose

if TYPE_CHECKING:
    import pycolmap

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices (..., 3, 3) of vectors (..., 3)."""
    v = np.asarray(v, np.float64)
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [z, -v[..., 2], v[..., 1], v[..., 2], z, -v[..., 0], -v[..., 1], v[..., 0], z], -1
    ).reshape(v.shape[:-1] + (3, 3))


def fundamental_matrix(
    K0: np.ndarray, K1: np.ndarray, cam0_to_world: np.ndarray, cam1_to_world: np.ndarray
) -> np.ndarray:
    """F with x1^T F x0 = 0 for pixels x0 in camera 0 and x1 in camera 1 (batched).

    F = K1^-T [t]x R K0^-1 with (R, t) the pose of camera 0 in camera 1 (cam1_from_cam0).
    """
    rel = invert_pose(cam1_to_world) @ np.asarray(cam0_to_world, np.float64)
    E = skew(rel[..., :3, 3]) @ rel[..., :3, :3]
    return np.swapaxes(np.linalg.inv(K1), -1, -2) @ E @ np.linalg.inv(K0)


def sampson_error_sq(F: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """Squared Sampson distances (..., M) in pixels^2 of correspondences x0 <-> x1 (..., M, 2).

    Pixels must be in the same convention as the intrinsics used to build F.
    """
    h0 = np.concatenate([x0, np.ones(x0.shape[:-1] + (1,))], -1)
    h1 = np.concatenate([x1, np.ones(x1.shape[:-1] + (1,))], -1)
    Fx0 = np.einsum("...ij,...mj->...mi", F, h0)
    Ftx1 = np.einsum("...ji,...mj->...mi", F, h1)
    num = np.einsum("...mi,...mi->...m", h1, Fx0) ** 2
    den = Fx0[..., 0] ** 2 + Fx0[..., 1] ** 2 + Ftx1[..., 0] ** 2 + Ftx1[..., 1] ** 2
    return num / np.maximum(den, 1e-12)


def ideal_pixels(camera: pycolmap.Camera, keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """K (3, 3) and the keypoints (hloc convention, (N, 2)) as undistorted COLMAP pixels for K.

    hloc keypoints are shifted by +0.5 to COLMAP's convention, the one of the intrinsics;
    distorted models are undistorted through `cam_from_img`.
    """
    K = np.asarray(camera.calibration_matrix(), np.float64)
    x = np.asarray(keypoints, np.float64) + 0.5
    if camera.model_name not in PINHOLE_MODELS and len(x):
        n = np.asarray(camera.cam_from_img(x), np.float64)
        x = n @ K[:2, :2].T + K[:2, 2]
    return K, x


def flat_sampson_errors(
    K0: np.ndarray, K1: np.ndarray, cam0_to_world: np.ndarray, cam1_to_world: np.ndarray,
    owner: np.ndarray, x0: np.ndarray, x1: np.ndarray, chunk: int = 1 << 20,
) -> np.ndarray:
    """eps^2 (T,) of matches x0 <-> x1 (T, 2) (undistorted COLMAP pixels), match t belonging
    to pair owner[t] whose intrinsics (P, 3, 3) and camera-to-world poses (P, 4, 4) are given."""
    F = fundamental_matrix(K0, K1, cam0_to_world, cam1_to_world)
    eps2 = np.empty(len(owner))
    for s in range(0, len(owner), chunk):
        e = s + chunk
        eps2[s:e] = sampson_error_sq(F[owner[s:e]], x0[s:e, None], x1[s:e, None])[:, 0]
    return eps2


def sampson_errors_of_matches(
    pairs: Sequence[tuple[str, str]],
    owner: np.ndarray,
    idx0: np.ndarray,
    idx1: np.ndarray,
    keypoints: Mapping[str, tuple[np.ndarray, float]],
    cameras: Mapping[str, pycolmap.Camera],
    cam_to_world: Mapping[str, np.ndarray],
    source: Path | str = "the matches",
    chunk: int = 1 << 20,
) -> np.ndarray:
    """Squared Sampson errors eps^2 (T,) in pixels^2 of flat matches under the known poses.

    Match t links keypoint idx0[t] of pairs[owner[t]][0] to idx1[t] of pairs[owner[t]][1]
    (`io.read_matches_flat`); `keypoints` is `io.read_keypoints` output. FormatError, naming
    `source` (the matches file), for a match beyond the keypoints of its image.
    """
    if not len(pairs):
        return np.zeros(0)
    names = sorted({n for p in pairs for n in p})
    index = {n: i for i, n in enumerate(names)}
    sizes = np.array([len(keypoints[n][0]) for n in names], np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    Ks, pixels = zip(*(ideal_pixels(cameras[n], keypoints[n][0]) for n in names))
    pixels = np.concatenate(pixels)
    a = np.array([index[p[0]] for p in pairs], np.int64)
    b = np.array([index[p[1]] for p in pairs], np.int64)
    for idx, side, what in ((idx0, a, 0), (idx1, b, 1)):
        bad = idx >= sizes[side[owner]]
        if bad.any():
            i = int(np.argmax(bad))
            pair = pairs[owner[i]]
            raise FormatError(
                f"Matches of pair {pair} in {source} reference keypoint {idx[i]} of "
                f"{pair[what]}, which has only {sizes[side[owner[i]]]} keypoints."
            )
    K = np.stack(Ks)
    T = np.stack([np.asarray(cam_to_world[n], np.float64) for n in names])
    x0 = pixels[offsets[a[owner]] + idx0]
    x1 = pixels[offsets[b[owner]] + idx1]
    return flat_sampson_errors(K[a], K[b], T[a], T[b], owner, x0, x1, chunk)
