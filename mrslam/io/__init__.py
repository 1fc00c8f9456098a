"""Dataset readers (KITTI odometry, EuRoC ASL) and trajectory writers."""

from mrslam.io.common import StereoCalib, StereoFrame, parse_frame_range, read_grey
from mrslam.io.euroc import EurocSequence
from mrslam.io.kitti import KittiSequence
from mrslam.io.trajectory import Trajectory, read_kitti, read_tum, write_kitti, write_tum


def open_sequence(kitti: str | None = None, sequence: str | None = None, euroc: str | None = None, bag=None):
    """Open a KITTI sequence (root + sequence), an EuRoC folder or a ROS 2 bag (``bag``: a
    :class:`mrslam.io.bag.BagSpec`)."""
    from mrslam.errors import DatasetError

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
