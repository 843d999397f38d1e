"""Calibration I/O: every calibration file in ../shared/data, checked against the numbers read
independently (numpy.loadtxt, PyYAML, ElementTree, regexes) and the MANIFEST facts."""

from __future__ import annotations

import json
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from engine.camera import pose_inverse, rectify_rig
from engine.errors import CalibrationError
from engine.types import CameraModel, StereoRig
from frontends.calib_io import check_image_size, load_calibration, load_camera, save_calibration
from tests.conftest import require_data

pytestmark = pytest.mark.realdata


class _CvLoader(yaml.SafeLoader):
    """PyYAML loader for OpenCV FileStorage YAML (%YAML:1.0 header, !!opencv-matrix tags)."""


def _cv_matrix(loader: yaml.SafeLoader, node: yaml.Node) -> np.ndarray:
    m = loader.construct_mapping(node, deep=True)
    return np.array(m["data"], dtype=np.float64).reshape(m["rows"], m["cols"])


_CvLoader.add_constructor("tag:yaml.org,2002:opencv-matrix", _cv_matrix)


def read_cv_yaml(p: Path) -> dict:
    """Independent reader: drop the %YAML directive line, parse with PyYAML."""
    text = p.read_text()
    text = re.sub(r"^%YAML[: ]1\.\d\s*\n(---\s*\n)?", "", text)
    return yaml.load(text, Loader=_CvLoader)


def read_cv_xml_matrix(p: Path, key: str) -> np.ndarray:
    node = ET.parse(p).getroot().find(key)
    rows, cols = int(node.find("rows").text), int(node.find("cols").text)
    return np.array(node.find("data").text.split(), dtype=np.float64).reshape(rows, cols)


def right_centre_in_left(rig: StereoRig) -> np.ndarray:
    """Position of the right camera centre in left-camera coordinates: -R^T T."""
    return -rig.R.T @ rig.T


