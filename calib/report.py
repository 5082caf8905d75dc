"""Calibration report image for the operator: residual heat map over the belt."""

from __future__ import annotations

import os

import cv2
import numpy as np
from numpy.typing import NDArray

from tofcell.calib.calibration import BeltCalibration
from tofcell.calib.errors import CalibrationError

RANGE_MM = 2.0


def render_report(
    cal: BeltCalibration, depth_m: NDArray[np.float32], amplitude: NDArray[np.float32] | None
) -> NDArray[np.uint8]:
    """BGR image (H + 90, W, 3): amplitude in grey, belt-surface residual (after the
    surface model) as a heat map over the belt region (blue -2 mm .. red +2 mm), the
    region outlined in green, and the quality figures printed below."""
    H, W = cal.camera.shape
    if amplitude is not None and np.isfinite(amplitude).any():
        a = np.nan_to_num(amplitude, nan=0.0)
        hi = float(np.percentile(a, 99)) or 1.0
        grey = np.clip(a / hi * 255, 0, 255).astype(np.uint8)
    else:
        grey = np.full((H, W), 64, np.uint8)
    img = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    resid_mm = cal.height_above_belt(depth_m) * 1000
    region = cal.region_mask()
    ok = region & np.isfinite(resid_mm)
    scaled = np.clip((np.nan_to_num(resid_mm) + RANGE_MM) / (2 * RANGE_MM) * 255, 0, 255)
    heat = cv2.applyColorMap(scaled.astype(np.uint8), cv2.COLORMAP_JET)
    img[ok] = heat[ok]
    poly = np.round(cal.pixel_polygon).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(img, [poly], True, (0, 255, 0), 2)
    panel = np.zeros((90, W, 3), np.uint8)
    q = cal.quality
    n = cal.plane.normal
    lines = [
        f"plane n_cam=({n[0]:+.4f},{n[1]:+.4f},{n[2]:+.4f})  distance {cal.plane.offset:.4f} m"
        f"  tilt {q['tilt_deg']:.2f} deg",
        f"plane rms {q['plane_rms_mm']:.2f} mm  after surface model {q['surface_rms_mm']:.2f} mm"
        f"  inliers {q['inlier_share']:.1%}",
        f"belt width {cal.belt_width_m * 1000:.1f} mm   residual colour: -{RANGE_MM:.0f} mm (blue)"
        f" .. +{RANGE_MM:.0f} mm (red)",
    ]
    for i, text in enumerate(lines):
        cv2.putText(
            panel,
            text,
            (8, 24 + 28 * i),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
    bar = cv2.applyColorMap(np.linspace(0, 255, W).astype(np.uint8)[None, :], cv2.COLORMAP_JET)
    panel[-6:] = np.repeat(bar, 6, axis=0)
    return np.vstack([img, panel])


def encode_report(path: str | os.PathLike[str], image: NDArray[np.uint8]) -> bytes:
    """The image encoded by the file name's extension (``.png``)."""
    try:
        ok, buf = cv2.imencode(os.path.splitext(os.fspath(path))[1] or ".png", image)
    except cv2.error:
        ok = False
    if not ok:
        raise CalibrationError(f"{path}: cannot write the report image (use a .png name)")
    return bytes(buf.tobytes())


def write_report(path: str | os.PathLike[str], image: NDArray[np.uint8]) -> None:
    """Write the image through :mod:`tofcell.hw.files` (an existing file is replaced
    only by the complete new one)."""
    from tofcell.hw.files import write_bytes

    write_bytes(path, encode_report(path, image))
