"""camera_calib: camera intrinsics, hand-eye and stereo calibration for any camera backend."""
