"""Multi-view fringe projection: patterns, decoding, per-pixel ray models, calibration,
weighted multi-ray intersection and merging of the branches."""
