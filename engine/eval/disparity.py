"""Dense disparity error metrics against ground truth (Middlebury-style bad-N and EPE).

Holes (NaN, inf or <= 0 in the estimate where the ground truth is valid) always count as errors
for bad-N, so a sparse matcher cannot look good by leaving the hard pixels out.

EPE conventions (both are reported):
- ``epe``: mean absolute error over the pixels where both the estimate and the GT are valid.
- ``epe_dense``: mean absolute error over all GT-valid pixels, a hole counting as an error of
  ``|gt|`` (as if the estimate were 0 there).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


def disparity_metrics(
    est: npt.ArrayLike,
    gt: npt.ArrayLike,
    valid_mask: npt.ArrayLike | None = None,
    thresholds: tuple[float, ...] = (1, 2, 4),
) -> dict[str, float]:
    """Compare an estimated disparity map with ground truth.

    Args:
        est: HxW estimated disparity in pixels; NaN, inf or <= 0 mark holes.
        gt: HxW ground-truth disparity in pixels; NaN, inf or <= 0 mark unknown GT.
        valid_mask: optional HxW bool, pixels to evaluate (combined with the GT validity).
        thresholds: N values for bad-N (a pixel is bad when |est - gt| > N or est is a hole).

    Returns:
        dict with ``bad{N}`` (percent of GT-valid pixels, e.g. ``bad2.0``), ``epe`` (px, over pixels
        valid in both), ``epe_dense`` (px, holes count |gt|), ``density`` (percent of GT-valid
        pixels with a valid estimate) and ``n_valid`` (number of GT-valid pixels).
    """
    e = np.asarray(est, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    if e.shape != g.shape:
        raise ValueError(f"estimate shape {e.shape} differs from GT shape {g.shape}")
    with np.errstate(invalid="ignore"):
        gt_ok = np.isfinite(g) & (g > 0)
        est_ok = np.isfinite(e) & (e > 0)
    if valid_mask is not None:
        gt_ok &= np.asarray(valid_mask, dtype=bool)
    n = int(gt_ok.sum())
    out: dict[str, float] = {"n_valid": float(n)}
    if n == 0:
        for t in thresholds:
            out[f"bad{float(t)}"] = float("nan")
        out.update(epe=float("nan"), epe_dense=float("nan"), density=float("nan"))
        return out
    both = gt_ok & est_ok
    err = np.abs(np.where(both, e, 0.0) - g)
    err_gt = err[gt_ok]  # holes hold |gt| here
    holes = ~est_ok[gt_ok]
    for t in thresholds:
        out[f"bad{float(t)}"] = 100.0 * float(np.count_nonzero((err_gt > t) | holes)) / n
    out["epe"] = float(err[both].mean()) if both.any() else float("nan")
    out["epe_dense"] = float(err_gt.mean())
    out["density"] = 100.0 * float(both.sum()) / n
    return out
