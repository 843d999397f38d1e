"""Stereo/RGB-D loop closure: place recognition over keyframes, rigid verification, correction.

Each keyframe contributes ORB descriptors at its stereo landmarks' pixels (the rectified left grey
image) with their metric 3-D points in the keyframe's camera frame (from its own stereo match),
indexed by the bag of words of engine.slam.mono.place. A new keyframe queries the index (recent
keyframes excluded); each candidate is verified by descriptor matches, a RANSAC rigid SE(3)
between the two point sets scored by reprojection into both keyframes, a robust refit, a
projection-guided search for more matches and a refit on them. An accepted loop adds an SE(3)
edge to a global pose graph over every keyframe (engine.slam.pose_graph.optimise_pose_graph).
Stereo is metric: no scale is estimated (unlike the monocular Sim(3) loop).
"""

from __future__ import annotations

import logging
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from engine.config import LoopConfig
from engine.geometry.align import (
    project_points,
    ransac_alignment,
    refine_alignment,
    reprojection_errors,
)
from engine.geometry.matching import mutual_matches, ratio_matches
from engine.slam.mono.place import PlaceIndex, Vocabulary, orb_at
from engine.slam.pose_graph import optimise_pose_graph, relative_pose
from engine.types import F64

log = logging.getLogger(__name__)

U8 = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class Place:
    """One keyframe's place-recognition record."""

    uv: F64  # (N, 2) rectified pixels
    P: F64  # (N, 3) points in the keyframe's camera frame, metres
    desc: U8  # (N, 32) ORB descriptors
    ids: npt.NDArray[np.int64]  # (N,) landmark ids (shared ids: the keyframes are covisible)


def guided_matches(
    T_b_a: F64, a: Place, b: Place, K: F64, radius_px: float, max_dist: float = 50.0
) -> np.ndarray:
    """Matches found by projecting a's points into b and taking the closest descriptor among
    b's features within a radius (ratio-tested, one-to-one).

    Returns:
        Mx2 int (index in a, index in b).
    """
    q, front = project_points(T_b_a, a.P, K)
    if len(a.P) == 0 or len(b.P) < 2:
        return np.zeros((0, 2), int)
    near = np.linalg.norm(q[:, None, :] - b.uv[None, :, :], axis=2) < radius_px
    near &= front[:, None]
    # Hamming distances of the nearby pairs only (a few per point).
    pi, pj = np.nonzero(near)
    D = np.full(near.shape, np.inf)
    D[pi, pj] = np.unpackbits(a.desc[pi] ^ b.desc[pj], axis=1).sum(1)
    j = np.argmin(D, 1)
    part = np.partition(D, 1, axis=1)
    best, second = part[:, 0], part[:, 1]
    i = np.flatnonzero((best <= max_dist) & (best < 0.9 * second))
    # One point of a per feature of b: the closest descriptor wins.
    i = i[np.argsort(best[i])]
    _, first = np.unique(j[i], return_index=True)
    i = i[first]
    return np.stack([i, j[i]], axis=1)


