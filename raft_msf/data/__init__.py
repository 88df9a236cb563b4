"""Datasets and file formats: KITTI PNG codecs, calibration, KITTI raw and Scene Flow 2015 readers,
splits, augmentation, loaders and synthetic KITTI-format scenes."""

from .calibration import (
    KITTI_2015_DATE_BY_WIDTH,
    KITTI_2015_INTRINSICS_BY_WIDTH,
    KITTI_RAW_IMAGE_SIZE_BY_DATE,
    KITTI_RAW_INTRINSICS_BY_DATE,
    baseline_from_calib,
    image_size_from_calib,
    intrinsics_from_calib,
    kitti2015_intrinsics_for_width,
    projection_from_calib,
    read_calib_cam_to_cam,
    write_calib_cam_to_cam,
)
from .augmentation import ResizeOnly, SceneFlowAugmentation, resize_only
from .kitti2015 import Kitti2015Dataset, Kitti2015Error, Kitti2015Sample
from .kitti_raw import KittiRawDataset
from .loader import make_train_loader
from .splits import EIGEN_TEST_DRIVES, KITTI2015_DRIVES, generate_kitti_split, read_eigen_test_list, read_pair_list, write_split
from .kitti_png import (
    read_disparity_png,
    read_flow_png,
    read_image,
    write_disparity_png,
    write_flow_png,
    write_image,
)
from .synthetic import (
    SyntheticConfig,
    SyntheticScene,
    make_scene,
    make_synthetic,
    render_frame,
    render_gt,
    render_pair,
    synthetic_intrinsics,
)