def assert_roundtrip(calib, tmp_path: Path, unit: str = "mm", suffix: str = ".yaml") -> None:
    out = save_calibration(calib, tmp_path / f"rt{suffix}", unit=unit)
    back = load_calibration(out)
    assert type(back) is type(calib)
    cams = (calib.left, calib.right) if isinstance(calib, StereoRig) else (calib,)
    backs = (back.left, back.right) if isinstance(back, StereoRig) else (back,)
    for a, b in zip(cams, backs, strict=True):
        np.testing.assert_allclose(b.K, a.K, rtol=1e-12)
        np.testing.assert_allclose(b.D, a.D, rtol=1e-12, atol=1e-15)
        assert (b.width, b.height, b.model) == (a.width, a.height, a.model)
    if isinstance(calib, StereoRig):
        np.testing.assert_allclose(back.R, calib.R, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(back.T, calib.T, rtol=1e-12, atol=1e-15)


# ---------------------------------------------------------------- OpenCV FileStorage files


def test_opencv_stereo_intrinsics_only(tmp_path):
    """intrinsics.yml has only M1/D1/M2/D2 (no size, no R/T): left camera, size from images."""
    p = require_data("calib", "opencv-stereo-chessboard", "intrinsics.yml")
    ref = read_cv_yaml(p)
    left = load_calibration(p)
    assert isinstance(left, CameraModel)
    np.testing.assert_allclose(left.K, ref["M1"], rtol=1e-12)
    np.testing.assert_allclose(left.D, ref["D1"].ravel(), rtol=1e-12)
    # MANIFEST: the images are 640x480 (most images beside the file).
    assert left.size == (640, 480)
    right = load_camera(p, side="right")
    np.testing.assert_allclose(right.K, ref["M2"], rtol=1e-12)
    np.testing.assert_allclose(right.D, ref["D2"].ravel(), rtol=1e-12)
    assert_roundtrip(left, tmp_path)


def test_opencv_mono_sample_output(tmp_path):
    """left_intrinsics.yml: OpenCV calibration sample (camera_matrix, 5x1 distortion)."""
    p = require_data("calib", "opencv-stereo-chessboard", "left_intrinsics.yml")
    ref = read_cv_yaml(p)
    cam = load_calibration(p)
    assert isinstance(cam, CameraModel)
    np.testing.assert_allclose(cam.K, ref["camera_matrix"], rtol=1e-12)
    np.testing.assert_allclose(cam.D, ref["distortion_coefficients"].ravel(), rtol=1e-12)
    assert cam.size == (ref["image_width"], ref["image_height"]) == (640, 480)
    assert_roundtrip(cam, tmp_path)


@pytest.mark.parametrize("name", ["left_output.xml", "right_output.xml"])
def test_davinci_xml_outputs(name, tmp_path):
    """da Vinci OpenCV XML outputs load as written (MANIFEST: the values are unreliable)."""
    p = require_data("calib", "davinci-stereo-chessboard", name)
    cam = load_calibration(p)
    np.testing.assert_allclose(cam.K, read_cv_xml_matrix(p, "camera_matrix"), rtol=1e-12)
    np.testing.assert_allclose(
        cam.D, read_cv_xml_matrix(p, "distortion_coefficients").ravel(), rtol=1e-12
    )
    root = ET.parse(p).getroot()
    assert cam.size == (int(root.find("image_width").text), int(root.find("image_height").text))
    assert cam.fx > 2000  # the implausible focal length the MANIFEST warns about
    assert_roundtrip(cam, tmp_path, suffix=".xml")


@pytest.mark.parametrize(
    "parts",
    [
        ("calib", "davinci-stereo-chessboard", "stereo_calib.xml"),
        ("calib", "opencv-stereo-chessboard", "stereo_calib.xml"),
    ],
)
def test_image_lists_are_rejected(parts):
    p = require_data(*parts)
    with pytest.raises(CalibrationError, match="image list") as e:
        load_calibration(p)
    assert str(p) in str(e.value)


# ---------------------------------------------------------------- Hamlyn / scikit-surgery text


def test_hamlyn_f7(tmp_path):
    d = require_data("stereo-endo", "hamlyn-f7-heart")
    rig = load_calibration(d)
    assert isinstance(rig, StereoRig)
    np.testing.assert_allclose(rig.left.K, np.loadtxt(d / "calib.left.intrinsic.txt"))
    np.testing.assert_allclose(rig.right.K, np.loadtxt(d / "calib.right.intrinsic.txt"))
    np.testing.assert_allclose(rig.left.D, np.loadtxt(d / "calib.left.distortion.txt"))
    l2r = np.loadtxt(d / "calib.l2r.4x4")
    np.testing.assert_allclose(rig.R, l2r[:3, :3])
    np.testing.assert_allclose(rig.T, l2r[:3, 3] / 1000.0)  # mm -> m
    # MANIFEST: baseline about 5.5 mm; the right camera lies on the +x side of the left one.
    assert rig.baseline == pytest.approx(5.5e-3, rel=0.02)
    assert right_centre_in_left(rig)[0] > 5e-3
    # Size from the images beside the file (360x288 de-interlaced).
    img = cv2.imread(str(d / "f7_dynamic_deint_L_0100.png"))
    assert rig.left.size == (img.shape[1], img.shape[0]) == (360, 288)
    # Passing one of the files gives the same rig.
    same = load_calibration(d / "calib.l2r.4x4")
    np.testing.assert_allclose(same.T, rig.T)
    assert_roundtrip(rig, tmp_path)
    assert_roundtrip(rig, tmp_path, unit="m")


def _sift_matches(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sift = cv2.SIFT_create(2000)
    ka, da = sift.detectAndCompute(a, None)
    kb, db = sift.detectAndCompute(b, None)
    pairs = cv2.BFMatcher().knnMatch(da, db, k=2)
    good = [m for m, n in pairs if m.distance < 0.75 * n.distance]
    pa = np.float64([ka[m.queryIdx].pt for m in good])
    pb = np.float64([kb[m.trainIdx].pt for m in good])
    _, inl = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, 1.0)
    keep = inl.ravel() == 1
    return pa[keep], pb[keep]


def test_hamlyn_l2r_convention_puts_tissue_in_front():
    """With l2r read as T_right_left, matched heart features triangulate in front of the rig
    (read the other way they land behind it) and rectify onto equal rows."""
    d = require_data("stereo-endo", "hamlyn-f7-heart")
    rig = load_calibration(d)
    left = cv2.imread(str(d / "f7_dynamic_deint_L_0100.png"), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(d / "f7_dynamic_deint_R_0100.png"), cv2.IMREAD_GRAYSCALE)
    pl, pr = _sift_matches(left, right)
    assert len(pl) >= 10
    rect = rectify_rig(rig)
    ul = cv2.undistortPoints(pl[:, None], rig.left.K, rig.left.D, R=rect.R1, P=rect.P1)[:, 0]
    ur = cv2.undistortPoints(pr[:, None], rig.right.K, rig.right.D, R=rect.R2, P=rect.P2)[:, 0]
    assert np.median(np.abs(ul[:, 1] - ur[:, 1])) < 1.0
    z = rect.disparity_to_depth(ul[:, 0] - ur[:, 0])
    assert np.all(np.isfinite(z))  # all disparities positive: points in front
    assert 0.02 < np.median(z) < 0.2  # a phantom a few cm from an endoscope


def test_laparoscope_r2l(tmp_path):
    d = require_data("calib", "laparoscope-stereo-chessboard")
    rig = load_calibration(d)
    np.testing.assert_allclose(rig.left.K, np.loadtxt(d / "calib.left.intrinsic.txt"))
    np.testing.assert_allclose(rig.right.D, np.loadtxt(d / "calib.right.distortion.txt"))
    r2l = np.loadtxt(d / "calib.r2l.txt")
    l2r = np.linalg.inv(r2l)
    # The file's R has 6 digits, so R^T and inv(R) differ by ~1e-6.
    np.testing.assert_allclose(rig.R, l2r[:3, :3], atol=2e-6)
    np.testing.assert_allclose(rig.T, l2r[:3, 3] / 1000.0, atol=1e-8)
    # MANIFEST: baseline about 4.8 mm, 1920x1080 images (in left/ and right/).
    assert rig.baseline == pytest.approx(4.8e-3, rel=0.02)
    assert rig.left.size == (1920, 1080)
    assert right_centre_in_left(rig)[0] > 4e-3
    assert_roundtrip(rig, tmp_path)


def test_laparoscope_corners_rectify_to_rows_and_3mm_squares():
    """The r2l convention, checked on the authors' detected corners: corresponding corners end
    on the same rectified row and triangulate to the board's 3 mm squares (14x10 corners)."""
    d = require_data("calib", "laparoscope-stereo-chessboard")
    rig = load_calibration(d)
    rect = rectify_rig(rig)
    dys, squares = [], []
    for fl in sorted((d / "left").glob("*.points.txt")):
        fr = d / "right" / fl.name.replace("left", "right")
        pl, pr = np.loadtxt(fl), np.loadtxt(fr)
        ul = cv2.undistortPoints(pl[:, None], rig.left.K, rig.left.D, R=rect.R1, P=rect.P1)[:, 0]
        ur = cv2.undistortPoints(pr[:, None], rig.right.K, rig.right.D, R=rect.R2, P=rect.P2)
        ur = ur[:, 0]
        dys.append(ul[:, 1] - ur[:, 1])
        X = cv2.triangulatePoints(rect.P1, rect.P2, ul.T, ur.T)
        grid = (X[:3] / X[3]).T.reshape(10, 14, 3)
        squares.append(np.linalg.norm(np.diff(grid, axis=1), axis=2).ravel())
        squares.append(np.linalg.norm(np.diff(grid, axis=0), axis=2).ravel())
    dys, squares = np.concatenate(dys), np.concatenate(squares)
    assert len(dys) == 9 * 140
    assert np.median(np.abs(dys)) < 1.0
    # Metres: 3 mm squares within 5 % (the authors' calibration gives about 3.07 mm).
    np.testing.assert_allclose(np.median(squares), 3e-3, rtol=0.05)


# ---------------------------------------------------------------- EuRoC / Kalibr


def _euroc_yaml(p: Path) -> dict:
    return yaml.safe_load(re.sub(r"^%YAML:1\.0\s*\n", "", p.read_text()))


def test_euroc_mav0(tmp_path):
    mav = require_data("trajectories", "euroc-v101-micro", "mav0")
    c0, c1 = _euroc_yaml(mav / "cam0" / "sensor.yaml"), _euroc_yaml(mav / "cam1" / "sensor.yaml")
    rig = load_calibration(mav)
    for cam, ref in ((rig.left, c0), (rig.right, c1)):
        fu, fv, pu, pv = ref["intrinsics"]
        np.testing.assert_allclose(cam.K, [[fu, 0, pu], [0, fv, pv], [0, 0, 1]])
        np.testing.assert_allclose(cam.D, ref["distortion_coefficients"])
        assert cam.size == tuple(ref["resolution"]) == (752, 480)
    T_b_c0 = np.array(c0["T_BS"]["data"]).reshape(4, 4)
    T_b_c1 = np.array(c1["T_BS"]["data"]).reshape(4, 4)
    np.testing.assert_allclose(rig.T_right_left, np.linalg.inv(T_b_c1) @ T_b_c0, atol=1e-12)
    # MANIFEST: baseline about 0.11 m, cam1 to the right of cam0.
    assert rig.baseline == pytest.approx(0.11, rel=0.01)
    assert right_centre_in_left(rig)[0] > 0.1
    # The dataset folder above mav0 and a single sensor.yaml load too.
    np.testing.assert_allclose(load_calibration(mav.parent).T, rig.T)
    one = load_calibration(mav / "cam1" / "sensor.yaml")
    np.testing.assert_allclose(one.K, rig.right.K)
    assert_roundtrip(rig, tmp_path, unit="m")


@pytest.mark.parametrize("sensor", ["imu0", "state_groundtruth_estimate0"])
def test_euroc_non_camera_sensor_rejected(sensor):
    p = require_data("trajectories", "euroc-v101-micro", "mav0", sensor, "sensor.yaml")
    with pytest.raises(CalibrationError, match="camera") as e:
        load_calibration(p)
    assert str(p) in str(e.value)


def test_kalibr_camchain_from_euroc_numbers(tmp_path):
    """A Kalibr camchain written from the EuRoC numbers gives the same rig as the mav0 folder."""
    mav = require_data("trajectories", "euroc-v101-micro", "mav0")
    c0, c1 = _euroc_yaml(mav / "cam0" / "sensor.yaml"), _euroc_yaml(mav / "cam1" / "sensor.yaml")
    T_b_c0 = np.array(c0["T_BS"]["data"]).reshape(4, 4)
    T_b_c1 = np.array(c1["T_BS"]["data"]).reshape(4, 4)
    chain = {}
    for name, ref in (("cam0", c0), ("cam1", c1)):
        chain[name] = {
            "camera_model": "pinhole",
            "intrinsics": ref["intrinsics"],
            "distortion_model": "radtan",
            "distortion_coeffs": ref["distortion_coefficients"],
            "resolution": ref["resolution"],
        }
    chain["cam1"]["T_cn_cnm1"] = (np.linalg.inv(T_b_c1) @ T_b_c0).tolist()
    p = tmp_path / "camchain-test.yaml"
    p.write_text(yaml.safe_dump(chain))
    rig = load_calibration(p)
    ref = load_calibration(mav)
    np.testing.assert_allclose(rig.T_right_left, ref.T_right_left, atol=1e-12)
    np.testing.assert_allclose(rig.right.K, ref.right.K)
    # Equidistant -> fisheye.
    chain["cam0"]["distortion_model"] = "equidistant"
    del chain["cam1"]
    p.write_text(yaml.safe_dump(chain))
    cam = load_calibration(p)
    assert isinstance(cam, CameraModel) and cam.model == "fisheye"
    assert_roundtrip(cam, tmp_path)


# ---------------------------------------------------------------- other calibration-looking files


def test_middlebury_calib_txt(tmp_path):
    p = require_data("stereo-gt", "middlebury-2014-motorcycle-quarter", "calib.txt")
    fields = dict(line.split("=", 1) for line in p.read_text().splitlines() if "=" in line)
    rig = load_calibration(p)
    k0 = np.array(fields["cam0"].strip("[]").replace(";", " ").split(), float).reshape(3, 3)
    np.testing.assert_allclose(rig.left.K, k0)
    assert rig.left.size == (int(fields["width"]), int(fields["height"]))
    np.testing.assert_allclose(rig.baseline, float(fields["baseline"]) / 1000.0)
    # doffs is the principal-point offset between the two cameras.
    np.testing.assert_allclose(rig.right.cx - rig.left.cx, float(fields["doffs"]), atol=1e-9)
    assert right_centre_in_left(rig)[0] > 0
    assert_roundtrip(rig, tmp_path)


def test_kitti_calib_txt():
    p = require_data("trajectories", "kitti07-mono-160", "calib.txt")
    rows = {
        line.split(":")[0]: np.array(line.split(":")[1].split(), float).reshape(3, 4)
        for line in p.read_text().splitlines()
        if line.strip()
    }
    rig = load_calibration(p)
    np.testing.assert_allclose(rig.left.K, rows["P0"][:, :3])
    # MANIFEST: fx = fy = 707.0912, cx 601.8873, cy 183.1104, baseline 0.537 m, 1226x370.
    np.testing.assert_allclose(
        [rig.left.fx, rig.left.cx, rig.left.cy], [707.0912, 601.8873, 183.1104]
    )
    assert rig.baseline == pytest.approx(0.537, abs=1e-3)
    assert rig.left.size == (1226, 370)
    assert load_camera(p).size == (1226, 370)


def test_7scenes_intrinsics_txt():
    p = require_data("rgbd", "7scenes-redkitchen-150", "camera-intrinsics.txt")
    cam = load_calibration(p)
    np.testing.assert_allclose(cam.K, np.loadtxt(p))
    # MANIFEST: fx = fy = 585, cx 320, cy 240, 640x480.
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy], [585, 585, 320, 240])
    assert cam.size == (640, 480)
    np.testing.assert_array_equal(cam.D, 0)


