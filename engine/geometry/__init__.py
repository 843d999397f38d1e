"""The geometry core: alignment of point sets (Umeyama, RANSAC with or without scale, refinement),
per-pixel ray grids, bilinear sampling, grey conversion and descriptor matching.

Each is written once here and called by tracking, loop closure, evaluation, calibration, texture
and the simulators. Poses are 4x4 float64 named by their frames; OpenCV camera frame (x right,
y down, z forward), pixel centres at integer coordinates.
"""
