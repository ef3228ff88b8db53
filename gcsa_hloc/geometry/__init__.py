"""Geometry: pose algebra (`poses`, numpy), epipolar geometry and Sampson errors (`epipolar`,
numpy) and view overlap: headings, FoV sectors, frustums (`views`, batched torch)."""
from .epipolar import (PINHOLE_MODELS, flat_sampson_errors, fundamental_matrix, ideal_pixels,
                       sampson_error_sq, sampson_errors_of_matches, skew)
from .poses import (invert_pose, pose_matrix, pose_to_qvec_tvec, qvec_to_rotmat,
                    rotation_error_deg, rotmat_to_qvec)
from .views import (camera_heading, fov_may_overlap, fov_overlap, fov_overlap_views,
                    frustum_planes, frustum_vertices, frustums_intersect, sector_overlap)

__all__ = [
    "PINHOLE_MODELS", "camera_heading", "flat_sampson_errors", "fov_may_overlap", "fov_overlap",
    "fov_overlap_views",
    "frustum_planes", "frustum_vertices", "frustums_intersect", "fundamental_matrix",
    "ideal_pixels", "invert_pose", "pose_matrix", "pose_to_qvec_tvec", "qvec_to_rotmat",
    "rotation_error_deg", "rotmat_to_qvec", "sampson_error_sq", "sampson_errors_of_matches",
    "sector_overlap", "skew",
]
