"""Trajectory evaluation: association, Umeyama alignment, ATE, RPE, path length (pure numpy).

Conventions follow evo (https://github.com/MichaelGrupp/evo, v1.38) so figures can be compared:

* Poses are (N, 4, 4) float64 ``T_world_cam`` (world-from-camera), metres.
* ATE = evo ``APE`` with ``PoseRelation.translation_part``: the estimate is aligned onto the
  reference with Umeyama on positions (``evo_ape --align [--correct_scale]``:
  ``p' = s R p + t``, ``R' = R R_est``); the error of pose i is ``|p'_est,i - p_ref,i|``.
* RPE = evo ``RPE`` with ``PoseRelation.translation_part`` and ``rotation_angle_deg``: for an index
  pair (i, j), ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` (Q reference, P estimate, the TUM RGB-D
  benchmark definition); the translation error is ``|t(E)|`` (m), the rotation error is the angle
  of ``R(E)`` (deg). Pairs come from the estimate like evo's default ``pairs_from_reference=False``.
* Statistics as evo's ``get_all_statistics``: rmse, mean, median, std (population), min, max, sse.
"""

from __future__ import annotations

import logging
from typing import Literal

import numpy as np
import numpy.typing as npt

from engine.errors import InputError
from engine.geometry.align import umeyama
from engine.types import F64

logger = logging.getLogger(__name__)

Align = Literal["se3", "sim3", "none"]


def associate(
    t_est: npt.ArrayLike, t_ref: npt.ArrayLike, max_diff: float = 0.02, one_to_one: bool = True
) -> np.ndarray:
    """Match estimate and reference timestamps.

    ``one_to_one=True`` (TUM ``associate.py``): all (est, ref) pairs with
    ``|t_est - t_ref| <= max_diff`` are candidates, accepted in order of increasing time
    difference when neither stamp is used yet. ``one_to_one=False`` reproduces evo's
    ``associate_trajectories(ref, est)`` (nearest-time): every stamp of the shorter list takes
    its nearest stamp in the longer list within max_diff, so a stamp that a trajectory repeats
    is matched to the same partner twice.

    Args:
        t_est: (N,) estimate timestamps in seconds (any order).
        t_ref: (M,) reference timestamps in seconds (any order).
        max_diff: largest accepted time difference in seconds.
        one_to_one: greedy one-to-one matching, or evo's nearest-neighbour matching.

    Returns:
        (K, 2) int64 array of index pairs ``[i_est, i_ref]`` sorted by ``i_est``.
    """
    te = np.asarray(t_est, dtype=np.float64).reshape(-1)
    tr = np.asarray(t_ref, dtype=np.float64).reshape(-1)
    if not (np.all(np.isfinite(te)) and np.all(np.isfinite(tr))):
        raise ValueError("timestamps must be finite")
    if not one_to_one:
        return _associate_nearest(te, tr, max_diff)
    order = np.argsort(tr, kind="stable")
    tr_sorted = tr[order]
    # Candidate window of sorted reference stamps for every estimate stamp.
    lo = np.searchsorted(tr_sorted, te - max_diff, side="left")
    hi = np.searchsorted(tr_sorted, te + max_diff, side="right")
    counts = hi - lo
    i_est = np.repeat(np.arange(len(te)), counts)
    offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    j_sorted = np.repeat(lo, counts) + offsets
    dt = np.abs(te[i_est] - tr_sorted[j_sorted])
    keep = dt <= max_diff
    i_est, j_ref, dt = i_est[keep], order[j_sorted[keep]], dt[keep]
    # Greedy one-to-one acceptance, smallest time difference first (ties: lower indices first).
    used_est = np.zeros(len(te), dtype=bool)
    used_ref = np.zeros(len(tr), dtype=bool)
    pairs = []
    for k in np.lexsort((j_ref, i_est, dt)):
        a, b = i_est[k], j_ref[k]
        if not used_est[a] and not used_ref[b]:
            used_est[a] = used_ref[b] = True
            pairs.append((a, b))
    out = np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)
    logger.debug(
        "associated %d of %d/%d stamps (max_diff %g s)", len(out), len(te), len(tr), max_diff
    )
    return out


