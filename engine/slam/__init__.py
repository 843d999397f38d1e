"""SLAM: tracking, pose graph, loop closure, mapping, the stereo/RGB-D and mono engines."""
