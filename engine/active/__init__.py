"""Active structured light: the projected dot matrix (dots, rays, projector calibration)."""
