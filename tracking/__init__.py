"""tracking: pin detection, 2D tracks, stereo correspondence, triangulation, specimen frame."""