def test_sinus_intrinsics_per_view():
    p = require_data("mono-endo", "sinus-35", "camera_intrinsics_per_view")
    fx, fy, cx, cy = np.loadtxt(p)
    cam = load_calibration(p)
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy], [fx, fy, cx, cy])
    assert cam.size == (1920, 1080)  # MANIFEST: 1920x1080 JPEG frames


# ---------------------------------------------------------------- JSON and synthetic files


def _json_calib() -> dict:
    return {
        "K1": [[500.0, 0, 320], [0, 501.0, 240], [0, 0, 1]],
        "D1": [0.1, -0.05, 0.001, 0.002, 0.01],
        "K2": [500.0, 0, 322, 0, 500.5, 241, 0, 0, 1],
        "D2": [[0.09], [-0.04], [0.0], [0.001], [0.0], [0.0], [0.0], [0.0]],
        "R": np.eye(3).tolist(),
        "T": [-4.5, 0.1, 0.0],
        "image_width": 640,
        "image_height": 480,
        "unit": "mm",
    }


def test_json(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps(_json_calib()))
    rig = load_calibration(p)
    np.testing.assert_allclose(rig.T, [-4.5e-3, 1e-4, 0.0])
    np.testing.assert_allclose(rig.right.K[0, 2], 322)
    assert rig.right.D.shape == (8,)
    assert_roundtrip(rig, tmp_path)


