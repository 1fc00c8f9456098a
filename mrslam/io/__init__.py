"""Dataset readers (KITTI odometry, EuRoC ASL) and trajectory writers."""

from mrslam.io.common import StereoCalib, StereoFrame, parse_frame_range, read_grey
from mrslam.io.euroc import EurocSequence
from mrslam.io.kitti import KittiSequence
from mrslam.io.trajectory import Trajectory, read_kitti, read_tum, write_kitti, write_tum


def open_sequence(kitti: str | None = None, sequence: str | None = None, euroc: str | None = None):
    """Open a KITTI sequence (root + sequence) or an EuRoC folder."""
    from mrslam.errors import DatasetError

    if kitti and euroc:
        raise DatasetError("give either --kitti ROOT --sequence SEQ or --euroc DIR, not both")
    if kitti:
        if sequence is None:
            raise DatasetError("--kitti needs --sequence SEQ")
        return KittiSequence.open(kitti, sequence)
    if euroc:
        return EurocSequence.open(euroc)
    raise DatasetError("no dataset given: use --kitti ROOT --sequence SEQ or --euroc DIR")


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
