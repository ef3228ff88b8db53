"""Readers and writers for hloc's file formats (global/local features, matches, pairs, lists,
COLMAP models, results), and the safe file handling they share.

The layouts follow hloc 1.5 exactly, so files written here
are read by hloc's own utilities and the other way round. One module per kind of file:
`files` (atomic writes, locks, temporaries, text and npz reading), `h5` (locked reading,
listing, `H5Appender`), `features`, `matches`, `pairs`, `colmap`, and `results` (hloc's
results file, poses converted with `geometry`, which imports nothing of io).
"""
from .colmap import read_model, read_model_image_names
from .features import (check_features, check_keypoints, keypoint_counts, read_features,
                       read_global_descriptors, read_keypoints, write_global_descriptors)
from .files import (LOCK_SUFFIX, TMP_SUFFIX, atomic_path, atomic_paths, clean_temporaries,
                    ensure_space, locked, read_npz, temporary_path, text_lines)
from .h5 import (H5Appender, check_h5_output, h5_items, image_group, list_h5_names, opened_h5,
                 output_path, write_h5)
from .matches import (Held, find_pair, names_to_pair, names_to_pair_old, read_matches,
                      read_matches_flat)
from .pairs import (pairs_to_retrieval, read_image_list, read_pairs, unique_pairs, write_pairs,
                    write_top_pairs)
from .results import read_results, write_results

__all__ = [
    "H5Appender", "Held", "LOCK_SUFFIX", "TMP_SUFFIX", "atomic_path", "atomic_paths",
    "check_features", "check_h5_output", "check_keypoints", "clean_temporaries", "ensure_space",
    "find_pair", "h5_items", "image_group", "keypoint_counts", "list_h5_names", "locked",
    "names_to_pair", "names_to_pair_old", "opened_h5", "output_path", "pairs_to_retrieval",
    "read_features",
    "read_global_descriptors", "read_image_list", "read_keypoints", "read_matches",
    "read_matches_flat", "read_model", "read_model_image_names", "read_npz", "read_pairs",
    "read_results", "temporary_path", "text_lines", "unique_pairs", "write_global_descriptors",
    "write_h5", "write_pairs", "write_results", "write_top_pairs",
]