def test_opencv_yaml_written_by_opencv(tmp_path):
    """A FileStorage file written by OpenCV itself (Nx1 D, T in metres)."""
    p = str(tmp_path / "stereo.yml")
    fs = cv2.FileStorage(p, cv2.FILE_STORAGE_WRITE)
    ref = _json_calib()
    for k in ("K1", "K2", "R"):
        fs.write(k, np.array(ref[k], float).reshape(3, 3))
    fs.write("D1", np.array(ref["D1"], float).reshape(-1, 1))
    fs.write("D2", np.array(ref["D2"], float).reshape(1, -1))
    fs.write("T", np.array([[-0.0045], [0.0001], [0.0]]))
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("unit", "m")
    fs.release()
    rig = load_calibration(p)
    np.testing.assert_allclose(rig.T, [-0.0045, 0.0001, 0.0])
    np.testing.assert_allclose(rig.left.D, ref["D1"])


def test_mono_camera_keys(tmp_path):
    p = str(tmp_path / "mono.yaml")
    fs = cv2.FileStorage(p, cv2.FILE_STORAGE_WRITE)
    fs.write("camera_K", np.array([[400.0, 0, 200], [0, 400, 150], [0, 0, 1]]))
    fs.write("camera_D", np.array([[0.01, 0.02, 0.0, 0.0]]))
    fs.write("camera_width", 400)
    fs.write("camera_height", 300)
    fs.release()
    cam = load_calibration(p)
    assert isinstance(cam, CameraModel) and cam.size == (400, 300)
    np.testing.assert_allclose(cam.D, [0.01, 0.02, 0.0, 0.0])


