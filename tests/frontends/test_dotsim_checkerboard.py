"""The simulated stage checkerboard (frontends.sources.sim.dots over engine.calib.calibrate's
chessboard pattern): OpenCV's detector finds its inner corners where cv2.projectPoints puts the
stage-frame board corners."""

from __future__ import annotations

import cv2
import numpy as np

import frontends.sources.sim.dots as ds
from engine.camera import pose_inverse


def test_checkerboard_corners_land_where_opencv_projects_them():
    rig = ds.default_rig()
    cam = rig.camera
    for z in ds.STAGE_Z_CAMERA:
        img = ds.render_checkerboard(rig, z, seed=1)
        grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        # Levels of the printed board: black squares, white paper, grey mount.
        assert np.percentile(grey, 2) < 45 and np.percentile(grey, 98) > 190
        ok, found = cv2.findChessboardCorners(grey, ds.BOARD)
        assert ok
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
        found = cv2.cornerSubPix(grey, found, (5, 5), (-1, -1), crit).reshape(-1, 2)
        T_cam_stage = pose_inverse(rig.T_stage_cam)
        X = ds.board_points(ds.BOARD, ds.SQUARE, z)
        rvec = cv2.Rodrigues(T_cam_stage[:3, :3])[0]
        uv = cv2.projectPoints(X, rvec, T_cam_stage[:3, 3], cam.K, cam.D)[0].reshape(-1, 2)
        # Each true corner has a detected corner within a fraction of a pixel, without bias (a
        # pixel-centre or board-frame slip shows as a shift); the 2x2 point samples per pixel
        # leave about 0.2 px of aliasing on each corner.
        j = np.linalg.norm(uv[:, None] - found[None], axis=2).argmin(axis=1)
        e = found[j] - uv
        assert len(found) == len(X) and len(np.unique(j)) == len(X)
        assert np.linalg.norm(e.mean(axis=0)) < 0.05
        assert np.median(np.linalg.norm(e, axis=1)) < 0.3 and np.linalg.norm(e, axis=1).max() < 0.7
