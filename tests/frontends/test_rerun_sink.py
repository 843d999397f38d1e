"""RerunSink: drive it with a synthetic run, load the .rrd back with the Rerun SDK and compare
what was stored against what was sent (poses, images, features, depth, mesh, timings)."""

from __future__ import annotations

import io
import logging
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import psutil
import pytest
import rerun as rr

from engine.camera import pose_inverse, project, rectify_rig, transform_points
from engine.slam.sinks import NullSink
from engine.types import CameraModel, DepthMap, Frame, Keyframe, StepResult, StereoRig
from frontends import rerun_sink as rs

W, H = 160, 120
N_FRAMES = 12
LOST_FRAME = 7


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _pose(i: int) -> np.ndarray:
    """Known T_world_cam: a camera sliding along x and yawing slowly (metres)."""
    T = np.eye(4)
    T[:3, :3] = _rot_y(0.03 * i)
    T[:3, 3] = [0.002 * i, -0.001 * i, 0.0005 * i**2]
    return T


def _image(i: int) -> np.ndarray:
    """A BGR test image with distinct colours per channel that changes with the frame."""
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = 40  # blue: constant
    img[..., 1] = (xx * 255 // (W - 1)).astype(np.uint8)  # green: ramp in x
    img[..., 2] = ((yy + 3 * i) * 200 // (H + 3 * N_FRAMES)).astype(np.uint8)  # red: moving y ramp
    return img


def _rig() -> StereoRig:
    """A slightly verged stereo rig whose rectified K differs from the raw K."""
    K = np.array([[150.0, 0, 82.0], [0, 152.0, 58.0], [0, 0, 1]])
    D = np.array([-0.1, 0.02, 0.0, 0.0, 0.0])
    cam = CameraModel(K=K, D=D, width=W, height=H)
    return StereoRig(left=cam, right=cam, R=_rot_y(0.02), T=np.array([-0.005, 0.0, 0.0]))


class _Run:
    """What the test sent: enough ground truth to compare the recording against."""

    def __init__(self) -> None:
        self.poses: dict[int, np.ndarray] = {}
        self.images: dict[int, np.ndarray] = {}
        self.features: dict[int, np.ndarray] = {}
        self.timings: dict[int, dict[str, float]] = {}
        self.keyframes: list[Keyframe] = []
        self.depth: DepthMap | None = None
        self.mesh: tuple[np.ndarray, np.ndarray] | None = None
        self.map_points: np.ndarray | None = None


def _drive(sink: rs.RerunSink, calibration: object) -> _Run:
    """Run a synthetic session through the sink: frames, keyframes 0 and 6, a depth, map, mesh."""
    rng = np.random.default_rng(3)
    run = _Run()
    sink.on_start(calibration, "stereo")
    landmarks_uv = rng.uniform([5, 5], [W - 5, H - 5], size=(30, 2)).astype(np.float32)
    kf_poses: dict[int, np.ndarray] = {}
    for i in range(N_FRAMES):
        T, img = _pose(i), _image(i)
        feats = landmarks_uv[: 20 + i] + np.float32(0.5 * i)
        timings = {"track": 1.0 + i, "pose_graph": 0.25 * i}
        kf = None
        if i in (0, 6):
            kf = Keyframe(
                id=len(kf_poses),
                frame_index=i,
                timestamp=0.05 * i,
                T_world_cam=T,
                image=img,
                T_world_image=T,
            )
            kf_poses[kf.id] = T
            run.keyframes.append(kf)
        result = StepResult(
            frame_index=i,
            timestamp=0.05 * i,
            T_world_cam=T,
            tracked=i != LOST_FRAME,
            keyframe=kf,
            features=feats,
            track_ids=np.arange(len(feats), dtype=np.int64) + 100,
            timings_ms=timings,
            rectified=img,
            n_inliers=len(feats) - 2,
        )
        sink.on_frame(Frame(index=i, timestamp=0.05 * i, image=img), result)
        run.poses[i], run.images[i], run.features[i], run.timings[i] = T, img, feats, timings
        if kf is not None:
            sink.on_keyframe(kf, dict(kf_poses))
        if i == 6:
            z = rng.uniform(0.02, 0.1, size=(H, W)).astype(np.float32)
            z[:10] = np.nan
            conf = np.where(np.isfinite(z), 0.8, 0.0).astype(np.float32)
            run.depth = DepthMap(
                depth=z, confidence=conf, K=_rig().left.K, R_cam_depth=_rot_y(-0.01)
            )
            sink.on_depth(kf, run.depth)
            run.map_points = rng.normal(size=(50, 3))
            sink.on_map(run.map_points, rng.integers(0, 255, size=(50, 3), dtype=np.uint8))
    verts = rng.normal(size=(37, 3))
    tris = rng.integers(0, 37, size=(21, 3))
    run.mesh = (verts, tris)
    sink.on_mesh(verts, tris, np.full((37, 3), 200, np.uint8))
    sink.close()
    return run


def _load(path: Path) -> tuple[dict[str, list[dict]], dict[str, dict[str, list]]]:
    """Read an .rrd: entity -> temporal rows (column -> value); entity -> column -> static."""
    temporal: dict[str, list[dict]] = defaultdict(list)
    static: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for chunk in rr.chunk.RrdReader(path).stream():
        table = chunk.to_record_batch().to_pydict()
        table.pop("rerun.controls.RowId")
        if chunk.is_static:
            for c, values in table.items():
                static[chunk.entity_path][c].extend(values)
        else:
            rows = [
                dict(zip(table, values, strict=True))
                for values in zip(*table.values(), strict=True)
            ]
            temporal[chunk.entity_path].extend(rows)
    return temporal, static


def _rows(temporal: dict, entity: str, component: str) -> dict[int, object]:
    """frame index -> the (non-null) value of one component of an entity (the last one logged)."""
    return {
        r["frame"]: r[component] for r in temporal["/" + entity] if r.get(component) is not None
    }


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[_Run, dict, dict, Path]:
    path = tmp_path_factory.mktemp("rr") / "run.rrd"
    sink = rs.RerunSink(path=path, jpeg_quality=95)
    run = _drive(sink, rectify_rig(_rig()))
    temporal, static = _load(path)
    return run, temporal, static, path


def test_entity_tree(recording: tuple) -> None:
    _, temporal, static, _ = recording
    paths = set(temporal) | set(static)
    expected = {
        rs.WORLD, rs.CAM, rs.IMAGE, rs.FEATURES, rs.KEYFRAMES, rs.FRUSTA, rs.GRAPH, rs.DEPTH_KF,
        rs.DEPTH, rs.MAP, rs.MESH, rs.CONF, rs.LOG, f"{rs.TIMINGS}/track",
        f"{rs.TIMINGS}/pose_graph", f"{rs.STATS}/inliers", f"{rs.TRAJ}/00000",
    }  # fmt: skip
    missing = {"/" + p for p in expected} - paths
    assert not missing, f"entities missing from the recording: {missing}"
    assert rr.chunk.RrdReader(recording[3]).blueprints(), "no blueprint stored in the .rrd"


def test_one_pose_and_image_per_frame_and_pose_round_trip(recording: tuple) -> None:
    run, temporal, _, _ = recording
    translations = _rows(temporal, rs.CAM, "Transform3D:translation")
    rotations = _rows(temporal, rs.CAM, "Transform3D:mat3x3")
    blobs = _rows(temporal, rs.IMAGE, "EncodedImage:blob")
    assert sorted(translations) == list(range(N_FRAMES))
    assert sorted(blobs) == list(range(N_FRAMES))
    for i, T in run.poses.items():
        # Stored as float32; Rerun matrices are column-major.
        np.testing.assert_allclose(np.asarray(translations[i][0]), T[:3, 3], atol=1e-7)
        R = np.asarray(rotations[i][0], dtype=np.float64).reshape(3, 3, order="F")
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-6)


def test_image_is_rgb_jpeg_of_the_bgr_input(recording: tuple) -> None:
    Image = pytest.importorskip("PIL.Image")
    run, temporal, _, _ = recording
    blobs = _rows(temporal, rs.IMAGE, "EncodedImage:blob")
    media = _rows(temporal, rs.IMAGE, "EncodedImage:media_type")
    assert media[3][0] == "image/jpeg"
    # PIL decodes independently of OpenCV and returns RGB: it must equal the BGR input reversed.
    rgb = np.asarray(Image.open(io.BytesIO(bytes(blobs[3][0]))).convert("RGB")).astype(float)
    np.testing.assert_allclose(rgb, run.images[3][..., ::-1].astype(float), atol=12)
    assert np.abs(rgb - run.images[3][..., ::-1]).mean() < 2.0


def test_pinhole_is_the_rectified_camera(recording: tuple) -> None:
    _, _, static, _ = recording
    rect = rectify_rig(_rig())
    cols = static["/" + rs.IMAGE]
    K = np.asarray(cols["Pinhole:image_from_camera"][0][0]).reshape(3, 3, order="F")
    np.testing.assert_allclose(K, rect.K, rtol=1e-6)
    assert not np.allclose(K, _rig().left.K, rtol=1e-3), "rectified K should differ from raw K"
    np.testing.assert_allclose(cols["Pinhole:resolution"][0][0], [W, H])
    assert static["/" + rs.CAM]["ViewCoordinates:xyz"], "camera ViewCoordinates not logged"


def test_features_timings_and_tracking_lost(recording: tuple) -> None:
    run, temporal, _, _ = recording
    feats = _rows(temporal, rs.FEATURES, "Points2D:positions")
    assert sorted(feats) == list(range(N_FRAMES))
    for i, f in feats.items():
        np.testing.assert_allclose(np.asarray(f), run.features[i], atol=1e-6)
    for stage in ("track", "pose_graph"):
        got = _rows(temporal, f"{rs.TIMINGS}/{stage}", "Scalars:scalars")
        assert sorted(got) == list(range(N_FRAMES))
        np.testing.assert_allclose(
            [got[i][0] for i in range(N_FRAMES)], [run.timings[i][stage] for i in range(N_FRAMES)]
        )
    texts = _rows(temporal, rs.LOG, "TextLog:text")
    assert any("tracking lost" in t[0] for f, t in texts.items() if f == LOST_FRAME), texts
    assert any("recovered" in t[0] for f, t in texts.items() if f == LOST_FRAME + 1), texts


def test_trajectory_blocks_hold_the_tracked_positions(recording: tuple) -> None:
    run, temporal, _, _ = recording
    strips = _rows(temporal, f"{rs.TRAJ}/00000", "LineStrips3D:strips")
    last = np.asarray(strips[max(strips)][0])
    expected = np.array([run.poses[i][:3, 3] for i in range(N_FRAMES) if i != LOST_FRAME])
    np.testing.assert_allclose(last, expected, atol=1e-7)


def test_trajectory_blocks_join_up(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(rs, "TRAJ_BLOCK", 4)
    path = tmp_path / "blocks.rrd"
    run = _drive(rs.RerunSink(path=path), _rig().left)
    temporal, _ = _load(path)
    blocks = sorted(e for e in temporal if e.startswith(f"/{rs.TRAJ}/"))
    assert len(blocks) >= 3
    # Each block starts at the previous block's last point; together they give the whole path.
    joined = []
    for k, entity in enumerate(blocks):
        strips = _rows(temporal, entity.lstrip("/"), "LineStrips3D:strips")
        pts = np.asarray(strips[max(strips)][0])
        if k > 0:
            np.testing.assert_allclose(pts[0], joined[-1], atol=1e-9)
            pts = pts[1:]
        joined.extend(pts)
    expected = np.array([run.poses[i][:3, 3] for i in range(N_FRAMES) if i != LOST_FRAME])
    np.testing.assert_allclose(np.asarray(joined), expected, atol=1e-7)


def test_keyframes_graph_depth_and_mesh(recording: tuple) -> None:
    run, temporal, _, _ = recording
    kf = _rows(temporal, rs.KEYFRAMES, "Points3D:positions")
    assert sorted(kf) == [0, 6]
    np.testing.assert_allclose(
        np.asarray(kf[6]), [k.T_world_cam[:3, 3] for k in run.keyframes], atol=1e-7
    )
    graph = _rows(temporal, rs.GRAPH, "LineStrips3D:strips")
    assert len(graph[6]) == 1 and len(graph[6][0]) == 2
    # Frusta: apex at each keyframe centre, far corners project onto the image corners.
    segs = np.asarray(_rows(temporal, rs.FRUSTA, "LineStrips3D:strips")[6]).reshape(2, 8, 2, 3)
    K_rect = rectify_rig(_rig()).K
    for kf_, seg in zip(run.keyframes, segs, strict=True):
        np.testing.assert_allclose(seg[:4, 0], np.tile(kf_.T_world_cam[:3, 3], (4, 1)), atol=1e-7)
        corners_cam = transform_points(pose_inverse(kf_.T_world_cam), seg[:4, 1])
        uv = project(K_rect, corners_cam)
        np.testing.assert_allclose(uv, [[0, 0], [W, 0], [W, H], [0, H]], atol=1e-3)
    # Depth: its keyframe's pose, the depth rotation, its own K and the values (0.1 mm steps).
    kf_T = _rows(temporal, rs.DEPTH_KF, "Transform3D:translation")
    np.testing.assert_allclose(kf_T[6][0], run.keyframes[1].T_world_cam[:3, 3], atol=1e-7)
    R = _rows(temporal, rs.DEPTH, "Transform3D:mat3x3")
    np.testing.assert_allclose(
        np.reshape(R[6][0], (3, 3), order="F"), run.depth.R_cam_depth, atol=1e-6
    )
    K = _rows(temporal, rs.DEPTH, "Pinhole:image_from_camera")
    np.testing.assert_allclose(np.reshape(K[6][0], (3, 3), order="F"), run.depth.K, rtol=1e-6)
    blob = _rows(temporal, rs.DEPTH, "EncodedDepthImage:blob")[6][0]
    meter = _rows(temporal, rs.DEPTH, "EncodedDepthImage:meter")[6][0]
    q = cv2.imdecode(np.frombuffer(bytes(blob), np.uint8), cv2.IMREAD_UNCHANGED)
    assert q.dtype == np.uint16 and q.shape == (H, W)
    z = run.depth.depth
    np.testing.assert_allclose(q[10:] / meter, z[10:], atol=0.5e-4 + 1e-7)
    assert np.all(q[:10] == 0), "unknown depth must be stored as 0"
    # Map and mesh sizes.
    assert len(_rows(temporal, rs.MAP, "Points3D:positions")[6]) == 50
    verts = _rows(temporal, rs.MESH, "Mesh3D:vertex_positions")
    tris = _rows(temporal, rs.MESH, "Mesh3D:triangle_indices")
    (v,) = verts.values()
    (t,) = tris.values()
    assert len(v) == len(run.mesh[0]) and len(t) == len(run.mesh[1])
    np.testing.assert_allclose(np.asarray(v), run.mesh[0], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(t), run.mesh[1])


def test_image_stride_and_raw_images(tmp_path: Path) -> None:
    path = tmp_path / "stride.rrd"
    sink = rs.RerunSink(path=path, image_stride=3, jpeg_quality=None)
    run = _drive(sink, _rig().left)
    temporal, static = _load(path)
    images = _rows(temporal, rs.IMAGE, "Image:buffer")
    assert sorted(images) == list(range(0, N_FRAMES, 3))
    assert sorted(_rows(temporal, rs.CAM, "Transform3D:translation")) == list(range(N_FRAMES))
    # Raw images keep the BGR bytes exactly.
    np.testing.assert_array_equal(
        np.frombuffer(bytes(images[3][0]), np.uint8), run.images[3].ravel()
    )
    fmt = _rows(temporal, rs.IMAGE, "Image:format")[3][0]
    assert (fmt["width"], fmt["height"]) == (W, H)
    assert fmt["color_model"] == rr.ColorModel.BGR.value
    # A CameraModel calibration shows its own K.
    K = np.asarray(static["/" + rs.IMAGE]["Pinhole:image_from_camera"][0][0]).reshape(
        3, 3, order="F"
    )
    np.testing.assert_allclose(K, _rig().left.K, rtol=1e-6)


def test_logging_failures_never_raise_and_warn_once(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "bad.rrd"
    sink = rs.RerunSink(path=path)
    sink.on_start(None, "mono")
    bad = StepResult(frame_index=0, timestamp=0.0, T_world_cam=np.eye(3), tracked=True)
    img = _image(0)
    with caplog.at_level(logging.WARNING, logger=rs.__name__):
        for _ in range(3):
            sink.on_frame(Frame(index=0, timestamp=0.0, image=img), bad)
            sink.on_mesh(np.zeros((4, 3)), "not triangles", None)
    warnings = [r for r in caplog.records if "rerun logging failed" in r.getMessage()]
    assert len(warnings) == 2, [r.getMessage() for r in warnings]
    # The sink still works after failures (no calibration: a nominal pinhole from the image).
    good = StepResult(
        frame_index=1, timestamp=0.1, T_world_cam=_pose(1), tracked=True, rectified=img
    )
    sink.on_frame(Frame(index=1, timestamp=0.1, image=img), good)
    sink.close()
    temporal, static = _load(path)
    np.testing.assert_allclose(
        _rows(temporal, rs.CAM, "Transform3D:translation")[1][0], _pose(1)[:3, 3], atol=1e-7
    )
    assert static["/" + rs.IMAGE]["Pinhole:resolution"][0][0] == [W, H]


def test_open_sink(tmp_path: Path) -> None:
    assert isinstance(rs.open_sink(None, spawn=False, serve=False), NullSink)
    sink = rs.open_sink(tmp_path / "sub" / "x.rrd", image_stride=2)
    assert isinstance(sink, rs.RerunSink) and sink.image_stride == 2
    sink.close()
    assert (tmp_path / "sub" / "x.rrd").is_file()


def test_rerun_cli_verifies_the_file(recording: tuple) -> None:
    exe = Path(sys.executable).with_name("rerun")
    if not exe.is_file():
        exe = Path(shutil.which("rerun") or "")
    if not exe.is_file():
        pytest.skip("rerun CLI not installed")
    out = subprocess.run(
        [str(exe), "rrd", "verify", str(recording[3])], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stdout + out.stderr


def test_on_texture_named_meshes_and_images(tmp_path: Path) -> None:
    path = tmp_path / "tex.rrd"
    sink = rs.RerunSink(path=path, jpeg_quality=None)
    verts = np.array([[0, 0, 0.05], [0.01, 0, 0.05], [0, 0.01, 0.05]], dtype=np.float64)
    tris = np.array([[0, 1, 2]])
    atlas = np.zeros((4, 5, 3), np.uint8)
    atlas[..., 0] = 200  # blue in BGR
    gain = _image(2)
    sink.on_texture(images={"gain/000007": gain})
    sink.on_texture(name="regions", vertices=verts, triangles=tris, vertex_colors=[[255, 0, 0]] * 3)
    sink.on_texture(
        name="after", vertices=verts, triangles=tris, texcoords=[[0, 0], [1, 0], [0, 1]],
        texture=atlas,
    )  # fmt: skip
    sink.on_texture(vertices=verts, triangles=tris)
    sink.close()
    temporal, _ = _load(path)

    def last(entity: str, component: str) -> object:
        rows = temporal["/" + entity]
        return [r[component] for r in rows if r.get(component) is not None][-1]

    img = last(f"{rs.TEXTURE_IMAGES}/gain/000007", "Image:buffer")
    np.testing.assert_array_equal(np.frombuffer(bytes(img[0]), np.uint8), gain.ravel())
    pos = np.asarray(last(f"{rs.TEXTURE_MESHES}/regions", "Mesh3D:vertex_positions"))
    np.testing.assert_allclose(pos, verts, atol=1e-7)
    # Colours are packed RGBA (0xRRGGBBAA).
    assert last(f"{rs.TEXTURE_MESHES}/regions", "Mesh3D:vertex_colors") == [0xFF0000FF] * 3
    tex = np.asarray(last(f"{rs.TEXTURE_MESHES}/after", "Mesh3D:albedo_texture_buffer"), np.uint8)
    np.testing.assert_array_equal(tex.reshape(4, 5, 3), atlas[..., ::-1])  # stored as RGB
    # Without a name the mesh goes to the textured-mesh entity.
    assert len(temporal["/" + rs.TEXTURED]) == 1


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening(pid: int) -> dict[int, str]:
    """port -> address of every listening TCP socket and bound UDP socket of a process tree."""
    root = psutil.Process(pid)
    found = {}
    for p in [root, *root.children(recursive=True)]:
        for c in p.net_connections(kind="inet"):
            if c.status == psutil.CONN_LISTEN or (c.status == psutil.CONN_NONE and not c.raddr):
                found[c.laddr.port] = c.laddr.ip
    return found


def _terminal_sigint() -> None:
    """In the child: Ctrl-C's default disposition, as under a terminal (a test run in the
    background inherits SIGINT ignored, and Python then keeps ignoring it)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_serve_listens_on_loopback_only(tmp_path: Path) -> None:
    """`endofuse run --serve`: a real run on free ports; every socket the process and its
    children listen on is 127.0.0.1/::1, the web viewer answers there, Ctrl-C ends it all."""
    import signal
    import urllib.request

    root = Path(__file__).resolve().parents[2]
    web, grpc = _free_port(), _free_port()
    cmd = [
        sys.executable, "-m", "frontends.cli", "run", "--max-frames", "3", "--serve",
        "--port", str(web), "--grpc-port", str(grpc), "--out", str(tmp_path / "run"),
    ]  # fmt: skip
    p = subprocess.Popen(
        cmd,
        cwd=root,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_terminal_sigint,
    )
    try:
        lines = []
        for line in p.stdout:  # the run, then "serving ...", then it waits for Ctrl-C
            lines.append(line)
            if line.startswith("serving"):
                break
        assert lines and lines[-1] == (
            f"serving the Rerun web viewer at http://127.0.0.1:{web}/?url=rerun+http://"
            f"127.0.0.1:{grpc}/proxy; Ctrl-C to stop\n"
        ), "".join(lines)
        found = _listening(p.pid)
        assert {web, grpc} <= set(found), found
        assert set(found.values()) <= {"127.0.0.1", "::1"}, found
        html = urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10).read()
        assert b"rerun" in html.lower() and b"<html" in html.lower()
        children = psutil.Process(p.pid).children(recursive=True)
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=30) == 0
        assert "rerun_sink" not in p.stderr.read()  # no warning: loopback is not exposed
        psutil.wait_procs(children, timeout=10)
        assert not any(c.is_running() for c in children)  # the web viewer went with it
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)


def test_serving_beyond_loopback_warns(caplog: pytest.LogCaptureFixture) -> None:
    import os

    assert rs.is_loopback("127.0.0.1") and rs.is_loopback("::1") and rs.is_loopback("localhost")
    assert not rs.is_loopback("0.0.0.0") and not rs.is_loopback("192.168.1.5")
    assert not rs.is_loopback("scope.example.org")
    web, grpc = _free_port(), _free_port()
    with caplog.at_level(logging.WARNING, logger="frontends.rerun_sink"):
        sink = rs.RerunSink(serve=True, host="0.0.0.0", web_port=web, grpc_port=grpc)
    try:
        assert any(
            "serving the Rerun viewer on 0.0.0.0: anyone who can reach this machine" in r.message
            for r in caplog.records
        )
        assert _listening(os.getpid()).get(web) == "0.0.0.0"  # --host is what is bound
    finally:
        rs._stop(sink.web_viewer)
        sink.stream.disconnect()


def test_spawned_viewer_binds_the_host() -> None:
    """--spawn: rr.spawn's viewer listens on 0.0.0.0:9876; ours binds the host (a headless
    viewer here: no display), and an open one on that port is reused."""
    port = _free_port()
    before = {c.pid for c in psutil.Process().children(recursive=True)}
    url = rs.spawn_viewer("127.0.0.1", port, extra_args=("--headless",))
    viewers = [c for c in psutil.Process().children(recursive=True) if c.pid not in before]
    try:
        assert url == f"rerun+http://127.0.0.1:{port}/proxy" and len(viewers) == 1
        assert _listening(viewers[0].pid) == {port: "127.0.0.1"}
        assert rs.spawn_viewer("127.0.0.1", port) == url  # reused: no second viewer
        assert {c.pid for c in psutil.Process().children(recursive=True)} - before == {
            viewers[0].pid
        }
    finally:
        for v in viewers:
            v.terminate()
        psutil.wait_procs(viewers, timeout=10)


class _Tee:
    """Forwards to a sink and keeps what each frame's step returned."""

    def __init__(self, sink: rs.RerunSink) -> None:
        self.sink, self.results = sink, {}

    def __getattr__(self, name: str) -> object:
        return getattr(self.sink, name)

    def on_frame(self, frame: Frame, result: StepResult) -> None:
        self.results[result.frame_index] = result
        self.sink.on_frame(frame, result)


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def test_stereo_run_logs_each_image_under_its_rectified_camera(tmp_path: Path) -> None:
    """A real stereo run (the embedded recording): the rectified image is shown under the
    rectified camera's pose T_world_cam @ R1^T, not the unrectified camera's (off by R1), so the
    logged map projects through the logged pose and Pinhole onto the logged features."""
    from scipy.spatial import cKDTree

    from engine.config import Config
    from engine.slam.pipeline import Engine
    from frontends.runner import Runner
    from frontends.sources.recording import RecordingSource
    from frontends.sources.registry import DEFAULT_RECORDING

    src = RecordingSource(DEFAULT_RECORDING)
    cfg = Config.load(None, "stereo")
    cfg.run.async_backend = False
    path = tmp_path / "run.rrd"
    tee = _Tee(rs.RerunSink(path=path, image_stride=1))
    Runner(Engine(cfg, src.calibration), src, tmp_path / "run", cfg, sink=tee,
           max_frames=8, progress=False).run()  # fmt: skip
    # R1 from OpenCV's rectification of the rig, independently of the engine.
    R1 = rectify_rig(src.calibration).R1
    assert _angle_deg(R1) > 0.1, "the rig must be rectified by a visible rotation"
    temporal, static = _load(path)
    K = np.reshape(static["/" + rs.IMAGE]["Pinhole:image_from_camera"][0][0], (3, 3), order="F")
    map_points = _rows(temporal, rs.MAP, "Points3D:positions")
    features = _rows(temporal, rs.FEATURES, "Points2D:positions")
    translations = _rows(temporal, rs.CAM, "Transform3D:translation")
    rotations = _rows(temporal, rs.CAM, "Transform3D:mat3x3")
    images = _rows(temporal, rs.IMAGE, "EncodedImage:blob")
    keyframes = [r.keyframe for r in tee.results.values() if r.keyframe is not None]
    assert len(keyframes) >= 1 and sorted(images) == sorted(tee.results)
    for kf in keyframes:
        r = tee.results[kf.frame_index]
        T_rect = r.T_world_cam.copy()
        T_rect[:3, :3] = r.T_world_cam[:3, :3] @ R1.T  # world-from-rectified camera
        R_logged = np.asarray(rotations[kf.frame_index][0], np.float64).reshape(3, 3, order="F")
        np.testing.assert_allclose(R_logged, T_rect[:3, :3], atol=2e-6)
        np.testing.assert_allclose(translations[kf.frame_index][0], T_rect[:3, 3], atol=1e-6)
        # Off the unrectified camera by R1's angle (the bug logged it there).
        off = _angle_deg(R_logged.T @ r.T_world_cam[:3, :3])
        np.testing.assert_allclose(off, _angle_deg(R1), atol=1e-3)
        # The keyframe pairs its (rectified) image with the same rectified pose.
        np.testing.assert_allclose(kf.T_world_image, T_rect, atol=1e-12)
        np.testing.assert_allclose(kf.T_world_cam, r.T_world_cam, atol=1e-12)
        # All from the recording: the keyframe's map through the logged camera lands on the
        # logged features (measured 0.09 px median; 3.4 px under the unrectified pose).
        P = np.asarray(map_points[kf.frame_index], np.float64).reshape(-1, 3)
        t = np.asarray(translations[kf.frame_index][0], np.float64)
        uv = project(K, (P - t) @ R_logged)
        uv_features = np.asarray(features[kf.frame_index], np.float64).reshape(-1, 2)
        assert len(P) > 100 and len(uv_features) > 100
        assert np.median(cKDTree(uv_features).query(uv)[0]) < 0.5