# ---------------------------------------------------------------- errors


def test_missing_file(tmp_path):
    p = tmp_path / "nope.yaml"
    with pytest.raises(CalibrationError, match="not found") as e:
        load_calibration(p)
    assert str(p) in str(e.value)


def test_missing_key_names_key_and_file(tmp_path):
    d = _json_calib()
    del d["K1"]
    p = tmp_path / "c.json"
    p.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="K1") as e:
        load_calibration(p)
    assert str(p) in str(e.value)
    d = _json_calib()
    del d["R"]
    p.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="missing key R"):
        load_calibration(p)


@pytest.mark.parametrize("unit", [None, "cm"])
def test_missing_or_bad_unit(tmp_path, unit):
    d = _json_calib()
    d.pop("unit")
    if unit is not None:
        d["unit"] = unit
    p = tmp_path / "c.json"
    p.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="'mm' or 'm'") as e:
        load_calibration(p)
    assert str(p) in str(e.value)
    with pytest.raises(CalibrationError, match="unit"):
        save_calibration(load_camera(tmp_path / "c.json"), tmp_path / "x.yaml", unit="cm")


def test_unreadable_files(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("%YAML:1.0\nK1: [1, 2\n  : :\n")
    with pytest.raises(CalibrationError) as e:
        load_calibration(bad)
    assert str(bad) in str(e.value)
    badj = tmp_path / "bad.json"
    badj.write_text("{not json")
    with pytest.raises(CalibrationError, match="JSON"):
        load_calibration(badj)
    other = tmp_path / "notes.txt"
    other.write_text("hello world")
    with pytest.raises(CalibrationError, match="unknown calibration format"):
        load_calibration(other)
    (tmp_path / "empty").mkdir()
    with pytest.raises(CalibrationError, match="no calibration found"):
        load_calibration(tmp_path / "empty")


def test_bad_distortion_length_and_rotation(tmp_path):
    d = _json_calib()
    d["D1"] = [0.1, 0.2, 0.3]
    p = tmp_path / "c.json"
    p.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="3 distortion coefficients"):
        load_calibration(p)
    d = _json_calib()
    d["D1"] = ["a", "b", "c", "d"]
    p.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="not numeric"):
        load_calibration(p)
    d = _json_calib()
    d["R"] = (2 * np.eye(3)).tolist()
    p.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="not a rotation"):
        load_calibration(p)


