"""dvrk_calib: paper 004's camera-to-PSM calibration (tracked-board camera registration, PSM kinematic
identification, one-snapshot online update) and its validation (reaching, rotation)."""
