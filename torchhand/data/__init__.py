"""Dataset and depth-image I/O. Everything returned is in mm and the OpenCV camera frame."""
from .convention import msra_to_opencv, opencv_to_msra
from .datasets import DATASETS, open_dataset, open_msra14
from .depth_io import DepthSequence, clean_depth, natural_key, read_depth, read_depth_sequence
from .msra14 import (
    MSRA14_CAMERA,
    MSRA14_SUBJECT_SCALES,
    DatasetError,
    MSRA14Subject,
    depth_filename,
    open_subject,
    read_depth_bin,
    read_joints,
    write_depth_bin,
    write_joints,
    write_subject,
)
from .sequence import HandSequence

__all__ = [
    "DATASETS",
    "open_dataset",
    "open_msra14",
    "HandSequence",
    "msra_to_opencv",
    "opencv_to_msra",
    "DatasetError",
    "MSRA14Subject",
    "MSRA14_CAMERA",
    "MSRA14_SUBJECT_SCALES",
    "open_subject",
    "write_subject",
    "read_joints",
    "write_joints",
    "read_depth_bin",
    "write_depth_bin",
    "depth_filename",
    "read_depth",
    "read_depth_sequence",
    "DepthSequence",
    "clean_depth",
    "natural_key",
]
