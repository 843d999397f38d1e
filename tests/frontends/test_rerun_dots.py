"""Rerun logging of a dot scan: render a plane target with the simulator, scan it, log it, load the
.rrd back and compare what was stored against the scan and the simulator's ground truth."""

from __future__ import annotations

import json
import logging

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from engine.active.dots import STATUS_NAMES, scan
from engine.active.rays import ActiveRig
from frontends import rerun_dots as rd
from frontends.cli_scan import app as scan_app
from frontends.rig_io import save_rig
from frontends.sources.sim import dots as ds
from tests.frontends.test_rerun_sink import _load

MM = 1e-3


def _value(temporal: dict, entity: str, component: str, step: int = 0) -> list:
    """The value of one component of an entity logged at a step of the scan timeline."""
    (row,) = [r for r in temporal["/" + entity] if r["scan"] == step and r.get(component)]
    return row[component]


@pytest.fixture(scope="module")
def scanned(tmp_path_factory: pytest.TempPathFactory):
    """The true rig, its ActiveRig, a rendered plane at 30 mm, its scan and the recording."""
    rig = ds.default_rig()
    ar = ActiveRig(rig.camera, rig.projector, rig.R, rig.T, rig.dots, rig.dot_rows, rig.dot_cols)
    shot = ds.render_dots(rig, ds.plane_target(30 * MM), ss=1)
    det, m, irregular = scan(shot.image, ar)
    path = tmp_path_factory.mktemp("rr") / "scan.rrd"
    assert rd.log_scan(path, shot.image, ar, det, m, irregular)
    temporal, static = _load(path)
    return rig, ar, shot, det, m, irregular, temporal, static, path


def test_entity_tree(scanned) -> None:
    *_, temporal, static, _ = scanned
    paths = {p.lstrip("/") for p in set(temporal) | set(static)}
    expected = {
        rd.SCAN, rd.CAM_IMAGE, rd.CAM_DOTS, rd.PROJECTOR, rd.PROJ_IMAGE, rd.PROJ_GRID,
        rd.PROJ_EPIPOLAR, rd.PROJ_MATCHES, rd.RAYS_CAMERA, rd.RAYS_PROJECTOR, rd.POINTS,
        rd.SUMMARY,
    }  # fmt: skip
    assert expected <= paths, expected - paths
    # Static: frames, pinholes, the pose and the grid; per scan: everything measured.
    for e in (rd.SCAN, rd.CAM_IMAGE, rd.PROJECTOR, rd.PROJ_IMAGE, rd.PROJ_GRID):
        assert "/" + e in static, e
    for e in expected - {rd.SCAN, rd.PROJECTOR, rd.PROJ_IMAGE, rd.PROJ_GRID}:
        assert "/" + e in temporal, e


def test_dot_counts_match_the_summary(scanned) -> None:
    rig, ar, shot, det, m, irregular, temporal, static, _ = scanned
    summary = m.summary()
    assert summary["matched"] > 900  # a plane at 30 mm: nearly all 1024 dots
    # Camera dots: every blob, with its status as class id.
    uv = np.asarray(_value(temporal, rd.CAM_DOTS, "Points2D:positions"))
    cls = np.asarray(_value(temporal, rd.CAM_DOTS, "Points2D:class_ids"))
    assert len(uv) == len(cls) == summary["found"] + int(irregular.sum())
    np.testing.assert_allclose(uv, det.uv, atol=1e-4)
    for code, name in STATUS_NAMES.items():
        assert int(np.sum(cls == code)) == summary[name], name
    assert int(np.sum(cls == rd.IRREGULAR)) == int(irregular.sum())
    # The class ids follow the annotation context's labels.
    ctx = static["/" + rd.SCAN]["AnnotationContext:context"][0][0]
    labels = {c["class_id"]: c["class_description"]["info"]["label"] for c in ctx}
    assert labels == rd.STATUS
    # One epipolar segment per regular dot; one highlighted projector dot and point per match.
    strips = _value(temporal, rd.PROJ_EPIPOLAR, "LineStrips2D:strips")
    assert len(strips) == summary["found"]
    chosen = np.asarray(_value(temporal, rd.PROJ_MATCHES, "Points2D:positions"))
    P = np.asarray(_value(temporal, rd.POINTS, "Points3D:positions"))
    assert len(chosen) == len(P) == summary["matched"]
    assert len(static["/" + rd.PROJ_GRID]["Points2D:positions"][0]) == 32 * 32
    assert len(_value(temporal, rd.POINTS, "gap_m")) == summary["matched"]


