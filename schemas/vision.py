"""Vision messages: the rotated pixel box, one detection, one frame of detections."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from schemas.base import KeyChunk, Message, WireModel

Vec3 = tuple[float, float, float]
MAX_DETECTIONS = 4096  # a hard bound of the model; `[limits] max_detections` is the cell's own (smaller) one


class PixelBox(WireModel):
    """The rotated box of a detection in the (distorted, as captured) image, cv2.RotatedRect style."""

    u: float  # centre column, px
    v: float  # centre row, px
    w: float = Field(ge=0)  # px
    h: float = Field(ge=0)  # px
    angle_deg: float  # rotation of the box, degrees, OpenCV's convention


class Detection(WireModel):
    """One object seen in one frame, in the frame's `frame_id`.

    `position_m` is the centre of the seen face; `yaw_rad` the angle about the frame's +z from its
    +x axis to the object's width direction, counter-clockwise about +z.
    """

    label: KeyChunk
    position_m: Vec3
    yaw_rad: float
    confidence: float = Field(ge=0.0, le=1.0)
    settled: bool
    pixel_box: PixelBox
    width_m: float | None = None  # measured width of the seen face; the learned detector: the footprint's length
    height_m: float | None = None  # the learned detector: the footprint's width (across `yaw_rad`, the long axis)
    track_id: int | None = None  # stable id of the temporal filter's track


class DetectionFrame(Message):
    """Every processed camera frame, published on `pickcell/{cell_id}/vision/detections`."""

    camera_id: KeyChunk
    seq: int = Field(ge=0)
    frame_id: Literal["camera", "workspace"]
    source: str = Field(max_length=512)
    detections: tuple[Detection, ...] = Field(default=(), max_length=MAX_DETECTIONS)