def _associate_nearest(te: F64, tr: F64, max_diff: float) -> np.ndarray:
    """evo's nearest-time association: each stamp of the shorter list to its nearest partner."""
    est_short = len(te) <= len(tr)
    short, long_ = (te, tr) if est_short else (tr, te)
    if len(short) == 0 or len(long_) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    order = np.argsort(long_, kind="stable")
    ls = long_[order]
    # Neighbours below and above each stamp; ties go to the lower one as in evo.
    hi = np.clip(np.searchsorted(ls, short, side="right"), 0, len(ls) - 1)
    lo = np.clip(hi - 1, 0, len(ls) - 1)
    d_lo, d_hi = np.abs(short - ls[lo]), np.abs(short - ls[hi])
    best = np.where(d_hi < d_lo, hi, lo)
    ok = np.minimum(d_lo, d_hi) <= max_diff
    i_short, i_long = np.flatnonzero(ok), order[best[ok]]
    pairs = np.stack([i_short, i_long] if est_short else [i_long, i_short], axis=1)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))].astype(np.int64)


def apply_similarity(poses: npt.ArrayLike, R: F64, t: F64, s: float = 1.0) -> F64:
    """Left-apply a similarity to poses: positions ``s R p + t``, rotations ``R R_i``.

    Args:
        poses: (N, 4, 4) poses.
        R: (3, 3) rotation.
        t: (3,) translation.
        s: scale.

    Returns:
        (N, 4, 4) transformed poses (rotations stay orthonormal).
    """
    P = np.array(poses, dtype=np.float64)
    P[:, :3, 3] = s * P[:, :3, 3] @ R.T + t
    P[:, :3, :3] = R @ P[:, :3, :3]
    return P


def align_trajectory(
    est_poses: npt.ArrayLike, ref_poses: npt.ArrayLike, align: Align = "se3"
) -> tuple[F64, F64, F64, float]:
    """Align an estimate onto a reference with Umeyama on positions.

    Args:
        est_poses: (N, 4, 4) estimate poses.
        ref_poses: (N, 4, 4) reference poses, associated one-to-one with the estimate.
        align: "se3" (rigid), "sim3" (rigid + scale) or "none".

    Returns:
        (aligned estimate (N, 4, 4), R, t, s).
    """
    est = np.asarray(est_poses, dtype=np.float64)
    ref = np.asarray(ref_poses, dtype=np.float64)
    if align == "none":
        return est.copy(), np.eye(3), np.zeros(3), 1.0
    if align not in ("se3", "sim3"):
        raise ValueError(f"align must be 'se3', 'sim3' or 'none', got {align!r}")
    R, t, s = umeyama(est[:, :3, 3], ref[:, :3, 3], with_scale=align == "sim3")
    return apply_similarity(est, R, t, s), R, t, s


def error_statistics(errors: npt.ArrayLike) -> dict[str, float]:
    """Summary statistics of per-pose errors, as evo reports them.

    Args:
        errors: (N,) non-negative errors.

    Returns:
        dict of rmse, mean, median, std (population), min, max, sse and n.
    """
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if e.size == 0:
        raise ValueError("no errors to summarise")
    return {
        "rmse": float(np.sqrt(np.mean(e**2))),
        "mean": float(np.mean(e)),
        "median": float(np.median(e)),
        "std": float(np.std(e)),
        "min": float(np.min(e)),
        "max": float(np.max(e)),
        "sse": float(np.sum(e**2)),
        "n": int(e.size),
    }


