"""tracking: pin detection, 2D tracks, stereo correspondence, triangulation, specimen frame.

From two videos to the 3D trajectory of every pin in the specimen frame (mm, x along the
specimen, z up), with covariances and a quality flag per pin-frame::

    from tracking import track_files
    res = track_files("left.mp4", "right.mp4", "calib.json", "experiment.toml")
    res.write("run/")        # trajectories.csv, trajectories.npz, tracking_summary.json

See docs/tracking.md for the method (why the frame is not a Kabsch fit of frame 0).
"""

from tracking.experiment import ExperimentInfo, experiment_info
from tracking.pipeline import TrackResult, load_cameras, track_files, track_stereo
from tracking.register import Registration, register_clamped, registration_function

__all__ = ["ExperimentInfo", "experiment_info", "TrackResult", "load_cameras", "track_files",
           "track_stereo", "Registration", "register_clamped", "registration_function"]