@pytest.mark.parametrize(
    ("key", "index", "value", "message"),
    [
        ("K1", (0, 0), float("nan"), r"K1 is not a finite 3x3 matrix \(\[\[nan"),
        ("K2", (1, 2), float("inf"), "K2 is not a finite 3x3 matrix"),
        ("K1", (1, 1), -501.0, "K1 has focal lengths fx = 500, fy = -501: expected both > 0"),
        ("K1", (0, 0), 0.0, "K1 has focal lengths fx = 0, fy = 501"),
        ("K2", (2, 2), 0.0, r"K2 has last row \[0.0, 0.0, 0.0\]: expected \[0, 0, 1\]"),
        ("D1", (2,), float("nan"), "the distortion coefficients of K1 are not finite"),
        ("T", (0,), float("nan"), "R or T is not finite"),
        ("R", (0, 0), float("nan"), "R or T is not finite"),
    ],
)
def test_non_finite_or_impossible_values_are_refused(tmp_path, key, index, value, message):
    d = _json_calib()
    a = np.array(d[key], dtype=np.float64)
    a = a.reshape(3, 3) if len(index) == 2 else a.ravel()
    a[index] = value
    d[key] = a.tolist()
    p = tmp_path / "c.json"
    p.write_text(json.dumps(d))  # NaN and Infinity as JSON extensions, as Python writes them
    with pytest.raises(CalibrationError, match=message) as e:
        load_calibration(p)
    assert str(e.value).startswith(f"{p}: ")