def ate(est_poses: npt.ArrayLike, ref_poses: npt.ArrayLike, align: Align = "se3") -> dict:
    """Absolute trajectory error of positions after alignment (evo APE, translation part).

    Args:
        est_poses: (N, 4, 4) estimate poses.
        ref_poses: (N, 4, 4) reference poses associated one-to-one.
        align: "se3", "sim3" or "none".

    Returns:
        dict: rmse, mean, median, std, min, max, sse (metres), n, scale, and the alignment
        ``R`` (3x3 list) and ``t`` (list); the estimate is mapped by ``s R p + t``.
    """
    est = np.asarray(est_poses, dtype=np.float64)
    ref = np.asarray(ref_poses, dtype=np.float64)
    if est.shape != ref.shape or est.ndim != 3 or est.shape[1:] != (4, 4):
        raise ValueError(f"expected two (N, 4, 4) arrays, got {est.shape} and {ref.shape}")
    aligned, R, t, s = align_trajectory(est, ref, align)
    errors = np.linalg.norm(aligned[:, :3, 3] - ref[:, :3, 3], axis=1)
    out = error_statistics(errors)
    out.update(scale=float(s), R=R.tolist(), t=t.tolist())
    return out


def _relative(Pa: F64, Pb: F64) -> F64:
    """Batched ``Pa^-1 Pb`` for rigid (N, 4, 4) poses."""
    Ra_T = np.swapaxes(Pa[:, :3, :3], 1, 2)
    out = np.tile(np.eye(4), (len(Pa), 1, 1))
    out[:, :3, :3] = Ra_T @ Pb[:, :3, :3]
    out[:, :3, 3] = np.einsum("nij,nj->ni", Ra_T, Pb[:, :3, 3] - Pa[:, :3, 3])
    return out


def rotation_angle(R: npt.ArrayLike) -> F64:
    """Rotation angle in radians of (N, 3, 3) rotations, accurate near 0 and pi.

    Args:
        R: (N, 3, 3) or (3, 3) rotation matrices.

    Returns:
        (N,) or scalar angles in [0, pi].
    """
    R = np.asarray(R, dtype=np.float64)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    axis = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )
    sin = np.linalg.norm(axis, axis=-1) / 2.0
    return np.arctan2(sin, cos)


def rpe_pairs(
    poses: npt.ArrayLike,
    delta: float = 1,
    unit: Literal["frames", "m"] = "frames",
    all_pairs: bool = False,
    rel_tol: float = 0.1,
) -> np.ndarray:
    """Index pairs for RPE, as evo's ``id_pairs_from_delta`` builds them.

    Args:
        poses: (N, 4, 4) poses the pairs are taken from.
        delta: step in frames, or travelled path in metres.
        unit: "frames" or "m".
        all_pairs: every start index (overlapping pairs) instead of consecutive pairs.
        rel_tol: for "m" with all_pairs, accept pairs whose path differs from delta by at most
            ``rel_tol * delta``.

    Returns:
        (K, 2) int64 index pairs (i, j), i < j.
    """
    P = np.asarray(poses, dtype=np.float64)
    n = len(P)
    if delta <= 0:
        raise ValueError("delta must be positive")
    if unit == "frames":
        if float(delta) != int(delta):
            raise ValueError("delta in frames must be an integer")
        d = int(delta)
        start = np.arange(n - d) if all_pairs else np.arange(0, n - d, d)
        return np.stack([start, start + d], axis=1).astype(np.int64).reshape(-1, 2)
    if unit != "m":
        raise ValueError(f"unit must be 'frames' or 'm', got {unit!r}")
    steps = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    pairs = []
    if all_pairs:
        # For each start, the later pose whose travelled path is closest to delta, within tol.
        dist = np.concatenate([[0.0], np.cumsum(steps)])
        for i in range(n - 1):
            rest = dist[i + 1 :] - dist[i]
            k = int(np.argmin(np.abs(rest - delta)))
            if abs(rest[k] - delta) <= rel_tol * delta:
                pairs.append((i, i + 1 + k))
    else:
        # Consecutive pairs: a new pair ends whenever the path since the last start reaches delta.
        start, travelled = 0, 0.0
        for i, step in enumerate(steps, start=1):
            travelled += float(step)
            if travelled >= delta:
                pairs.append((start, i))
                start, travelled = i, 0.0
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def rpe(
    est_poses: npt.ArrayLike,
    ref_poses: npt.ArrayLike,
    delta: float = 1,
    unit: Literal["frames", "m"] = "frames",
    all_pairs: bool = False,
) -> dict:
    """Relative pose error (evo RPE, translation_part and rotation_angle_deg).

    Args:
        est_poses: (N, 4, 4) estimate poses (already aligned/scaled if the caller wants that).
        ref_poses: (N, 4, 4) reference poses associated one-to-one.
        delta: pair step (frames or metres of estimate path).
        unit: "frames" or "m".
        all_pairs: use every start index instead of consecutive pairs.

    Returns:
        dict: ``trans`` (statistics in metres), ``rot_deg`` (statistics in degrees),
        ``trans_rmse``, ``rot_rmse_deg``, ``n_pairs``, ``delta``, ``unit``, ``all_pairs``.
    """
    est = np.asarray(est_poses, dtype=np.float64)
    ref = np.asarray(ref_poses, dtype=np.float64)
    if est.shape != ref.shape or est.ndim != 3 or est.shape[1:] != (4, 4):
        raise ValueError(f"expected two (N, 4, 4) arrays, got {est.shape} and {ref.shape}")
    pairs = rpe_pairs(est, delta, unit, all_pairs)
    if len(pairs) == 0:
        raise ValueError(f"delta = {delta} {unit} gives no pose pairs among {len(est)} poses")
    i, j = pairs[:, 0], pairs[:, 1]
    # E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j): the estimate's motion seen from the reference's motion.
    E = _relative(_relative(ref[i], ref[j]), _relative(est[i], est[j]))
    trans = error_statistics(np.linalg.norm(E[:, :3, 3], axis=1))
    rot = error_statistics(np.degrees(rotation_angle(E[:, :3, :3])))
    return {
        "trans": trans,
        "rot_deg": rot,
        "trans_rmse": trans["rmse"],
        "rot_rmse_deg": rot["rmse"],
        "n_pairs": int(len(pairs)),
        "delta": float(delta),
        "unit": unit,
        "all_pairs": bool(all_pairs),
    }


