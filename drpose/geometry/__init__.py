"""Geometry core: pure-PyTorch, batched, device-agnostic point-cloud and pose operations.

Shapes are given in each function's docstring; tensors follow the input's device/dtype.
"""

from .backproject import backproject, backproject_image, project
from .chamfer import chamfer_distance, nn_dist2
from .neighbors import ball_query, knn, pairwise_dist, radius_neighbors, three_nn_interpolate
from .ransac import RansacResult, ransac_stop_index, ransac_umeyama, ransac_umeyama_batch
from .sampling import farthest_point_sample, gather_points, grid_subsample
from .transforms import (
    apply_similarity,
    decompose_similarity,
    quaternion_to_matrix,
    random_rotation,
    rotation_about_y,
    rotation_angle_deg,
    rotation_to_y,
    similarity_matrix,
)
from .umeyama import umeyama, umeyama_is_degenerate

__all__ = [
    "RansacResult",
    "apply_similarity",
    "backproject",
    "backproject_image",
    "ball_query",
    "chamfer_distance",
    "decompose_similarity",
    "farthest_point_sample",
    "gather_points",
    "grid_subsample",
    "knn",
    "nn_dist2",
    "pairwise_dist",
    "project",
    "quaternion_to_matrix",
    "radius_neighbors",
    "random_rotation",
    "ransac_stop_index",
    "ransac_umeyama",
    "ransac_umeyama_batch",
    "rotation_about_y",
    "rotation_to_y",
    "rotation_angle_deg",
    "similarity_matrix",
    "three_nn_interpolate",
    "umeyama",
    "umeyama_is_degenerate",
]
