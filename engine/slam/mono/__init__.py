"""Monocular SLAM: two-view initialisation, windowed BA, place recognition and loop closure."""
