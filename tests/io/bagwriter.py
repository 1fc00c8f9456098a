"""Test helper: write camera images into a ROS 2 bag with rosbags' Writer (independent of the reader under test)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def _header(T, t_ns: int, frame_id: str):
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000)),
        frame_id=frame_id)


def image_msg(T, t_ns: int, img: np.ndarray, kind: str = "mono8"):
    """``kind``: an Image encoding (mono8, rgb8, bgr8, rgba8, mono16) or "png"/"jpg" for a CompressedImage."""
    if kind in ("png", "jpg"):
        ok, buf = cv2.imencode(f".{kind}", img)
        assert ok
        return T["sensor_msgs/msg/CompressedImage"](header=_header(T, t_ns, "cam"), format=kind,
                                                     data=np.frombuffer(buf.tobytes(), np.uint8))
    if kind == "mono8":
        data = img
    elif kind == "mono16":
        data = img.astype(np.uint16).view(np.uint8).reshape(img.shape[0], -1)
    else:
        data = cv2.cvtColor(img, {"rgb8": cv2.COLOR_GRAY2RGB, "bgr8": cv2.COLOR_GRAY2BGR,
                                  "rgba8": cv2.COLOR_GRAY2RGBA}[kind]).reshape(img.shape[0], -1)
    h, step = data.shape
    return T["sensor_msgs/msg/Image"](header=_header(T, t_ns, "cam"), height=h, width=img.shape[1], encoding=kind,
                                       is_bigendian=0, step=step, data=np.ascontiguousarray(data).reshape(-1))


def info_msg(T, t_ns: int, P: np.ndarray, w: int, h: int):
    return T["sensor_msgs/msg/CameraInfo"](
        header=_header(T, t_ns, "cam"), height=h, width=w, distortion_model="plumb_bob", d=np.zeros(5),
        k=np.asarray(P[:3, :3], np.float64).reshape(-1), r=np.eye(3).reshape(-1),
        p=np.asarray(P, np.float64).reshape(-1), binning_x=0, binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def write_bag(out: Path, storage: str, frames, kind: str = "mono8", infos=None, left="/cam0/image_raw",
              right="/cam1/image_raw", right_offset_ns: int = 0, extra=()) -> Path:
    """frames: [(t_ns, left image, right image or None)]; infos: (P_left, P_right or None, w, h) written as
    /cam0/camera_info and /cam1/camera_info; log time = header stamp (+ offset for the right camera)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    mt = "sensor_msgs/msg/CompressedImage" if kind in ("png", "jpg") else "sensor_msgs/msg/Image"
    with Writer(out, version=9, storage_plugin=plugin) as w:
        cl = w.add_connection(left, mt, typestore=ts)
        cr = w.add_connection(right, mt, typestore=ts) if frames and frames[0][2] is not None else None
        ci = None
        if infos is not None:
            ci = [w.add_connection("/cam0/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)]
            if infos[1] is not None:
                ci.append(w.add_connection("/cam1/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts))
        for topic, msgtype in extra:
            w.add_connection(topic, msgtype, typestore=ts)
        for t, li, ri in frames:
            if ci is not None:
                for c, P in zip(ci, infos[:2], strict=False):
                    m = info_msg(T, t, P, infos[2], infos[3])
                    w.write(c, t, ts.serialize_cdr(m, m.__msgtype__))
            m = image_msg(T, t, li, kind)
            w.write(cl, t, ts.serialize_cdr(m, m.__msgtype__))
            if cr is not None:
                m = image_msg(T, t + right_offset_ns, ri, kind)
                w.write(cr, t + right_offset_ns, ts.serialize_cdr(m, m.__msgtype__))
    return out
