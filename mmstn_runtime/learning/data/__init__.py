"""Datasets for training and evaluating the localiser.

``readers`` turn a source (iBUG folder, AFLW sqlite, unlabelled folder, synthetic renders) into
records; ``dataset`` crops, resizes and flips them; ``schemes`` has the flip permutations.
"""
from mmstn_runtime.learning.data.dataset import (CROP_MODES, FaceDataset, ResumableSampler, collate_with_flips, crop_box,
                      crop_image, transform_points, transform_theta)
from mmstn_runtime.learning.data.readers import (AFLW_TABLES, DatasetError, Record, list_images, open_records,
                      read_aflw_sqlite, read_ibug_folder, read_synthetic, read_unlabelled_folder)
from mmstn_runtime.learning.data.schemes import (FLIP_PERMUTATIONS, OUTER_EYE_CORNERS, flip_landmarks, flip_permutation,
                      scheme_for_size)

__all__ = ["CROP_MODES", "FaceDataset", "ResumableSampler", "collate_with_flips", "crop_box",
           "crop_image", "transform_points", "transform_theta", "AFLW_TABLES", "DatasetError",
           "Record", "list_images", "open_records", "read_aflw_sqlite", "read_ibug_folder",
           "read_synthetic", "read_unlabelled_folder", "FLIP_PERMUTATIONS", "OUTER_EYE_CORNERS",
           "flip_landmarks", "flip_permutation", "scheme_for_size"]
