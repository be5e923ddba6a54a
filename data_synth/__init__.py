"""data_synth: stereo recordings rendered from FE ground truth, with calibration frames."""