def test_nan_in_opencv_yaml_is_refused(tmp_path):
    """OpenCV writes a NaN as .Nan; the reader must not pass it on to the engine."""
    p = tmp_path / "c.yaml"
    K = np.array([[np.nan, 0, 320], [0, 500, 240], [0, 0, 1]])
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("K1", K)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.release()
    assert ".Nan" in p.read_text()
    with pytest.raises(CalibrationError, match="K1 is not a finite 3x3 matrix"):
        load_calibration(p)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("K1", np.nan_to_num(K, nan=500.0))
    fs.write("image_width", 0)
    fs.write("image_height", 480)
    fs.release()
    with pytest.raises(CalibrationError, match="image size 0x480: expected a positive"):
        load_calibration(p)


def test_wrong_keys_name_every_missing_key(tmp_path):
    d = _json_calib()
    d["KK1"], d["DD1"] = d.pop("K1"), d.pop("D1")
    p = tmp_path / "c.json"
    p.write_text(json.dumps(d))
    with pytest.raises(CalibrationError) as e:
        load_calibration(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}: missing keys K1, D1 (keys found: D2, DD1, K2, KK1, R, T, ")
    d = {"foo": 1}
    p.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match=r"missing keys K1, D1, image_width, image_height "):
        load_calibration(p)
    d = _json_calib()
    del d["K2"]
    p.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match=r"missing key K2 \(keys found: D1, D2, K1, R, T"):
        load_calibration(p)


def test_no_image_size_anywhere(tmp_path):
    p = tmp_path / "K.txt"
    np.savetxt(p, np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]))
    with pytest.raises(CalibrationError, match="no image size") as e:
        load_calibration(p)
    assert str(p) in str(e.value) and "image_size=" not in str(e.value)  # no Python argument
    assert load_calibration(p, image_size=(640, 480)).size == (640, 480)


def test_image_size_argument_conflicts_with_file(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps(_json_calib()))
    with pytest.raises(CalibrationError, match="640x480"):
        load_calibration(p, image_size=(320, 240))


def test_check_image_size(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps(_json_calib()))
    rig = load_calibration(p)
    check_image_size(rig, 640, 480, path=p)
    with pytest.raises(CalibrationError) as e:
        check_image_size(rig, 800, 600, path=p)
    assert str(p) in str(e.value) and "800x600" in str(e.value) and "640x480" in str(e.value)
    with pytest.raises(CalibrationError, match="2x the calibrated size"):
        check_image_size(rig, 1280, 960, path=p)
    with pytest.raises(CalibrationError, match="0.5x the calibrated size"):
        check_image_size(rig.left, 320, 240, path=p)
    with pytest.raises(CalibrationError, match="de-interlaced"):
        check_image_size(rig, 640, 240, path=p)


def test_hamlyn_real_frames_match_and_mismatch():
    d = require_data("stereo-endo", "hamlyn-f7-heart")
    rig = load_calibration(d)
    img = cv2.imread(str(d / "f7_dynamic_deint_L_0100.png"))
    check_image_size(rig, img.shape[1], img.shape[0], path=d)
    # The full interlaced frames would be 360x576: reported as a de-interlacing mismatch.
    with pytest.raises(CalibrationError, match="de-interlaced"):
        check_image_size(rig, 360, 576, path=d)


def test_opencv_filestorage_json(tmp_path):
    """JSON written by OpenCV's FileStorage (matrices as {type_id, rows, cols, dt, data})."""
    p = str(tmp_path / "cv.json")
    fs = cv2.FileStorage(p, cv2.FILE_STORAGE_WRITE)
    fs.write("K1", np.array([[400.0, 0, 200], [0, 401, 150], [0, 0, 1]]))
    fs.write("D1", np.array([[0.01, 0.02, 0.0, 0.0, 0.001]]))
    fs.write("image_width", 400)
    fs.write("image_height", 300)
    fs.release()
    cam = load_calibration(p)
    np.testing.assert_allclose(cam.K[1, 1], 401.0)
    np.testing.assert_allclose(cam.D, [0.01, 0.02, 0.0, 0.0, 0.001])


