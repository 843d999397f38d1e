"""The crease-spot model and the plane refit that uses it (engine.active.creases)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from engine.active.creases import CreaseConfig, _sides, _SpotModel, refit_planes
from engine.active.dots import ExtractConfig, scan, spots
from engine.camera import project_distorted
from engine.geometry import fitting
from frontends.sources.sim import dots as ds

MM = 1e-3


@pytest.fixture(scope="module")
def rig():
    return ds.default_rig()


def _step_fits(rig, shot):
    _, m, _ = scan(shot.image, rig)
    ok = m.matched
    P = m.points[ok]
    fits = fitting.fit_planes(P, 3, 0.3 * MM, min_points=15, spots=spots(rig, m))
    assert len(fits) == 3
    return m, P, fits


def _riser_error(fits, P):
    """The riser's angle to the parallel faces' common normal, off 90 deg."""
    par = {(i, j): fitting.plane_tilt(fits[i], fits[j]) for i in range(3) for j in range(i + 1, 3)}
    i, j = min(par, key=par.get)
    An, _, _ = fitting.fit_parallel_planes(P[fits[i].inliers], P[fits[j].inliers])
    return abs(fitting.plane_tilt(fits[3 - i - j], An) - 90.0)


def test_the_crease_spot_model_predicts_the_centres_of_spots_cut_by_a_crease(rig):
    # Step 0 deg without noise: the dots the spot test leaves out have centres up to 2 px off
    # the image of their projector ray's hit (median 0.7 px). Cast onto the true faces, the
    # model puts them within a small fraction of that (median 0.09 px).
    target = ds.step_target(0.0)
    clean = replace(ds.DotNoise(), read_noise=0.0, shot=0.0, glints=0)
    shot = ds.render_dots(rig, target, clean, seed=0)
    m, P, fits = _step_fits(rig, shot)
    ok = m.matched
    pi, uv = m.proj_index[ok], m.cam_uv[ok]
    used = np.any([f.inliers for f in fits], axis=0)
    truth = []
    for f in fits:  # each fitted face's true plane
        k = min(range(3), key=lambda q: abs(abs(target.truth["planes"][q][1]) - f.d)
                + 1e3 * (1 - abs(target.truth["planes"][q][0] @ f.normal)))  # fmt: skip
        n, d = target.truth["planes"][k]
        s = np.sign(n @ f.normal)
        truth.append((n * s, d * s))
    sides = _sides(fits, P)
    cand = np.flatnonzero(~used)
    model = _SpotModel.cast(
        rig, pi[cand], m.spot_sigma_px, ExtractConfig().window_sigma, CreaseConfig()
    )
    c, touched, _ = model.centres([t[0] for t in truth], [t[1] for t in truth], sides)
    cr = np.isfinite(c[:, 0]) & (touched.sum(axis=1) >= 2)
    assert cr.sum() >= 20
    seen = uv[cand[cr]]
    ray = project_distorted(rig.camera, shot.dot_xyz[pi[cand[cr]]])
    bias = np.linalg.norm(seen - ray, axis=1)
    miss = np.linalg.norm(seen - c[cr], axis=1)
    assert np.median(bias) > 0.3 and bias.max() > 1.0
    assert np.median(miss) < 0.15 * np.median(bias) and np.median(miss) < 0.1


def test_refitting_with_crease_spots_holds_the_riser_seen_almost_edge_on(rig):
    # Step 0 deg, the riser 10 deg from edge-on: with only the dots clear of creases its angle
    # to the common normal of the parallel faces scatters by 0.4 deg; its crease dots, through
    # the model, bring it within 0.5 deg in every shot and halve the mean error.
    target = ds.step_target(0.0)
    before, after = [], []
    for seed in (250, 260, 230):
        shot = ds.render_dots(rig, target, seed=seed)
        m, P, fits = _step_fits(rig, shot)
        ok = m.matched
        r = refit_planes(
            rig, fits, P, m.proj_index[ok], m.cam_uv[ok], m.spot_sigma_px,
            ExtractConfig().window_sigma,
        )  # fmt: skip
        assert r.crease_dots.sum() >= 20 and max(r.per_plane) >= 20
        assert [
            np.array_equal(a.inliers, b.inliers) for a, b in zip(fits, r.planes, strict=True)
        ] == [True] * 3
        before.append(_riser_error(fits, P))
        after.append(_riser_error(r.planes, P))
    assert max(before) > 0.5
    assert max(after) < 0.5
    assert np.mean(after) < 0.5 * np.mean(before)


def test_refit_leaves_planes_without_creases_alone(rig):
    # One plane: no crease, nothing to refit.
    target = ds.plane_target(30 * MM)
    shot = ds.render_dots(rig, target, seed=3)
    _, m, _ = scan(shot.image, rig)
    ok = m.matched
    P = m.points[ok]
    fits = fitting.fit_planes(P, 1, 0.3 * MM, spots=spots(rig, m))
    r = refit_planes(rig, fits, P, m.proj_index[ok], m.cam_uv[ok], m.spot_sigma_px, 2.0)
    assert r.planes[0] is fits[0] and not r.crease_dots.any()


def test_fit_planes_cli_refits_with_crease_spots_from_a_scan(rig, tmp_path):
    # Through the CLI: `scan dots` records each point's dot and observed centre in its PLY, and
    # `fit planes --rig` refits with the crease dots. A shot whose riser the spot test alone
    # leaves 0.86 deg off comes within 0.3 deg of its true angle to the parallel faces.
    from typer.testing import CliRunner

    from engine.io.ply import write_ply
    from frontends.cli_scan import _read_points, fit_app
    from tests.conftest import scan_dots_cli

    shot = ds.render_dots(rig, ds.step_target(0.0), seed=260)
    rig_file, ply = scan_dots_cli(shot.image, rig, tmp_path)
    ply = str(ply)
    errs = {}
    for opt in ([], ["--rig", str(rig_file)]):
        r = CliRunner().invoke(fit_app, ["planes", ply, *opt])
        assert r.exit_code == 0, r.output
        assert ("crease spots: planes refitted with" in r.output) == bool(opt)
        line = next(s for s in r.output.splitlines() if "common normal" in s)
        ang = float(line.split("angle to plane ")[1].split(" ")[1])
        errs[bool(opt)] = abs(min(ang, 180 - ang) - 90)
    assert errs[False] > 0.5 and errs[True] < 0.3, errs
    # --corrected: the crease dots' points re-triangulated from their modelled bias lie nearer
    # the true faces (median 0.22 -> 0.06 mm on this shot).
    out = tmp_path / "corrected.ply"
    args = ["planes", ply, "--rig", str(rig_file), "--corrected", str(out)]
    r = CliRunner().invoke(fit_app, args)
    assert r.exit_code == 0 and str(out) in r.output, r.output

    Q, props, _ = _read_points(out)
    P, _, _ = _read_points(Path(ply))
    fixed = props["crease_corrected"] > 0
    assert len(Q) == len(P) and fixed.sum() >= 20
    np.testing.assert_array_equal(Q[~fixed], P[~fixed])
    target = ds.step_target(0.0)
    before = np.median(ds.surface_distance(target, P[fixed]))
    after = np.median(ds.surface_distance(target, Q[fixed]))
    assert after < 0.5 * before and after < 0.1 * MM, (before, after)
    r = CliRunner().invoke(fit_app, ["planes", ply, "--corrected", str(out)])
    assert r.exit_code == 2 and "needs --rig" in r.output, r.output
    # Bad input: no spot test, or a PLY without the scan's records.
    r = CliRunner().invoke(fit_app, ["planes", ply, "--no-spot-test", "--rig", str(rig_file)])
    assert r.exit_code == 2 and "needs it on" in r.output, r.output
    xy = np.random.default_rng(0).uniform(-0.01, 0.01, (400, 2))
    P = np.column_stack([xy, np.where(xy[:, 0] < 0, 0.04, 0.04 + xy[:, 0])])  # two faces
    write_ply(tmp_path / "plain.ply", P.astype(np.float32))
    r = CliRunner().invoke(fit_app, ["planes", str(tmp_path / "plain.ply"), "--rig", str(rig_file)])
    assert r.exit_code == 2 and "scan dots" in r.output, r.output
