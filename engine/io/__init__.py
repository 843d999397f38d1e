"""File formats the engine's outputs and inputs use, written by libraries where one does the job.

atomic.py      writes that replace the target only when complete (temp file, then os.replace)
ply.py         PLY meshes and point clouds (body by trimesh, our unit comments in the header)
pfm.py         PFM float maps (OpenCV's codec)
trajectory.py  TUM trajectories (read and write), KITTI, EuRoC csv and 7-Scenes pose files
"""
