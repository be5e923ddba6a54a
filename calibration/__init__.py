"""calibration: camera model, calibration boards, mono and stereo calibration, file formats.

Modules: :mod:`calibration.camera` (the camera model), :mod:`calibration.boards` (board file,
detection, saddle-point corners), :mod:`calibration.calibrate` (mono and stereo calibration),
:mod:`calibration.group` (CameraGroup: project / triangulate, JSON, OpenCV YAML, aniposelib
TOML), :mod:`calibration.sources` (image folders, globs and videos). See docs/calibration.md.
"""

from calibration.boards import BoardSpec, Detection, detect_board
from calibration.calibrate import StereoCalibration, calibrate_mono, calibrate_stereo
from calibration.camera import Camera
from calibration.group import CameraGroup

__all__ = ["BoardSpec", "Camera", "CameraGroup", "Detection", "StereoCalibration",
           "calibrate_mono", "calibrate_stereo", "detect_board"]
