"""Frame source readers: tiny generated videos and folders, bad input, and the real data sets."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from engine.errors import CalibrationError, FrameError, InputError, StreamError
from engine.types import CameraModel, StereoRig
from frontends.sources.base import FrameSource
from frontends.sources.datasets import (
    EurocSource,
    HamlynSource,
    ScaredSource,
    SevenScenesSource,
    read_tum,
)
from frontends.sources.folder import ImageFolderSource, StereoFolderSource, natural_key
from frontends.sources.recording import RecordingSource
from frontends.sources.registry import open_source
from frontends.sources.video import MonoVideoSource, StereoVideoSource
from tests.conftest import require_data

FFMPEG = shutil.which("ffmpeg")
needs_ffmpeg = pytest.mark.skipif(FFMPEG is None, reason="ffmpeg not installed")

W, H = 64, 48


def level_image(level: int, w: int = W, h: int = H) -> np.ndarray:
    """A flat BGR image whose grey level identifies the frame."""
    return np.full((h, w, 3), level, np.uint8)


def frame_level(image: np.ndarray) -> float:
    return float(image.mean())


def write_avi(path: Path, levels: list[int], fps: float = 10.0, w: int = W, h: int = H) -> Path:
    """MJPEG AVI with one flat frame per level (cv2.VideoWriter)."""
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert vw.isOpened()
    for lv in levels:
        vw.write(level_image(lv, w, h))
    vw.release()
    return path


def noise_frames(n: int, seed: int = 0) -> list[np.ndarray]:
    """Frames of seeded noise plus a per-frame offset (large frames so a cut lands mid-file)."""
    rng = np.random.default_rng(seed)
    return [
        np.clip(rng.integers(0, 60, (H * 2, W * 2, 3)) + 20 * i, 0, 255).astype(np.uint8)
        for i in range(n)
    ]


def write_mp4(path: Path, frames: list[np.ndarray], fps: float = 10.0) -> Path:
    """All-intra H.264 mp4 with the index at the front (+faststart), via ffmpeg."""
    h, w = frames[0].shape[:2]
    cmd = [
        FFMPEG, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "bgr24",
        "-s", f"{w}x{h}", "-r", str(fps), "-i", "-", "-c:v", "libx264", "-g", "1", "-bf", "0",
        "-qp", "10", "-pix_fmt", "yuv444p", "-movflags", "+faststart", str(path),
    ]  # fmt: skip
    subprocess.run(cmd, input=b"".join(f.tobytes() for f in frames), check=True, timeout=30)
    return path


# ---------------------------------------------------------------------------------------------
# image folders
# ---------------------------------------------------------------------------------------------


def test_natural_sort_and_default_fps(tmp_path: Path) -> None:
    names = ["frame10.png", "frame2.png", "frame1.png", "frame33.png"]
    for n in names:
        cv2.imwrite(str(tmp_path / n), level_image(int(n[5:-4])))
    assert sorted(names, key=natural_key) == [
        "frame1.png",
        "frame2.png",
        "frame10.png",
        "frame33.png",
    ]
    src = ImageFolderSource(tmp_path)
    frames = list(src)
    assert isinstance(src, FrameSource) and src.mode == "mono" and len(src) == 4
    np.testing.assert_allclose([frame_level(f.image) for f in frames], [1, 2, 10, 33], atol=0.5)
    np.testing.assert_allclose([f.timestamp for f in frames], np.arange(4) / 25.0, atol=1e-12)
    assert frames[0].image.shape == (H, W, 3) and frames[0].image.dtype == np.uint8


@pytest.mark.parametrize("name", ["timestamps.txt", "times.txt"])
def test_timestamps_file(tmp_path: Path, name: str) -> None:
    times = [0.5, 0.57, 0.61]
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), level_image(i))
    (tmp_path / name).write_text("# t [s]\n" + "\n".join(f"{t}" for t in times) + "\n")
    np.testing.assert_allclose(
        [f.timestamp for f in ImageFolderSource(tmp_path)], times, atol=1e-12
    )
    # fps forces index / fps over the file
    ts = [f.timestamp for f in ImageFolderSource(tmp_path, fps=10)]
    np.testing.assert_allclose(ts, [0.0, 0.1, 0.2], atol=1e-12)


def test_euroc_style_csv_beside_folder(tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    stamps = [1403715273262142976, 1403715273312143104]
    for s in stamps:
        cv2.imwrite(str(data / f"{s}.png"), level_image(5))
    rows = "\n".join(f"{s},{s}.png" for s in reversed(stamps))
    (tmp_path / "data.csv").write_text("#timestamp [ns],filename\n" + rows + "\n")
    ts = [f.timestamp for f in ImageFolderSource(data)]
    np.testing.assert_allclose(ts, [s / 1e9 for s in stamps], rtol=0, atol=1e-6)


def test_timestamps_count_mismatch(tmp_path: Path) -> None:
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"a{i}.png"), level_image(i))
    (tmp_path / "timestamps.txt").write_text("0.0\n0.1\n")
    with pytest.raises(InputError, match="2 timestamps for 3 images"):
        ImageFolderSource(tmp_path)


def test_empty_and_missing_folder(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("no images")
    with pytest.raises(InputError, match="no images") as e:
        ImageFolderSource(tmp_path)
    assert e.value.path == str(tmp_path)
    with pytest.raises(InputError, match="not found"):
        ImageFolderSource(tmp_path / "nope")


def test_corrupt_image_after_good_frames(tmp_path: Path) -> None:
    for i in range(4):
        cv2.imwrite(str(tmp_path / f"f{i}.png"), level_image(10 * i))
    (tmp_path / "f2.png").write_bytes(np.random.default_rng(0).bytes(500))
    got = []
    with pytest.raises(FrameError) as e:
        for f in ImageFolderSource(tmp_path):
            got.append(frame_level(f.image))
    np.testing.assert_allclose(got, [0, 10], atol=0.5)
    assert e.value.frame == 2 and e.value.path == str(tmp_path / "f2.png")
    assert "cannot decode" in str(e.value)


def test_size_change_mid_sequence(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "f0.png"), level_image(1))
    cv2.imwrite(str(tmp_path / "f1.png"), level_image(2, w=W + 2))
    it = iter(ImageFolderSource(tmp_path))
    assert next(it).index == 0
    with pytest.raises(FrameError, match=f"{W + 2}x{H}, expected {W}x{H}") as e:
        next(it)
    assert e.value.frame == 1


def test_stereo_folders(tmp_path: Path) -> None:
    for side, base in (("left", 0), ("right", 100)):
        (tmp_path / side).mkdir()
        for i in (1, 2, 10):
            cv2.imwrite(str(tmp_path / side / f"im{i}.png"), level_image(base + i))
    src = StereoFolderSource(tmp_path)
    frames = list(src)
    assert src.mode == "stereo" and len(src) == 3
    np.testing.assert_allclose([frame_level(f.image) for f in frames], [1, 2, 10], atol=0.5)
    np.testing.assert_allclose([frame_level(f.right) for f in frames], [101, 102, 110], atol=0.5)
    (tmp_path / "right" / "im10.png").unlink()
    with pytest.raises(InputError, match="3 left images but 2 right images"):
        StereoFolderSource(tmp_path / "left", tmp_path / "right")


# ---------------------------------------------------------------------------------------------
# videos
# ---------------------------------------------------------------------------------------------


def test_mono_video(tmp_path: Path) -> None:
    levels = [10, 40, 70, 100, 130, 160, 190]
    src = MonoVideoSource(write_avi(tmp_path / "v.avi", levels, fps=10))
    frames = list(src)
    assert len(src) == 7 and len(frames) == 7 and src.frame_size() == (W, H)
    np.testing.assert_allclose([frame_level(f.image) for f in frames], levels, atol=3)
    np.testing.assert_allclose([f.timestamp for f in frames], np.arange(7) / 10, atol=1e-6)
    assert [f.index for f in frames] == list(range(7))
    ts = [f.timestamp for f in MonoVideoSource(tmp_path / "v.avi", fps=4)]
    np.testing.assert_allclose(ts, np.arange(7) / 4, atol=1e-12)


def test_video_missing_and_not_a_video(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found") as e:
        MonoVideoSource(tmp_path / "missing.mp4")
    assert "missing.mp4" in str(e.value)
    bad = tmp_path / "notes.mp4"
    bad.write_text("this is not a video\n" * 50)
    with pytest.raises(InputError, match="cannot open as a video") as e:
        MonoVideoSource(bad)
    assert e.value.path == str(bad)


@needs_ffmpeg
def test_truncated_mp4_keeps_good_frames(tmp_path: Path) -> None:
    frames = noise_frames(10)
    full = write_mp4(tmp_path / "full.mp4", frames)
    cut = tmp_path / "cut.mp4"
    data = full.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    got = []
    with pytest.raises(FrameError) as e:
        for f in MonoVideoSource(cut):
            got.append(f.image)
    assert 0 < len(got) < 10
    assert e.value.path == str(cut) and e.value.frame == len(got)
    assert "declares 10" in str(e.value)
    # the frames yielded before the error are the original ones (near-lossless encode)
    for i, im in enumerate(got):
        assert np.abs(im.astype(float) - frames[i]).mean() < 3.0


@needs_ffmpeg
def test_undecodable_frame_mid_file(tmp_path: Path) -> None:
    frames = noise_frames(10)
    data = bytearray(write_mp4(tmp_path / "full.mp4", frames).read_bytes())
    mid = len(data) // 2
    data[mid : mid + 3000] = np.random.default_rng(0).bytes(3000)  # garbage over frames ~4-5
    bad = tmp_path / "garbled.mp4"
    bad.write_bytes(bytes(data))
    got = []
    with pytest.raises(FrameError, match="stopped decoding") as e:
        for f in MonoVideoSource(bad):
            got.append(f.image)
    assert 0 < len(got) < 10 and e.value.frame == len(got) and e.value.path == str(bad)
    assert np.abs(got[0].astype(float) - frames[0]).mean() < 3.0


@needs_ffmpeg
def test_cv2_written_mp4_cut_in_half_is_input_error(tmp_path: Path) -> None:
    # cv2.VideoWriter puts the mp4 index at the end: a half file cannot even be opened
    path = tmp_path / "cv.mp4"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (W, H))
    for i in range(10):
        vw.write(level_image(20 * i))
    vw.release()
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="cannot open") as e:
        MonoVideoSource(path)
    assert e.value.path == str(path)


def test_stereo_two_videos_length_mismatch(tmp_path: Path) -> None:
    left = write_avi(tmp_path / "l.avi", [10, 20, 30, 40, 50])
    right = write_avi(tmp_path / "r.avi", [110, 120, 130])
    got = []
    with pytest.raises(FrameError, match="right video ended after 3 frames") as e:
        for f in StereoVideoSource(left, right):
            got.append((frame_level(f.image), frame_level(f.right)))
    np.testing.assert_allclose(got, [(10, 110), (20, 120), (30, 130)], atol=3)
    assert e.value.frame == 3 and e.value.path == str(right)


@pytest.mark.parametrize("layout", ["side-by-side", "top-bottom"])
def test_packed_stereo_video(tmp_path: Path, layout: str) -> None:
    path = tmp_path / "packed.avi"
    size = (2 * W, H) if layout == "side-by-side" else (W, 2 * H)
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, size)
    for i in range(4):
        a, b = level_image(30 + 10 * i), level_image(200 - 10 * i)
        vw.write(np.hstack([a, b]) if layout == "side-by-side" else np.vstack([a, b]))
    vw.release()
    src = StereoVideoSource(path, layout=layout)
    frames = list(src)
    assert src.frame_size() == (W, H) and len(frames) == 4
    for i, f in enumerate(frames):
        assert f.image.shape == (H, W, 3) and f.right.shape == (H, W, 3)
        # compare away from the seam (JPEG blocks mix the two halves at the border)
        np.testing.assert_allclose(f.image[8:-8, 8:-8].mean(), 30 + 10 * i, atol=3)
        np.testing.assert_allclose(f.right[8:-8, 8:-8].mean(), 200 - 10 * i, atol=3)
    with pytest.raises(InputError, match="either a right video or a layout"):
        StereoVideoSource(path)


# ---------------------------------------------------------------------------------------------
# recording layout
# ---------------------------------------------------------------------------------------------


def make_rig(w: int = W, h: int = H) -> StereoRig:
    K = np.array([[50.0, 0, w / 2], [0, 50.0, h / 2], [0, 0, 1]])
    cam = CameraModel(K=K, D=np.zeros(5), width=w, height=h)
    return StereoRig(left=cam, right=cam, R=np.eye(3), T=np.array([-0.005, 0.0, 0.0]))


def write_recording(folder: Path, n: int = 5) -> dict:
    """A tiny recording written by hand: MJPEG videos, OpenCV YAML in mm, TUM GT, depth npz."""
    folder.mkdir()
    write_avi(folder / "left.mp4", [20 * i for i in range(n)])
    write_avi(folder / "right.mp4", [20 * i + 5 for i in range(n)])
    rig = make_rig()
    fs = cv2.FileStorage(str(folder / "calib.yaml"), cv2.FILE_STORAGE_WRITE)
    for key, val in (("K1", rig.left.K), ("D1", np.zeros((1, 5))), ("K2", rig.right.K)):
        fs.write(key, val)
    fs.write("D2", np.zeros((1, 5)))
    fs.write("R", rig.R)
    fs.write("T", rig.T.reshape(3, 1) * 1000.0)
    fs.write("image_width", W)
    fs.write("image_height", H)
    fs.write("unit", "mm")
    fs.release()
    times = 100.0 + 0.04 * np.arange(n)
    (folder / "timestamps.txt").write_text("".join(f"{t:.6f}\n" for t in times))
    rng = np.random.default_rng(1)
    t = rng.normal(size=(n, 3)) * 0.01
    q = Rotation.random(n, random_state=2).as_quat()
    lines = [
        f"{ts:.6f} " + " ".join(f"{v:.9f}" for v in (*ti, *qi))
        for ts, ti, qi in zip(times, t, q, strict=True)
    ]
    (folder / "groundtruth.tum").write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(lines))
    depth = rng.uniform(0.02, 0.1, (2, H, W)).astype(np.float32)
    depth[0, 0, 0] = np.nan
    np.savez_compressed(folder / "depth_gt.npz", frames=np.array([0, 3]), depth=depth)
    return {"times": times, "t": t, "q": q, "depth": depth, "rig": rig}


def test_recording_source(tmp_path: Path) -> None:
    truth = write_recording(tmp_path / "rec")
    src = RecordingSource(tmp_path / "rec")
    frames = list(src)
    assert src.mode == "stereo" and len(src) == 5 and isinstance(src.calibration, StereoRig)
    np.testing.assert_allclose(src.calibration.T, truth["rig"].T, atol=1e-12)  # mm -> m
    np.testing.assert_allclose([f.timestamp for f in frames], truth["times"], atol=1e-6)
    np.testing.assert_allclose(
        [frame_level(f.right) for f in frames], 5 + 20 * np.arange(5), atol=3
    )
    ts, poses = src.ground_truth()
    np.testing.assert_allclose(ts, truth["times"], atol=1e-6)
    np.testing.assert_allclose(poses[:, :3, 3], truth["t"], atol=1e-8)
    np.testing.assert_allclose(
        poses[:, :3, :3], Rotation.from_quat(truth["q"]).as_matrix(), atol=1e-8
    )
    gd = src.gt_depth()
    assert sorted(gd) == [0, 3]
    np.testing.assert_array_equal(gd[3], truth["depth"][1])
    assert np.isnan(gd[0][0, 0])
    via_registry = open_source(tmp_path / "rec")
    assert isinstance(via_registry, RecordingSource)


def test_default_recording() -> None:
    from frontends.sources.registry import DEFAULT_RECORDING

    if not (DEFAULT_RECORDING / "left.mp4").is_file():
        pytest.skip(f"default recording not rendered yet: {DEFAULT_RECORDING}")
    src = open_source(None)
    assert isinstance(src, RecordingSource) and src.mode == "stereo"
    times = np.loadtxt(DEFAULT_RECORDING / "timestamps.txt")
    assert len(src) == len(times)
    first = next(iter(src))
    assert (first.image.shape[1], first.image.shape[0]) == src.calibration.left.size
    np.testing.assert_allclose(first.timestamp, times[0], atol=1e-9)


# ---------------------------------------------------------------------------------------------
# registry
# ---------------------------------------------------------------------------------------------


def test_registry_dispatch_and_checks(tmp_path: Path) -> None:
    write_avi(tmp_path / "l.avi", [10, 20, 30])
    write_avi(tmp_path / "r.avi", [11, 21, 31])
    assert isinstance(open_source(tmp_path / "l.avi"), MonoVideoSource)
    assert isinstance(open_source(tmp_path / "l.avi", right=tmp_path / "r.avi"), StereoVideoSource)
    with pytest.raises(InputError, match="expected a stereo source .* read as mono"):
        open_source(tmp_path / "l.avi", mode="stereo")
    # an explicit calibration overrides and is checked against the frames
    rig = make_rig()
    src = open_source(tmp_path / "l.avi", right=tmp_path / "r.avi", calib=rig)
    assert src.calibration is rig
    with pytest.raises(CalibrationError, match=f"frames are {W}x{H} but the calibration is for"):
        open_source(tmp_path / "l.avi", right=tmp_path / "r.avi", calib=make_rig(2 * W, 2 * H))
    with pytest.raises(CalibrationError, match="stereo source needs a stereo calibration"):
        open_source(tmp_path / "l.avi", right=tmp_path / "r.avi", calib=rig.left)
    # a stereo source asked for mono is read left-only
    mono = open_source(tmp_path / "l.avi", right=tmp_path / "r.avi", calib=rig, mode="mono")
    assert mono.mode == "mono" and mono.calibration is rig.left
    assert all(f.right is None for f in mono)
    # folders by content
    (tmp_path / "imgs").mkdir()
    cv2.imwrite(str(tmp_path / "imgs" / "a.png"), level_image(1))
    assert isinstance(open_source(tmp_path / "imgs"), ImageFolderSource)
    (tmp_path / "st" / "left").mkdir(parents=True)
    (tmp_path / "st" / "right").mkdir()
    for side in ("left", "right"):
        cv2.imwrite(str(tmp_path / "st" / side / "a.png"), level_image(1))
    assert isinstance(open_source(tmp_path / "st"), StereoFolderSource)
    # mask must match the frame size
    cv2.imwrite(str(tmp_path / "mask.png"), np.full((H, W), 255, np.uint8))
    assert open_source(tmp_path / "imgs", mask=tmp_path / "mask.png").mask.shape == (H, W)
    cv2.imwrite(str(tmp_path / "mask2.png"), np.full((H + 1, W), 255, np.uint8))
    with pytest.raises(InputError, match="mask is"):
        open_source(tmp_path / "imgs", mask=tmp_path / "mask2.png")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="folder not recognised"):
        open_source(tmp_path / "empty")
    with pytest.raises(InputError, match="source not found"):
        open_source(tmp_path / "nothing.mp4")


def test_registry_unreachable_url_is_stream_error() -> None:
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}/none.mjpg"
    with pytest.raises(StreamError, match="cannot open live stream") as e:
        open_source(url)
    assert e.value.path == url


# ---------------------------------------------------------------------------------------------
# real data
# ---------------------------------------------------------------------------------------------


def _T_BS(sensor_yaml: Path) -> np.ndarray:
    import yaml

    text = sensor_yaml.read_text().replace("%YAML:1.0", "")
    return np.array(yaml.safe_load(text)["T_BS"]["data"], dtype=float).reshape(4, 4)


def test_euroc_real() -> None:
    root = require_data("trajectories", "euroc-v101-micro")
    src = open_source(root)
    assert isinstance(src, EurocSource) and isinstance(src.calibration, StereoRig)
    frames = list(src)
    stamps = np.loadtxt(
        root / "mav0" / "cam0" / "data.csv", delimiter=",", dtype=np.int64, usecols=0
    )
    assert len(src) == len(frames) == len(stamps) == 20
    assert frames[0].image.shape == (480, 752, 3) and frames[0].right.shape == (480, 752, 3)
    np.testing.assert_allclose([f.timestamp for f in frames], stamps * 1e-9, rtol=0, atol=1e-6)
    raw = cv2.imread(
        str(root / "mav0" / "cam1" / "data" / f"{stamps[7]}.png"), cv2.IMREAD_GRAYSCALE
    )
    np.testing.assert_array_equal(frames[7].right[:, :, 0], raw)
    # GT: the TUM file's world-from-body poses composed with cam0's T_BS
    ts, poses = src.ground_truth()
    tum = np.loadtxt(root / "V101_gt_first20_TUMformat_from_evo.txt")
    T_wb = np.tile(np.eye(4), (len(tum), 1, 1))
    T_wb[:, :3, :3] = Rotation.from_quat(tum[:, 4:8]).as_matrix()
    T_wb[:, :3, 3] = tum[:, 1:4]
    T_bc = _T_BS(root / "mav0" / "cam0" / "sensor.yaml")
    np.testing.assert_allclose(ts, tum[:, 0], atol=1e-9)
    np.testing.assert_allclose(poses, T_wb @ T_bc, atol=1e-6)
    # every image has a GT pose within 1 ms (same clock)
    assert np.abs(ts[:, None] - stamps[None, :] * 1e-9).min(axis=0).max() < 1e-3


def test_euroc_groundtruth_csv(tmp_path: Path) -> None:
    root = require_data("trajectories", "euroc-v101-micro")
    csv_src = require_data("trajectories", "evo-test", "V102_groundtruth.csv")
    mav0 = tmp_path / "mav0"
    (mav0 / "state_groundtruth_estimate0").mkdir(parents=True)
    for cam in ("cam0", "cam1"):
        (mav0 / cam).symlink_to(root / "mav0" / cam)
    lines = csv_src.read_text().splitlines()[:11]
    (mav0 / "state_groundtruth_estimate0" / "data.csv").write_text("\n".join(lines) + "\n")
    ts, poses = EurocSource(tmp_path).ground_truth()
    data = np.loadtxt(lines[1:], delimiter=",")
    T_wb = np.tile(np.eye(4), (10, 1, 1))
    T_wb[:, :3, :3] = Rotation.from_quat(data[:, [5, 6, 7, 4]]).as_matrix()  # csv is w x y z
    T_wb[:, :3, 3] = data[:, 1:4]
    np.testing.assert_allclose(ts, data[:, 0] * 1e-9, atol=1e-9)
    np.testing.assert_allclose(poses, T_wb @ _T_BS(mav0 / "cam0" / "sensor.yaml"), atol=1e-6)


def test_seven_scenes_real() -> None:
    root = require_data("rgbd", "7scenes-redkitchen-150")
    src = open_source(root)
    assert isinstance(src, SevenScenesSource) and src.mode == "rgbd" and len(src) == 150
    np.testing.assert_allclose(src.calibration.K, np.loadtxt(root / "camera-intrinsics.txt"))
    assert src.calibration.size == (640, 480)
    ts, poses = src.ground_truth()
    assert poses.shape == (150, 4, 4)
    np.testing.assert_allclose(ts, np.arange(150) / 30.0, atol=1e-12)
    for i in (0, 77, 149):
        np.testing.assert_allclose(poses[i], np.loadtxt(root / f"frame-{i:06d}.pose.txt"))
    n = 0
    for f in src:
        n += 1
        if f.index not in (0, 149):
            continue
        raw = cv2.imread(str(root / f"frame-{f.index:06d}.depth.png"), cv2.IMREAD_UNCHANGED)
        valid = (raw > 0) & (raw < 65535)
        assert f.depth.dtype == np.float32 and f.depth.shape == (480, 640)
        np.testing.assert_allclose(f.depth[valid], raw[valid] / 1000.0, rtol=1e-6)
        assert np.all(f.depth[~valid] == 0) and (~valid).any()
        np.testing.assert_array_equal(
            f.image, cv2.imread(str(root / f"frame-{f.index:06d}.color.jpg"))
        )
    assert n == 150


def test_hamlyn_real() -> None:
    root = require_data("stereo-endo", "hamlyn-f7-heart")
    src = open_source(root)
    assert isinstance(src, HamlynSource) and len(src) == 1
    (f,) = list(src)
    assert f.image.shape == (288, 360, 3) and f.right.shape == (288, 360, 3)
    np.testing.assert_array_equal(f.right, cv2.imread(str(root / "f7_dynamic_deint_R_0100.png")))
    l2r = np.loadtxt(root / "calib.l2r.4x4")
    np.testing.assert_allclose(
        src.calibration.baseline, np.linalg.norm(l2r[:3, 3]) / 1000, rtol=1e-9
    )
    np.testing.assert_allclose(
        src.calibration.left.K, np.loadtxt(root / "calib.left.intrinsic.txt")
    )
    assert src.mask.shape == (288, 360)


def test_scared_real() -> None:
    root = require_data("stereo-endo", "scared-sample")
    src = open_source(root)
    assert isinstance(src, ScaredSource) and src.calibration is None and src.rectified
    (f,) = list(src)
    assert f.image.shape == (512, 590, 3) and f.right.shape == (512, 590, 3)
    (disp,) = src.gt_disparity().values()
    raw = cv2.imread(
        str(root / "SCARED" / "train" / "disparity" / "dataset_1_keyframe_2_frame_data000000.tiff"),
        cv2.IMREAD_UNCHANGED,
    )
    valid = raw > 0
    np.testing.assert_array_equal(np.isnan(disp), ~valid)
    np.testing.assert_allclose(disp[valid], raw[valid])
    assert 0.6 < valid.mean() < 0.72  # MANIFEST: about 66 % valid


def test_read_tum_matches_numpy() -> None:
    path = require_data("trajectories", "evo-test", "freiburg1_xyz-groundtruth.txt")
    ts, poses = read_tum(path)
    data = np.loadtxt(path)
    np.testing.assert_allclose(ts, data[:, 0])
    np.testing.assert_allclose(
        poses[:, :3, :3], Rotation.from_quat(data[:, 4:8]).as_matrix(), atol=1e-9
    )
    np.testing.assert_allclose(poses[:, :3, 3], data[:, 1:4])


def test_seven_scenes_nominal_intrinsics(tmp_path: Path) -> None:
    root = require_data("rgbd", "7scenes-redkitchen-150")
    for i in (0, 1):
        for kind in ("color.jpg", "depth.png", "pose.txt"):
            (tmp_path / f"frame-{i:06d}.{kind}").symlink_to(root / f"frame-{i:06d}.{kind}")
    src = open_source(tmp_path, fps=15)
    assert isinstance(src, SevenScenesSource) and len(src) == 2
    np.testing.assert_allclose(src.calibration.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    np.testing.assert_allclose([f.timestamp for f in src], [0.0, 1 / 15], atol=1e-12)
    (tmp_path / "frame-000001.pose.txt").unlink()
    assert src.ground_truth() is None


def test_euroc_without_groundtruth(tmp_path: Path) -> None:
    root = require_data("trajectories", "euroc-v101-micro")
    (tmp_path / "mav0").mkdir()
    for cam in ("cam0", "cam1"):
        (tmp_path / "mav0" / cam).symlink_to(root / "mav0" / cam)
    src = open_source(tmp_path / "mav0", mode="mono")
    assert src.mode == "mono" and src.ground_truth() is None
    assert src.calibration.size == (752, 480)