class StereoLoopCloser:
    """Place recognition and loop verification over metric (stereo or RGB-D) keyframes.

    Args:
        cfg: the loop stage config. K: 3x3 intrinsics of the (rectified) keyframe images.
        threaded: train the vocabulary on a worker thread (False: at once).
        deterministic: a threaded training is joined cfg.train_join_keyframes keyframes after it
            started (waited for when late), not when it happens to be ready: the keyframe from
            which loops are searched does not depend on the machine's load.
    """

    def __init__(self, cfg: LoopConfig, K: F64, threaded: bool = True, deterministic: bool = True):
        self.cfg = cfg
        self.threaded = threaded
        self.deterministic = deterministic
        self.K = np.asarray(K, dtype=np.float64)
        self.orb = cv2.ORB_create(nfeatures=1)
        # The index exists once its vocabulary is trained (on a worker thread: ~1 s).
        self.index: PlaceIndex | None = None
        self._voc = Vocabulary(cfg.vocabulary_words)
        self._training: Future | None = None
        self._train_join = 0  # keyframes (len(places)) at which a deterministic run joins it
        self.places: dict[int, Place] = {}
        self.loops: list[dict] = []  # accepted loops: candidate, keyframe, T (T_cand_kf), ...
        self._last_loop = -(10**9)
        self.queries = 0  # index queries that found old enough candidates
        self.verifications = 0  # candidates geometrically verified (accepted or not)

    def add_keyframe(
        self,
        kf_id: int,
        grey: np.ndarray,
        uv: np.ndarray,
        P: np.ndarray,
        ids: np.ndarray,
        poses: dict[int, F64] | None = None,
    ) -> dict | None:
        """Describe and index a keyframe, then look for a loop with an older one.

        Args:
            kf_id: keyframe id (increasing). grey: its uint8 rectified left image.
            uv: Nx2 pixels of its landmarks. P: Nx3 their points in its camera frame (metres).
            ids: N landmark ids (keyframes sharing landmarks are covisible: no loop between).
            poses: keyframe id -> T_world_cam estimates; with them an accepted loop is also
                measured against the candidate's neighbours (more, independent loop edges).

        Returns:
            None, or the accepted loop {"candidate", "keyframe", "T" (4x4 T_cand_kf), "score",
            "matches", "ransac_inliers", "inliers", "extra": [(neighbour, T_neighbour_kf)]}
            (also appended to self.loops).
        """
        desc, got = orb_at(grey, np.asarray(uv, np.float32), self.orb)
        place = Place(
            np.asarray(uv, np.float64)[got],
            np.asarray(P, np.float64)[got],
            desc,
            np.asarray(ids, np.int64)[got],
        )
        self.places[kf_id] = place
        found = None
        if self.index is None:
            self._train_index()
        elif kf_id - self._last_loop >= self.cfg.cooldown_keyframes:
            found = self._detect(kf_id, place)
        if self.index is not None:
            self.index.add(kf_id, desc)
        if found is not None:
            found["extra"] = self._neighbour_edges(found, place, poses) if poses else []
            self.loops.append(found)
            self._last_loop = kf_id
            log.info(
                "loop closed: keyframe %d -> %d (score %.3f, %d matches, %d RANSAC, %d inliers, "
                "%d neighbour edges)", kf_id, found["candidate"], found["score"], found["matches"],
                found["ransac_inliers"], found["inliers"], len(found["extra"]),
            )  # fmt: skip
        return found

    def _train_index(self) -> None:
        """Train the vocabulary on the first keyframes, off the tracking thread when threaded
        (numpy releases the GIL); once it is ready (deterministic: at its join keyframe, waited
        for), index every keyframe but the newest (the caller adds it)."""
        if self._training is None:
            if len(self.places) < self.cfg.train_after_keyframes:
                return
            docs = [self.places[k].desc for k in sorted(self.places)]
            lag = self.cfg.train_join_keyframes if self.threaded else 0
            self._train_join = len(self.places) + lag
            args = (np.vstack(docs), [len(d) for d in docs])
            if self.threaded:
                pool = ThreadPoolExecutor(1, thread_name_prefix="endofuse-vocabulary")
                self._training = pool.submit(self._voc.train, *args)
                pool.shutdown(wait=False)
            else:
                self._training = Future()
                self._training.set_result(self._voc.train(*args))
        if self.deterministic:
            if len(self.places) < self._train_join:
                return
        elif not self._training.done():
            return
        self._training.result()  # waits when late; raises what the training raised
        self.index = PlaceIndex(self._voc)
        for k in sorted(self.places)[:-1]:
            self.index.add(k, self.places[k].desc)
        log.info("place vocabulary trained on %d keyframes", self.cfg.train_after_keyframes)

    def _detect(self, kf_id: int, place: Place) -> dict | None:
        cfg = self.cfg
        # 1. Bag-of-words candidates older than the minimum gap and not covisible (sharing
        # tracked landmarks with this keyframe: the scope never left that place).
        recent = {k for k in self.places if k > kf_id - cfg.min_gap_keyframes}
        share = cfg.covisible_share * len(place.ids)
        ranked = []
        found = self.index.query(place.desc, recent)
        self.queries += bool(found)
        for c, s in found:
            if s < cfg.min_score or len(ranked) == cfg.candidates:
                break
            if len(np.intersect1d(self.places[c].ids, place.ids, True)) <= share:
                ranked.append((c, s))
        # 2. Re-rank them by their ratio-tested descriptor matches (the words alone are coarse).
        counts = [(len(ratio_matches(place.desc, self.places[c].desc)), c, s) for c, s in ranked]
        counts = sorted((x for x in counts if x[0] >= cfg.min_matches), key=lambda x: -x[0])
        # 3. Geometric verification; the candidate with the most inliers wins.
        best = None
        for _, cand, score in counts[: cfg.verify_candidates]:
            self.verifications += 1
            found = self.verify(place, self.places[cand])
            if found is not None and (best is None or found["inliers"] > best["inliers"]):
                best = dict(found, candidate=cand, keyframe=kf_id, score=score)
        return best

    def verify(self, a: Place, b: Place, m: np.ndarray | None = None) -> dict | None:
        """Geometric verification of a loop between keyframe a (new) and b (old).

        1. Mutual ratio-tested descriptor matches; 2. RANSAC rigid T_b_a scored by reprojection
        in both keyframes, robust refit; 3. projection-guided search of a's points in b with the
        refit motion, refit on the guided matches, once more with half the radius; 4. accept with
        enough guided inliers that are a large enough share of the guided matches.

        Args:
            a, b: the two keyframes' places. m: their descriptor matches if already known.

        Returns:
            None, or {"T": 4x4 T_b_a, "matches", "ransac_inliers", "inliers"}.
        """
        cfg = self.cfg
        m = mutual_matches(a.desc, b.desc) if m is None else m
        if len(m) < cfg.min_matches:
            return None
        # RANSAC rigid T_b_a (no scale: stereo is metric), refit robustly on its inliers.
        T, inl = ransac_alignment(
            a.P[m[:, 0]], b.P[m[:, 1]], a.uv[m[:, 0]], b.uv[m[:, 1]], self.K,
            cfg.gate_px, cfg.ransac_iterations, with_scale=False, refine_nfev=30,
        )  # fmt: skip
        n_ransac = int(inl.sum())
        if T is None or n_ransac < cfg.min_ransac_inliers:
            return None
        guided = self.guided_refine(a, b, T)
        if guided is None:
            return None
        T, n_inl = guided
        return {"T": T, "matches": len(m), "ransac_inliers": n_ransac, "inliers": n_inl}

    def guided_refine(self, a: Place, b: Place, T: F64) -> tuple[F64, int] | None:
        """Projection-guided search of a's points in b from a motion guess T_b_a, robust refit,
        once more with half the radius.

        Returns:
            None when too few guided matches agree, else (refined T_b_a, inliers).
        """
        cfg = self.cfg
        good = np.zeros(0, bool)
        g = np.zeros((0, 2), int)
        for radius in (cfg.search_radius_px, 0.5 * cfg.search_radius_px):
            g = guided_matches(T, a, b, self.K, radius)
            if len(g) < cfg.min_inliers:
                return None
            args = (a.P[g[:, 0]], b.uv[g[:, 1]], b.P[g[:, 1]], a.uv[g[:, 0]], self.K)
            T = refine_alignment(T, *args, with_scale=False, huber_px=cfg.gate_px, max_nfev=30)
            eb, ea = reprojection_errors(T, *args)
            good = (eb < cfg.gate_px) & (ea < cfg.gate_px)
        n_inl = int(good.sum())
        if n_inl < cfg.min_inliers or n_inl < cfg.min_inlier_ratio * len(g):
            return None
        return T, n_inl

    def _neighbour_edges(
        self, loop: dict, place: Place, poses: dict[int, F64]
    ) -> list[tuple[int, F64]]:
        """The loop keyframe measured against the candidate's neighbours too (guided search from
        the loop motion and the neighbours' current relative poses): independent stereo points
        and detections, so the loop's noise averages down in the pose graph."""
        c, out = loop["candidate"], []
        for nb in range(c - self.cfg.loop_neighbours, c + self.cfg.loop_neighbours + 1):
            if nb == c or nb not in self.places or nb not in poses or c not in poses:
                continue
            T0 = relative_pose(poses[nb], poses[c]) @ loop["T"]
            refined = self.guided_refine(place, self.places[nb], T0)
            if refined is not None:
                out.append((nb, refined[0]))
        return out

    def correct(self, poses: dict[int, F64], scene_depth: float) -> dict[int, F64]:
        """Global SE(3) pose graph over every keyframe with all accepted loops.

        Args:
            poses: keyframe id -> T_world_cam current estimates. scene_depth: median feature
                depth (m), the scale of the odometry edges' translation std.

        Returns:
            keyframe id -> corrected T_world_cam (the oldest keyframe is held).
        """
        cfg = self.cfg
        ids = sorted(poses)
        # Odometry/covisibility edges: each keyframe to its next few (the sliding BA joined them).
        edges = [
            (a, b, relative_pose(poses[a], poses[b]))
            for i, a in enumerate(ids)
            for b in ids[i + 1 : i + 1 + cfg.edge_neighbours]
        ]
        loops = [(lo["candidate"], lo["keyframe"], lo["T"]) for lo in self.loops]
        loops += [(nb, lo["keyframe"], T) for lo in self.loops for nb, T in lo["extra"]]
        sig = (cfg.edge_rot_sigma, cfg.edge_trans_sigma_ratio * scene_depth)
        return optimise_pose_graph(
            poses,
            edges,
            loops,
            fixed=ids[0],
            sigmas=sig,
            loop_sigmas=(sig[0] * cfg.loop_sigma_factor, sig[1] * cfg.loop_sigma_factor),
            huber_k=cfg.huber_k,
        )
