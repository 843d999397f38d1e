"""Rerun logging of a fringe scan: scan the stand-in rig's step specimen, log it, read the .rrd
back with the rerun SDK and compare what was stored with the scan."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from engine.active.fringe.reconstruct import reconstruct
from engine.config import FringeScanConfig
from frontends import rerun_fringe as rf
from tests.engine.fringe import test_reconstruct as tr
from tests.frontends.test_rerun_sink import _load


@dataclass
class Decoded:
    x: np.ndarray
    y: np.ndarray
    modulation: np.ndarray
    valid: np.ndarray
    wrapped: dict
    masks: dict


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    rig = tr.make_rig()
    base = tr.decode_truth(rig, tr.step_scene(), [0.2, 0.25, 0.3, 0.35], 0.01, seed=1)
    dec = [
        Decoded(
            d.x,
            d.y,
            d.modulation,
            d.valid,
            {"x:20": np.mod(np.nan_to_num(d.x) * 2 * np.pi / 20, 2 * np.pi)},
            {"unwrap": ~d.valid},
        )
        for d in base
    ]
    res = reconstruct(rig, dec, FringeScanConfig())
    path = tmp_path_factory.mktemp("rr") / "fringe.rrd"
    assert rf.log_scan(path, dec, rig, res, n_rays_shown=50)
    temporal, static = _load(path)
    return rig, dec, res, temporal, static


def _one(temporal, entity, component):
    (row,) = [r for r in temporal["/" + entity] if r.get(component) is not None]
    return row[component]


def _tensor(temporal, entity) -> np.ndarray:
    t = _one(temporal, entity, "Tensor:data")[0]
    shape = [d["size"] for d in t["shape"]] if isinstance(t["shape"][0], dict) else t["shape"]
    return np.asarray(t["buffer"], np.float32).reshape(shape)


def test_entity_tree(logged):
    *_, temporal, static = logged
    paths = {p.lstrip("/") for p in set(temporal) | set(static)}
    expected = {rf.ROOT, rf.RAYS_PROJECTOR, rf.RANGE_MERGED, rf.POINTS, rf.SUMMARY}
    for i in range(4):
        expected |= {f"{rf.cam(i)}/{k}" for k in ("x", "y", "modulation", "valid")}
        expected |= {rf.wrapped_entity(i, "x:20"), f"{rf.cam(i)}/masks/unwrap"}
        expected |= {rf.rays_cam(i), rf.range_cam(i)}
    assert expected <= paths, expected - paths


def test_points_and_range_images_read_back(logged):
    rig, dec, res, temporal, _ = logged
    P = np.asarray(_one(temporal, rf.POINTS, "Points3D:positions"))
    np.testing.assert_allclose(P, res.points, atol=1e-9)
    cls = np.asarray(_one(temporal, rf.POINTS, "Points3D:class_ids"))
    np.testing.assert_array_equal(cls, res.n_rays)
    # The merged range image as the scan made it: the step, its levels within 5 um.
    merged = _tensor(temporal, rf.RANGE_MERGED)
    np.testing.assert_array_equal(merged, res.range_image)
    ok = np.isfinite(merged)
    assert ok.mean() > 0.95
    assert np.abs(merged[ok] - tr.step_truth()[ok]).max() < 5e-6
    for i in range(4):
        b = _tensor(temporal, rf.range_cam(i))
        np.testing.assert_array_equal(np.isfinite(b), np.isfinite(res.branch_range[i]))
        assert np.isfinite(b).sum() < ok.sum()


def test_camera_maps_and_rays(logged):
    rig, dec, res, temporal, _ = logged
    for i in (0, 3):
        img = _one(temporal, f"{rf.cam(i)}/x", "Image:buffer")[0]
        x = np.frombuffer(np.asarray(img, np.uint8).tobytes(), np.float32).reshape(tr.CH, tr.CW)
        np.testing.assert_array_equal(np.isfinite(x), np.isfinite(dec[i].x))
        np.testing.assert_allclose(x[np.isfinite(x)], dec[i].x[np.isfinite(x)], rtol=1e-6)
    # Each drawn ray ends at its point and runs along the device's ray there.
    strips = np.asarray(_one(temporal, rf.RAYS_PROJECTOR, "LineStrips3D:strips"))
    assert len(strips) == 50
    ends = strips[:, 1]
    idx = [np.argmin(np.linalg.norm(res.points - e, axis=1)) for e in ends]
    np.testing.assert_allclose(ends, res.points[idx], atol=1e-8)
    d = strips[:, 1] - strips[:, 0]
    np.testing.assert_allclose(
        d / np.linalg.norm(d, axis=1, keepdims=True), [[0, 0, 1]] * 50, atol=1e-5
    )
    cam_strips = np.asarray(_one(temporal, rf.rays_cam(1), "LineStrips3D:strips"))
    d = cam_strips[:, 1] - cam_strips[:, 0]
    np.testing.assert_allclose(
        d / np.linalg.norm(d, axis=1, keepdims=True),
        np.broadcast_to(rig.cameras[1].dir, d.shape),
        atol=1e-5,
    )
