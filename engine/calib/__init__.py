"""Camera and stage calibration from board images."""
