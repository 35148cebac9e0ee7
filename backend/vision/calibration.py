"""Stereo calibration: the DESIGN.md calibration file, rectification, ROS camera_info import/export.

The file is OpenCV FileStorage YAML holding `image_width`, `image_height`, `K1`, `D1`, `K2`, `D2`,
`R`, `T` exactly as `cv2.stereoCalibrate` returns them: T in metres and x_right = R·x_left + T, so a
right camera `baseline` metres to the right of the left one has T = (−baseline, 0, 0).

After rectification both eyes share the rectified left optical frame (x right, y down, z forward)
rotated by R1 from the raw left optical frame; pixel rows are epipolar lines and a point at depth Z
has disparity u_left − u_right = fx·baseline / Z (paper eq. 2–4).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml


class CalibrationError(ValueError):
    """A calibration file that cannot be read or does not describe a stereo pair."""


def _as_matrix(value, shape, name) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.size != int(np.prod(shape)):
        raise CalibrationError(f"{name} must have {int(np.prod(shape))} elements, got {arr.size}")
    return arr.reshape(shape)


MAX_BASELINE_M = 2.0
MAX_IMAGE_PX = 65_536        # a side longer than any camera's: a typo (or DBL_MAX from a string)


@dataclass
class StereoCalibration:
    image_width: int
    image_height: int
    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    _rect: dict | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        self.image_width = int(self.image_width)
        self.image_height = int(self.image_height)
        if not (0 < self.image_width <= MAX_IMAGE_PX and 0 < self.image_height <= MAX_IMAGE_PX):
            raise CalibrationError(f"image_width and image_height must be 1..{MAX_IMAGE_PX} pixels, "
                                   f"got {self.image_width}x{self.image_height}")
        self.K1 = _as_matrix(self.K1, (3, 3), "K1")
        self.K2 = _as_matrix(self.K2, (3, 3), "K2")
        self.D1 = np.asarray(self.D1, dtype=np.float64).reshape(-1)
        self.D2 = np.asarray(self.D2, dtype=np.float64).reshape(-1)
        self.R = _as_matrix(self.R, (3, 3), "R")
        self.T = _as_matrix(self.T, (3,), "T")
        for name in ("K1", "K2", "R", "T", "D1", "D2"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise CalibrationError(f"{name} holds non-finite values")
        if self.D1.size not in (0, 4, 5, 8, 12, 14) or self.D2.size not in (0, 4, 5, 8, 12, 14):
            raise CalibrationError("D1/D2 must hold 4, 5, 8, 12 or 14 distortion coefficients")
        if abs(np.linalg.det(self.R) - 1.0) > 1e-3 or not np.allclose(self.R @ self.R.T, np.eye(3), atol=1e-3):
            raise CalibrationError("R is not a rotation matrix (RᵀR must be the identity, det R = 1)")
        if np.linalg.norm(self.T) <= 1e-6:
            raise CalibrationError("T (the baseline) is zero")
        if np.linalg.norm(self.T) > MAX_BASELINE_M:
            # The calibration file is in metres (DESIGN.md); a baseline of 120 is millimetres, and
            # every position would come out 1000 times too far.
            raise CalibrationError(f"T (the baseline) is {np.linalg.norm(self.T):g} m: the calibration is in "
                                   f"metres (a robot's stereo baseline is centimetres; at most {MAX_BASELINE_M} m)")
        if self.K1[0, 0] <= 0 or self.K1[1, 1] <= 0 or self.K2[0, 0] <= 0 or self.K2[1, 1] <= 0:
            raise CalibrationError("focal lengths must be positive")
        for name in ("K1", "K2"):
            K = getattr(self, name)
            # An intrinsic matrix is [[fx, s, cx], [0, fy, cy], [0, 0, 1]]; another last row would
            # project every point somewhere else (or to infinity) without any error.
            if not np.allclose(K[1:, :], [[0.0, K[1, 1], K[1, 2]], [0.0, 0.0, 1.0]], rtol=0.0, atol=1e-6):
                raise CalibrationError(f"{name} is not a camera matrix: its rows must be [fx, s, cx], "
                                       f"[0, fy, cy], [0, 0, 1], got last rows {K[1:].tolist()}")
        right_centre = -self.R.T @ self.T      # the right eye's centre in the left optical frame
        if right_centre[0] <= 0 and abs(right_centre[0]) >= max(abs(right_centre[1]), abs(right_centre[2])):
            raise CalibrationError(
                f"T = {self.T.tolist()} puts the right camera {abs(right_centre[0]):g} m to the LEFT of the left "
                "one: the eyes (or the sign of T) are swapped; cv2.stereoCalibrate gives T = (-baseline, 0, 0) "
                "for a right camera to the right (x_right = R x_left + T)")

    # ---------------------------------------------------------------- construction / files
    @classmethod
    def ideal(cls, width: int = 512, height: int = 384, fx: float = 420.0,
              baseline: float = 0.12) -> "StereoCalibration":
        """A distortion-free, already rectified pair: same K for both eyes, right eye `baseline` m to the right."""
        K = np.array([[fx, 0.0, (width - 1) / 2.0], [0.0, fx, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
        return cls(width, height, K, np.zeros(5), K.copy(), np.zeros(5), np.eye(3),
                   np.array([-float(baseline), 0.0, 0.0]))

    @classmethod
    def load(cls, path) -> "StereoCalibration":
        path = Path(path)
        if not path.is_file():
            raise CalibrationError(f"calibration file {path} does not exist")
        # OpenCV's parser raises (cv2.error, or SystemError from the binding) while opening a file
        # that is not valid YAML/XML: that is the user's mistake, so it must become a CalibrationError.
        if path.stat().st_size == 0:
            raise CalibrationError(f"calibration file {path} is empty")
        try:
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        except (cv2.error, SystemError) as exc:
            raise CalibrationError(f"{path}: not a valid OpenCV FileStorage YAML file ({exc})") from exc
        try:
            if not fs.isOpened():
                raise CalibrationError(f"{path} is not an OpenCV FileStorage file")
            values = {}
            for key in ("image_width", "image_height"):
                node = fs.getNode(key)
                if node.empty():
                    raise CalibrationError(f"{path}: missing {key}")
                if not (node.isInt() or node.isReal()):
                    # node.real() of a string is DBL_MAX, which is a whole number
                    shown = node.string() if node.isString() else "not a number"
                    raise CalibrationError(f"{path}: {key} must be a whole number of pixels, got {shown!r}")
                value = float(node.real())
                if not np.isfinite(value) or value != int(value) or not 0 < value <= MAX_IMAGE_PX:
                    raise CalibrationError(f"{path}: {key} must be a whole number of pixels 1..{MAX_IMAGE_PX}, "
                                           f"got {value:g}")
                values[key] = int(value)
            for key in ("K1", "D1", "K2", "D2", "R", "T"):
                node = fs.getNode(key)
                mat = None if node.empty() else node.mat()
                if mat is None:
                    raise CalibrationError(f"{path}: missing matrix {key}")
                values[key] = mat
        except (cv2.error, SystemError) as exc:
            raise CalibrationError(f"{path}: unreadable calibration ({exc})") from exc
        finally:
            fs.release()
        try:
            return cls(**values)
        except CalibrationError as exc:
            raise CalibrationError(f"{path}: {exc}") from None   # which file, when there are several

    def save(self, path) -> None:
        """The calibration file of DESIGN.md (OpenCV FileStorage YAML), written whole or not at all."""
        from backend.files import written_whole
        with written_whole(path) as scratch:
            fs = cv2.FileStorage(str(scratch), cv2.FILE_STORAGE_WRITE)
            if not fs.isOpened():
                raise OSError(f"cannot write {path}")
            try:
                fs.write("image_width", self.image_width)
                fs.write("image_height", self.image_height)
                fs.write("K1", self.K1)
                fs.write("D1", self.D1.reshape(1, -1))
                fs.write("K2", self.K2)
                fs.write("D2", self.D2.reshape(1, -1))
                fs.write("R", self.R)
                fs.write("T", self.T.reshape(3, 1))
            finally:
                fs.release()

    # ---------------------------------------------------------------- rectification
    @property
    def is_rectified(self) -> bool:
        """True when the raw images already are rectified (no distortion, parallel eyes, same K)."""
        return (not np.any(self.D1) and not np.any(self.D2) and np.allclose(self.R, np.eye(3), atol=1e-9)
                and np.allclose(self.K1, self.K2) and abs(self.T[1]) < 1e-9 and abs(self.T[2]) < 1e-9
                and self.T[0] < 0 and abs(self.K1[0, 1]) < 1e-12)

    def _rectification(self) -> dict:
        if self._rect is not None:
            return self._rect
        size = (self.image_width, self.image_height)
        if self.is_rectified:
            R1 = np.eye(3)
            R2 = np.eye(3)
            P1 = np.hstack([self.K1, np.zeros((3, 1))])
            P2 = P1.copy()
            P2[0, 3] = self.K1[0, 0] * self.T[0]
            rect = {"R1": R1, "R2": R2, "P1": P1, "P2": P2, "maps": None, "identity": True}
        else:
            R1, R2, P1, P2, _Q, _roi1, _roi2 = cv2.stereoRectify(
                self.K1, self.D1, self.K2, self.D2, size, self.R, self.T.reshape(3, 1),
                flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
            if abs(P2[0, 3]) < abs(P2[1, 3]):
                raise CalibrationError("vertical stereo pairs are not supported (the baseline must be along x)")
            rect = {"R1": R1, "R2": R2, "P1": P1, "P2": P2, "maps": None, "identity": False}
        self._rect = rect
        return rect

    @property
    def R1(self) -> np.ndarray:
        """Rotation from the raw left optical frame to the rectified left frame."""
        return self._rectification()["R1"]

    @property
    def P1(self) -> np.ndarray:
        return self._rectification()["P1"]

    @property
    def P2(self) -> np.ndarray:
        return self._rectification()["P2"]

    @property
    def fx(self) -> float:
        return float(self.P1[0, 0])

    @property
    def fy(self) -> float:
        return float(self.P1[1, 1])

    @property
    def cx(self) -> float:
        return float(self.P1[0, 2])

    @property
    def cy(self) -> float:
        return float(self.P1[1, 2])

    @property
    def baseline(self) -> float:
        """Metres between the rectified eyes (P2[0,3] = −fx·baseline)."""
        return float(-self.P2[0, 3] / self.P2[0, 0])

    def rectification_maps(self):
        """(map1x, map1y, map2x, map2y) for cv2.remap, or None when the images are already rectified."""
        rect = self._rectification()
        if rect["identity"]:  # decided once with the rest of the rectification (is_rectified costs ~0.1 ms)
            return None
        if rect["maps"] is None:
            size = (self.image_width, self.image_height)
            m1 = cv2.initUndistortRectifyMap(self.K1, self.D1, rect["R1"], rect["P1"], size, cv2.CV_32FC1)
            m2 = cv2.initUndistortRectifyMap(self.K2, self.D2, rect["R2"], rect["P2"], size, cv2.CV_32FC1)
            rect["maps"] = (m1[0], m1[1], m2[0], m2[1])
        return rect["maps"]

    def check_image_size(self, image: np.ndarray, what: str = "image") -> None:
        h, w = image.shape[:2]
        if (w, h) != (self.image_width, self.image_height):
            raise CalibrationError(
                f"{what} is {w}x{h} but the calibration is for {self.image_width}x{self.image_height}")

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raw pair → rectified pair (rows are epipolar lines). A no-op for an already rectified rig."""
        self.check_image_size(left, "left image")
        self.check_image_size(right, "right image")
        maps = self.rectification_maps()
        if maps is None:
            return left, right
        m1x, m1y, m2x, m2y = maps
        return (cv2.remap(left, m1x, m1y, cv2.INTER_LINEAR),
                cv2.remap(right, m2x, m2y, cv2.INTER_LINEAR))

    # ---------------------------------------------------------------- ROS camera_info
    def to_camera_info(self, eye: str) -> dict:
        """The ROS sensor_msgs/CameraInfo YAML (camera_calibration_parsers layout) of one eye."""
        rect = self._rectification()
        if eye == "left":
            K, D, Rr, P = self.K1, self.D1, rect["R1"], rect["P1"]
        elif eye == "right":
            K, D, Rr, P = self.K2, self.D2, rect["R2"], rect["P2"]
        else:
            raise ValueError("eye must be 'left' or 'right'")
        D = D if D.size else np.zeros(5)

        def block(m, rows, cols):
            return {"rows": rows, "cols": cols, "data": [float(x) for x in np.asarray(m).reshape(-1)]}

        return {
            "image_width": self.image_width,
            "image_height": self.image_height,
            "camera_name": f"tableside_{eye}",
            "camera_matrix": block(K, 3, 3),
            "distortion_model": "plumb_bob" if D.size == 5 else "rational_polynomial",
            "distortion_coefficients": block(D, 1, D.size),
            "rectification_matrix": block(Rr, 3, 3),
            "projection_matrix": block(P, 3, 4),
        }

    def save_camera_info(self, left_path, right_path) -> None:
        from backend.files import written_whole
        for eye, path in (("left", left_path), ("right", right_path)):
            with written_whole(path) as scratch:
                scratch.write_text(yaml.safe_dump(self.to_camera_info(eye), sort_keys=False))

    @classmethod
    def from_camera_info(cls, left: dict, right: dict) -> "StereoCalibration":
        """Rebuild R, T from the two eyes' rectification and projection matrices.

        x_rect = R_i·x_eye and, in the rectified frame, x_rect_right = x_rect_left + t with
        t = (P2[0,3]/fx, P2[1,3]/fy, 0); hence R = R2ᵀ·R1 and T = R2ᵀ·t.
        """
        def get(info, key, shape):
            try:
                return _as_matrix(info[key]["data"], shape, key)
            except (KeyError, TypeError) as exc:
                raise CalibrationError(f"camera_info lacks {key}") from exc

        try:
            w, h = int(left["image_width"]), int(left["image_height"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError("camera_info lacks image_width/image_height") from exc
        if (int(right.get("image_width", -1)), int(right.get("image_height", -1))) != (w, h):
            raise CalibrationError("left and right camera_info have different image sizes")
        K1, K2 = get(left, "camera_matrix", (3, 3)), get(right, "camera_matrix", (3, 3))
        D1 = np.asarray(left.get("distortion_coefficients", {}).get("data", []), dtype=np.float64)
        D2 = np.asarray(right.get("distortion_coefficients", {}).get("data", []), dtype=np.float64)
        R1, R2 = get(left, "rectification_matrix", (3, 3)), get(right, "rectification_matrix", (3, 3))
        P2 = get(right, "projection_matrix", (3, 4))
        t = np.array([P2[0, 3] / P2[0, 0], P2[1, 3] / P2[1, 1], 0.0])
        R = R2.T @ R1
        T = R2.T @ t
        return cls(w, h, K1, D1, K2, D2, R, T)

    @classmethod
    def load_camera_info(cls, left_path, right_path) -> "StereoCalibration":
        infos = []
        for path in (left_path, right_path):
            try:
                infos.append(yaml.safe_load(Path(path).read_text()))
            except (OSError, yaml.YAMLError) as exc:
                raise CalibrationError(f"cannot read camera_info {path}: {exc}") from exc
            if not isinstance(infos[-1], dict):
                raise CalibrationError(f"{path} is not a camera_info YAML mapping")
        return cls.from_camera_info(*infos)
