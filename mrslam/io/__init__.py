"""Dataset readers (KITTI odometry, EuRoC ASL) and trajectory writers.

The names below are imported on first use (PEP 562): importing a submodule (``mrslam.io.atomic``, which the
configuration needs) does not load the readers' cv2, yaml and scipy."""

import importlib

_LAZY = {"StereoCalib": "common", "StereoFrame": "common", "parse_frame_range": "common", "read_grey": "common",
         "EurocSequence": "euroc", "KittiSequence": "kitti", "Trajectory": "trajectory", "read_kitti": "trajectory",
         "read_tum": "trajectory", "write_kitti": "trajectory", "write_tum": "trajectory"}


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(f"mrslam.io.{_LAZY[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def open_sequence(kitti: str | None = None, sequence: str | None = None, euroc: str | None = None, bag=None):
    """Open a KITTI sequence (root + sequence), an EuRoC folder or a ROS 2 bag (``bag``: a
    :class:`mrslam.io.bag.BagSpec`)."""
    from mrslam.errors import DatasetError
    from mrslam.io.euroc import EurocSequence
    from mrslam.io.kitti import KittiSequence

    if sum(map(bool, (kitti, euroc, bag))) > 1:
        raise DatasetError("give one of --kitti ROOT --sequence SEQ, --euroc DIR or --bag PATH, not several")
    if bag:
        from mrslam.io.bag import BagSequence

        return BagSequence.open(bag)
    if kitti:
        if sequence is None:
            raise DatasetError("--kitti needs --sequence SEQ")
        return KittiSequence.open(kitti, sequence)
    if euroc:
        return EurocSequence.open(euroc)
    raise DatasetError("no dataset given: use --kitti ROOT --sequence SEQ, --euroc DIR or --bag PATH")


__all__ = [
    "EurocSequence",
    "KittiSequence",
    "StereoCalib",
    "StereoFrame",
    "Trajectory",
    "open_sequence",
    "parse_frame_range",
    "read_grey",
    "read_kitti",
    "read_tum",
    "write_kitti",
    "write_tum",
]