def test_save_rejects_other_formats(tmp_path):
    cam = load_calibration(_write_json(tmp_path)).left
    with pytest.raises(CalibrationError, match=".yaml"):
        save_calibration(cam, tmp_path / "c.json")
    with pytest.raises(CalibrationError, match="folder does not exist"):
        save_calibration(cam, tmp_path / "nope" / "c.yaml")


def _write_json(tmp_path: Path) -> Path:
    p = tmp_path / "c.json"
    p.write_text(json.dumps(_json_calib()))
    return p


def test_save_is_atomic_and_leaves_no_temp(tmp_path):
    cam = CameraModel(
        K=np.array([[400.0, 0, 200], [0, 400, 150], [0, 0, 1]]),
        D=np.zeros(5),
        width=400,
        height=300,
    )
    out = save_calibration(cam, tmp_path / "cam.yaml")
    assert sorted(f.name for f in tmp_path.iterdir()) == ["cam.yaml"]
    assert out.read_text().startswith("%YAML")
    rig = StereoRig(left=cam, right=cam, R=np.eye(3), T=np.array([-0.005, 0, 0]))
    save_calibration(rig, out)  # overwrites in place
    text = read_cv_yaml(out)
    assert text["unit"] == "mm"
    np.testing.assert_allclose(text["T"].ravel(), [-5.0, 0, 0])
    np.testing.assert_allclose(
        pose_inverse(load_calibration(out).T_right_left)[:3, 3], [0.005, 0, 0]
    )


_CALIB_PATTERNS = ("calib*", "*intrinsic*", "*.yml", "*.yaml", "*camchain*", "*.npz", "*.xml")


def test_every_calibration_looking_file_loads_or_fails_cleanly():
    """Sweep ../shared/data: every calibration-looking file either loads or raises a
    CalibrationError naming it (never another exception); the known calibrations all load."""
    root = require_data()
    files = sorted(
        {f for pat in _CALIB_PATTERNS for f in root.rglob(pat) if f.is_file()}
        - set(root.rglob("algorithms/*"))
    )
    loaded, rejected = set(), set()
    for f in files:
        try:
            load_calibration(f)
            loaded.add(f.relative_to(root).as_posix())
        except CalibrationError as e:
            assert str(f) in str(e), f"{f}: error does not name the file: {e}"
            rejected.add(f.relative_to(root).as_posix())
    must_load = {
        "calib/opencv-stereo-chessboard/intrinsics.yml",
        "calib/opencv-stereo-chessboard/left_intrinsics.yml",
        "calib/laparoscope-stereo-chessboard/calib.r2l.txt",
        "calib/laparoscope-stereo-chessboard/calib.left.intrinsic.txt",
        "calib/davinci-stereo-chessboard/left_output.xml",
        "stereo-endo/hamlyn-f7-heart/calib.l2r.4x4",
        "stereo-endo/hamlyn-f7-heart/calib.right.distortion.txt",
        "trajectories/euroc-v101-micro/mav0/cam0/sensor.yaml",
        "trajectories/euroc-v101-micro/mav0/cam1/sensor.yaml",
        "trajectories/kitti07-mono-160/calib.txt",
        "stereo-gt/middlebury-2014-motorcycle-quarter/calib.txt",
        "rgbd/7scenes-redkitchen-150/camera-intrinsics.txt",
    }
    assert must_load <= loaded, sorted(must_load - loaded)
    must_reject = {
        "trajectories/euroc-v101-micro/mav0/imu0/sensor.yaml",
        "trajectories/euroc-v101-micro/mav0/body.yaml",
        "calib/davinci-stereo-chessboard/stereo_calib.xml",
        "stereo-gt/flow-homography/H1to3p.xml",
    }
    assert must_reject <= rejected, sorted(must_reject - rejected)