def path_length(poses: npt.ArrayLike) -> float:
    """Travelled path length: sum of distances between consecutive positions.

    Args:
        poses: (N, 4, 4) poses (or (N, 3) positions).

    Returns:
        Length in the poses' unit (metres).
    """
    P = np.asarray(poses, dtype=np.float64)
    xyz = P[:, :3, 3] if P.ndim == 3 else P
    return float(np.sum(np.linalg.norm(np.diff(xyz, axis=0), axis=1)))


def evaluate(
    t_est: npt.ArrayLike,
    P_est: npt.ArrayLike,
    t_ref: npt.ArrayLike,
    P_ref: npt.ArrayLike,
    align: Align = "se3",
    max_diff: float = 0.02,
    rpe_delta: float = 1,
    rpe_unit: Literal["frames", "m"] = "frames",
    one_to_one: bool = True,
) -> dict:
    """Associate, align, and compute ATE and RPE of an estimate against a reference.

    RPE is computed on the aligned estimate (so a Sim(3) scale correction applies to it, like
    ``evo_rpe --align --correct_scale``). ATE percent is ATE RMSE over the path length of the
    matched reference poses.

    Args:
        t_est: (N,) estimate timestamps, seconds.
        P_est: (N, 4, 4) estimate T_world_cam.
        t_ref: (M,) reference timestamps, seconds.
        P_ref: (M, 4, 4) reference T_world_cam.
        align: "se3", "sim3" or "none".
        max_diff: association tolerance in seconds.
        rpe_delta: RPE step.
        rpe_unit: "frames" or "m".
        one_to_one: association mode (see ``associate``); False reproduces evo's pairs.

    Returns:
        JSON-serialisable dict: counts, ``ate`` (statistics in m, scale, R, t), ``ate_percent``,
        ``path_length_ref_m``, ``path_length_est_m`` (aligned), ``rpe`` (see ``rpe``), settings.
    """
    P_est = np.asarray(P_est, dtype=np.float64)
    P_ref = np.asarray(P_ref, dtype=np.float64)
    pairs = associate(t_est, t_ref, max_diff, one_to_one)
    n_min = 1 if align == "none" else 3
    if len(pairs) < n_min:
        raise InputError(
            f"only {len(pairs)} estimate/reference timestamps match within {max_diff} s; "
            f"expected at least {n_min} (check the time base and units of both trajectories)"
        )
    est = P_est[pairs[:, 0]]
    ref = P_ref[pairs[:, 1]]
    # Keep the matched poses in time order for path length and RPE.
    order = np.argsort(np.asarray(t_ref, dtype=np.float64)[pairs[:, 1]], kind="stable")
    est, ref = est[order], ref[order]
    ate_stats = ate(est, ref, align)
    aligned = apply_similarity(
        est, np.array(ate_stats["R"]), np.array(ate_stats["t"]), ate_stats["scale"]
    )
    length_ref = path_length(ref)
    te = np.asarray(t_est, dtype=np.float64)[pairs[:, 0]]
    return {
        "n_est": int(len(P_est)),
        "n_ref": int(len(P_ref)),
        "n_matched": int(len(pairs)),
        "max_diff_s": float(max_diff),
        "align": align,
        "one_to_one": bool(one_to_one),
        "unit": "m",
        "ate": ate_stats,
        "ate_percent": float(100.0 * ate_stats["rmse"] / length_ref) if length_ref > 0 else None,
        "path_length_ref_m": length_ref,
        "path_length_est_m": path_length(aligned),
        "duration_s": float(te.max() - te.min()),
        "rpe": rpe(aligned, ref, rpe_delta, rpe_unit) if len(pairs) > rpe_delta else None,
    }


