"""calibration: camera model, calibration boards, mono and stereo calibration, file formats."""

from calibration.camera import Camera

__all__ = ["Camera"]
