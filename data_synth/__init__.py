"""data_synth: stereo recordings rendered from FE ground truth, with calibration frames.

- :mod:`data_synth.scenes`: the scenes (paper-beam, experiment-beam), overrides, effects.
- :mod:`data_synth.state`: the truth contract (:class:`~data_synth.state.Truth`).
- :mod:`data_synth.truth`: the FE truth; :mod:`data_synth.kinematic`: an analytic stand-in.
- :mod:`data_synth.render`: the renderer, exact under lens distortion.
- :mod:`data_synth.geometry`, :mod:`data_synth.rig`: meshes of the specimen, pins and rig.
- :mod:`data_synth.calib_frames`: the ChArUco calibration sequence.
- :mod:`data_synth.dataset`: the dataset writer (``softscope synth``); :mod:`data_synth.video`.
"""