def start_return_gap(t_est, P_est, t_ref, P_ref) -> dict:
    """Drift between the first and the last estimated frame against ground truth.

    The error E = (G0^-1 Gn)^-1 (P0^-1 Pn) of the relative pose between the first and last
    frame (the estimate's translation scaled by the Sim(3) ATE scale); no other alignment.

    Returns:
        {"gap_percent_of_path", "gap_m", "gap_deg", "ate_percent_of_path", "path_length_m",
        "scale" (of the Sim(3) ATE fit, metres per map unit)}.
    """
    G = np.asarray(P_ref)[np.searchsorted(t_ref, t_est)]
    P = np.asarray(P_est)
    a = ate(P, G, align="sim3")
    Ep = np.linalg.inv(P[0]) @ P[-1]
    Ep[:3, 3] *= a["scale"]
    E = np.linalg.inv(np.linalg.inv(G[0]) @ G[-1]) @ Ep
    L = path_length(G)
    cos = np.clip((np.trace(E[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return {
        "gap_percent_of_path": 100.0 * float(np.linalg.norm(E[:3, 3])) / L,
        "gap_m": float(np.linalg.norm(E[:3, 3])),
        "gap_deg": float(np.degrees(np.arccos(cos))),
        "ate_percent_of_path": 100.0 * a["rmse"] / L,
        "path_length_m": L,
        "scale": float(a["scale"]),
    }


def loop_sim3_error(kf_times: dict, lp: dict, t_ref, P_ref, scale: float) -> dict:
    """Error of a loop's verified Sim(3) S_cand_kf against the ground-truth relative pose of the
    two keyframes (the Sim(3)'s translation in map units, times the ATE scale).

    Returns:
        {"rotation_deg", "translation_m", "direction_deg", "gt_distance_m"}.
    """
    Ga, Gb = (
        np.asarray(P_ref)[np.searchsorted(t_ref, kf_times[k])]
        for k in (lp["keyframe"], lp["candidate"])
    )
    T = np.linalg.inv(Gb) @ Ga
    S = lp["S"]
    R = S[:3, :3] / np.cbrt(np.linalg.det(S[:3, :3]))
    t = S[:3, 3] * scale
    cos = np.clip((np.trace(T[:3, :3].T @ R) - 1.0) / 2.0, -1.0, 1.0)
    d = np.clip(t @ T[:3, 3] / max(np.linalg.norm(t) * np.linalg.norm(T[:3, 3]), 1e-300), -1, 1)
    return {
        "rotation_deg": float(np.degrees(np.arccos(cos))),
        "translation_m": float(np.linalg.norm(t - T[:3, 3])),
        "direction_deg": float(np.degrees(np.arccos(d))),
        "gt_distance_m": float(np.linalg.norm(T[:3, 3])),
    }
