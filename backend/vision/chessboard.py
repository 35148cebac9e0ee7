"""Stereo calibration from chessboard image pairs (OpenCV calibrateCamera → stereoCalibrate → stereoRectify).

`board` is the count of *inner* corners (columns, rows), `square_m` the side of one square in
metres, so T comes out in metres as DESIGN.md's calibration file wants. Each eye is calibrated on
its own first (better conditioned than a joint solve from scratch), then the pair is solved with
the intrinsics fixed.
"""
from __future__ import annotations

import cv2
import numpy as np

from backend.vision.calibration import CalibrationError, StereoCalibration


def chessboard_texture(board=(9, 6), square_px: int = 40) -> np.ndarray:
    """A BGR chessboard with `board` inner corners and a one-square white margin."""
    cols, rows = board[0] + 1, board[1] + 1
    img = np.full(((rows + 2) * square_px, (cols + 2) * square_px, 3), 255, np.uint8)
    for r in range(rows):
        for c in range(cols):
            if (r + c) % 2 == 0:
                y, x = (r + 1) * square_px, (c + 1) * square_px
                img[y:y + square_px, x:x + square_px] = 0
    return img


def find_corners(image: np.ndarray, board) -> np.ndarray | None:
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    ok, corners = cv2.findChessboardCorners(grey, tuple(board),
                                            cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    return cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1), crit)


def calibrate_stereo(pairs, board=(9, 6), square_m: float = 0.025) -> tuple[StereoCalibration, dict]:
    """(calibration, report) from a list of (left_bgr, right_bgr) views of a chessboard."""
    if square_m <= 0:
        raise CalibrationError("square size must be positive")
    obj = np.zeros((board[0] * board[1], 3), np.float32)
    obj[:, :2] = np.mgrid[0:board[0], 0:board[1]].T.reshape(-1, 2) * square_m
    objs, pts_l, pts_r = [], [], []
    size = None
    used = 0
    for left, right in pairs:
        if left.shape[:2] != right.shape[:2]:
            raise CalibrationError("left and right images differ in size")
        if size is None:
            size = (left.shape[1], left.shape[0])
        elif (left.shape[1], left.shape[0]) != size:
            raise CalibrationError("all calibration images must have the same size")
        cl, cr = find_corners(left, board), find_corners(right, board)
        if cl is None or cr is None:
            continue
        objs.append(obj)
        pts_l.append(cl)
        pts_r.append(cr)
        used += 1
    if used < 4:
        raise CalibrationError(f"the chessboard ({board[0]}x{board[1]} inner corners) was found in both "
                               f"images of only {used} pair(s); at least 4 are needed")
    rms_l, K1, D1, _, _ = cv2.calibrateCamera(objs, pts_l, size, None, None)
    rms_r, K2, D2, _, _ = cv2.calibrateCamera(objs, pts_r, size, None, None)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-6)
    out = cv2.stereoCalibrate(objs, pts_l, pts_r, K1, D1, K2, D2, size, criteria=crit,
                              flags=cv2.CALIB_FIX_INTRINSIC)
    rms, K1, D1, K2, D2, R, T = out[:7]
    calib = StereoCalibration(size[0], size[1], K1, D1, K2, D2, R, np.asarray(T).reshape(3))
    _ = calib.P2  # runs stereoRectify: fails early on a degenerate result
    return calib, {"pairs_used": used, "pairs_total": len(pairs), "rms_px": float(rms),
                   "left_rms_px": float(rms_l), "right_rms_px": float(rms_r),
                   "baseline_m": float(np.linalg.norm(calib.T))}