def test_geometry_against_the_truth(scanned) -> None:
    rig, ar, shot, det, m, irregular, temporal, static, _ = scanned
    ok = m.matched
    k = m.proj_index[ok]
    truth = shot.dot_xyz[k]  # the simulator's lit point of each matched projector dot
    P = np.asarray(_value(temporal, rd.POINTS, "Points3D:positions"), float)
    np.testing.assert_allclose(P, truth, atol=0.2 * MM)  # triangulation on the true rig
    # Rays: camera centre -> point and projector centre -> point; ends equal the points.
    cam = np.asarray(_value(temporal, rd.RAYS_CAMERA, "LineStrips3D:strips"), float)
    pro = np.asarray(_value(temporal, rd.RAYS_PROJECTOR, "LineStrips3D:strips"), float)
    assert cam.shape == pro.shape == (ok.sum(), 2, 3)
    np.testing.assert_allclose(cam[:, 1], m.points[ok], atol=1e-8)
    np.testing.assert_allclose(pro[:, 1], m.points[ok], atol=1e-8)
    np.testing.assert_allclose(cam[:, 0], 0.0, atol=1e-12)
    c_p = np.broadcast_to(-rig.R.T @ rig.T, (ok.sum(), 3))
    np.testing.assert_allclose(pro[:, 0], c_p, atol=1e-9)
    # Projector pose: the logged T_cam_proj, inverted, maps the true points into the projector,
    # where its own model projects them onto the matched grid dots.
    t = np.asarray(static["/" + rd.PROJECTOR]["Transform3D:translation"][0][0], float)
    R = np.reshape(static["/" + rd.PROJECTOR]["Transform3D:mat3x3"][0][0], (3, 3), order="F")
    Xp = (truth - t) @ R  # rows: R^T (x - t)
    uvp, _ = cv2.projectPoints(
        Xp.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), rig.projector.K, rig.projector.D
    )
    np.testing.assert_allclose(uvp.reshape(-1, 2), rig.dots[k], atol=0.5)
    # The highlighted projector dots are the matched grid dots, each near its epipolar segment.
    chosen = np.asarray(_value(temporal, rd.PROJ_MATCHES, "Points2D:positions"), float)
    np.testing.assert_allclose(chosen, rig.dots[k], atol=1e-3)
    strips = _value(temporal, rd.PROJ_EPIPOLAR, "LineStrips2D:strips")
    for i, q in zip(np.flatnonzero(ok), chosen, strict=True):
        line = np.asarray(strips[i], float)
        a, b = line[:-1], line[1:]
        s = np.clip(np.einsum("ij,ij->i", q - a, b - a) / np.sum((b - a) ** 2, axis=1), 0, 1)
        d = np.min(np.linalg.norm(a + s[:, None] * (b - a) - q, axis=1))
        assert d < 2.0, (i, d)  # the true projector dot lies on the camera dot's epipolar line


def test_points_coloured_by_gap(scanned) -> None:
    *_, m, _, temporal, _, _ = scanned
    gap = np.asarray(_value(temporal, rd.POINTS, "gap_m"), float)
    np.testing.assert_allclose(gap, m.gap[m.matched])
    colors = np.asarray(_value(temporal, rd.POINTS, "Points3D:colors"), np.uint32)
    rgb = np.stack([(colors >> s) & 0xFF for s in (24, 16, 8)], axis=1)
    # Turbo: small gaps are blue-ish, gaps at and above the 95th percentile red-ish.
    lo, hi = gap < np.percentile(gap, 5), gap >= np.percentile(gap, 95)
    assert np.all(rgb[lo, 2] > rgb[lo, 0]) and np.all(rgb[hi, 0] > rgb[hi, 2])


def test_failures_warn_and_never_raise(scanned, tmp_path, caplog) -> None:
    rig, ar, shot, det, m, irregular, *_ = scanned
    with caplog.at_level(logging.WARNING, logger="frontends.rerun_sink"):
        done = rd.log_scan(tmp_path / "bad.rrd", shot.image, ar, det, m, irregular[:5])
    assert done is False
    assert any("rerun logging failed" in r.getMessage() for r in caplog.records)


def test_recorder_two_scans_and_inferred_irregular(scanned, tmp_path) -> None:
    rig, ar, shot, det, m, irregular, *_ = scanned
    path = tmp_path / "two.rrd"
    rec = rd.DotScanRecorder(path)
    assert rec.log(shot.image, ar, det, m, None, index=0)
    assert rec.log(shot.image, ar, det, m, irregular, index=1)
    rec.close()
    temporal, static = _load(path)
    c0 = _value(temporal, rd.CAM_DOTS, "Points2D:class_ids", 0)
    c1 = _value(temporal, rd.CAM_DOTS, "Points2D:class_ids", 1)
    np.testing.assert_array_equal(c0, c1)  # the mask inferred from the matches is the scan's
    assert len(static["/" + rd.PROJ_GRID]["Points2D:positions"]) == 1  # static logged once


def test_cli_scan_dots_rerun(scanned, tmp_path) -> None:
    rig, ar, shot, *_ = scanned
    cv2.imwrite(str(tmp_path / "plane.png"), shot.image)
    save_rig(tmp_path / "rig.yaml", ar)
    rrd = tmp_path / "sub" / "scan.rrd"
    args = ["dots", str(tmp_path / "plane.png"), "--rig", str(tmp_path / "rig.yaml")]
    r = CliRunner().invoke(scan_app, [*args, "--out", str(tmp_path / "out"), "--rerun", str(rrd)])
    assert r.exit_code == 0, r.output
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    temporal, _ = _load(rrd)
    assert len(_value(temporal, rd.POINTS, "Points3D:positions")) == report["matched"]
    cls = np.asarray(_value(temporal, rd.CAM_DOTS, "Points2D:class_ids"))
    assert len(cls) == report["dots_found"]
    assert int(np.sum(cls != 0)) == report["rejected"]
