"""Synthetic stereo endoscope: a procedural tissue scene, a raycast renderer and a recording writer.

The scene is a triangle mesh (a bent, bumpy, folded tube closed at both ends, or a flat plane) whose
albedo is a procedural texture looked up from per-vertex texture coordinates, so the colour is a
function of the surface point and every camera sees the same texture. Rendering casts one ray per
pixel with open3d's RaycastingScene through the true (distorted) camera model, shades with a point
light at the scope tip (Lambert with 1/r^2 fall-off + Blinn-Phong highlights), applies vignetting,
optical blur, sensor noise and gamma, and returns uint8 BGR images plus GT z-depth (metres).

Conventions: metres, OpenCV camera frame (x right, y down, z forward), poses T_world_cam (4x4).
The stereo rig maps left to right: x_right = R @ x_left + T.
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import time
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numba
import numpy as np
import numpy.typing as npt
import scipy.fft
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, Slerp

from engine.camera import pose_inverse
from engine.errors import FrameError, InputError, StreamError
from engine.geometry.rays import pixel_rays
from engine.io.trajectory import write_tum
from engine.types import F32, F64, U8, CameraModel, Frame, StereoRig
from frontends.calib_io import save_calibration
from frontends.sources.base import FrameSource

log = logging.getLogger(__name__)

SCENES = ("tube", "plane")
TUBE_RADIUS = 0.030  # nominal lumen radius (m)
ATLAS_WIDTH = 3072  # texels around the tube circumference (texel ~61 um; the atlas is periodic)
_MIP_LEVELS = 5
_ATLAS_EXTENT = 0.24  # metres of texture rows (the tube meridian, the plane's extent)
_EXPOSURE = 1.25  # linear gain at the reference light distance
_LIGHT_REF = 0.035  # distance (m) where the 1/r^2 fall-off equals 1
_AMBIENT = 0.03  # fraction of diffuse light that reaches every surface
SPECULAR = 3.0  # default Blinn-Phong highlight strength (white)
_SHININESS = 300.0


@dataclass(frozen=True)
class Scene:
    """A textured triangle mesh and the path a scope can follow through it.

    vertices: Vx3 float32 world points (m). triangles: Fx3 uint32. normals: Vx3 unit vertex normals.
    tex_a/tex_b: Vx2 float32 texture coordinates (row, column) in metres on the periodic atlas;
    tex_w: V blend weight of tex_b (planar coordinates used on the tube's end caps).
    atlas: mip levels of the linear BGR albedo (uint16, level 0 first). texel: level-0 size (m).
    path_s/path_p/path_R: arc length (m), points (Kx3) and frames (Kx3x3, columns = camera x, y, z)
    of the scope's reference path (the tube centreline, or a line in front of the plane).
    """

    kind: str
    seed: int
    vertices: F32
    triangles: npt.NDArray[np.uint32]
    normals: F32
    tex_a: F32
    tex_b: F32
    tex_w: F32
    atlas: tuple[npt.NDArray[np.uint16], ...]
    texel: float
    path_s: F64
    path_p: F64
    path_R: F64


# ----------------------------------------------------------------------------------------------
# Procedural texture
# ----------------------------------------------------------------------------------------------


def _band_noise(
    rng: np.random.Generator, shape: tuple[int, int], wavelength_px: float, bandwidth: float = 0.45
) -> F32:
    """Periodic band-limited noise (unit std) with its energy near one wavelength (texels)."""
    H, W = shape
    f = 1
    while 16 * f <= wavelength_px and H % (2 * f) == 0 and W % (2 * f) == 0:
        f *= 2
    h, w = H // f, W // f
    white = rng.standard_normal((h, w), dtype=np.float32)
    spec = scipy.fft.rfft2(white, workers=-1)
    fy = scipy.fft.fftfreq(h).astype(np.float32)[:, None]
    fx = scipy.fft.rfftfreq(w).astype(np.float32)[None, :]
    fr = np.sqrt(fy * fy + fx * fx) * np.float32(wavelength_px / f)
    fr[0, 0] = 1e-6
    band = np.exp(np.float32(-0.5 / bandwidth**2) * np.log(fr) ** 2)
    spec *= band
    n = scipy.fft.irfft2(spec, s=(h, w), workers=-1).astype(np.float32, copy=False)
    n *= np.float32(1.0 / (n.std() + 1e-12))
    if f > 1:
        # Periodic cubic upsampling: dst pixel x samples src (x + 0.5) / f - 0.5, wrapping.
        A = np.array([[1.0 / f, 0, 0.5 / f - 0.5], [0, 1.0 / f, 0.5 / f - 0.5]])
        flags = cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP
        n = cv2.warpAffine(n, A, (W, H), flags=flags, borderMode=cv2.BORDER_WRAP)
    return n


@numba.njit(parallel=True, cache=True, fastmath=True)
def _base_colour(mottle, fat, grain, out):  # pragma: no cover - compiled
    pale = (0.90, 0.50, 0.46)
    dark = (0.68, 0.21, 0.20)
    yellow = (0.90, 0.68, 0.48)
    H, W = mottle.shape
    for i in numba.prange(H):
        for j in range(W):
            t = 1.0 / (1.0 + np.exp(-1.6 * mottle[i, j]))
            f = 0.6 / (1.0 + np.exp(-3.0 * (fat[i, j] - 1.9)))
            g = np.exp(grain[i, j])
            for c in range(3):
                v = pale[c] * (1.0 - t) + dark[c] * t
                out[i, j, c] = (v * (1.0 - f) + yellow[c] * f) * g


@numba.njit(parallel=True, cache=True, fastmath=True)
def _add_vessels(rgb, n, gate, density, width, contrast, colour):  # pragma: no cover - compiled
    H, W = n.shape
    for i in numba.prange(H):
        for j in range(W):
            x = n[i, j] / width
            g = 1.0 / (1.0 + np.exp(-(4.0 * gate[i, j] + 1.0)))
            d = 1.0 / (1.0 + np.exp(-2.0 * density[i, j]))
            v = contrast * np.exp(-x * x) * g * (0.35 + 0.65 * d)
            for c in range(3):
                rgb[i, j, c] = rgb[i, j, c] * (1.0 - v) + colour[c] * v


def _tissue_albedo(rng: np.random.Generator, shape: tuple[int, int], texel: float) -> F32:
    """Linear RGB tissue albedo (HxWx3 float32): mottled pink mucosa with branching vessels."""
    mm = 1e-3 / texel  # texels per millimetre

    def band(lam_mm: float, bw: float = 0.45) -> F32:
        return _band_noise(rng, shape, lam_mm * mm, bw)

    # Colour mottling (pale/dark pink, a few yellowish fatty patches) times a fine grain at
    # several scales, so every patch has texture for matching and tracking.
    mottle = 0.8 * band(14.0, 0.6) + 0.5 * band(5.0) + 0.3 * band(2.0)
    fat = band(25.0, 0.6)
    grain = 0.10 * band(0.22, 0.6) + 0.09 * band(0.45) + 0.07 * band(0.9) + 0.05 * band(1.8)
    rgb = np.empty((*shape, 3), np.float32)
    _base_colour(mottle, fat, grain, rgb)
    del mottle, fat, grain
    # Vessels: thin bands around zero sets of band-limited noise, gated by a second field so the
    # curves end and branch; big dark trunks, medium branches, faint capillaries.
    density = band(20.0, 0.6)
    layers = [  # wavelength mm, half width mm, contrast, colour (RGB)
        (16.0, 0.35, 0.85, (0.36, 0.05, 0.08)),
        (7.0, 0.17, 0.75, (0.42, 0.07, 0.09)),
        (3.0, 0.08, 0.55, (0.55, 0.12, 0.13)),
        (1.3, 0.04, 0.35, (0.60, 0.18, 0.17)),
    ]
    for lam, half, contrast, colour in layers:
        width = half * 2.0 * np.pi / lam  # |n| grows ~ 2*pi/lam per unit length near a zero
        _add_vessels(rgb, band(lam, 0.35), band(lam * 1.5, 0.5), density, width, contrast, colour)
    return np.clip(rgb, 0.01, 1.0, out=rgb)


def _mip_pyramid(img: F32, levels: int) -> tuple[npt.NDArray[np.uint16], ...]:
    """Wrap-around Gaussian pyramid of a periodic image, quantised to uint16."""
    out = [np.round(img * 65535.0).astype(np.uint16)]
    cur = img
    for _ in range(levels - 1):
        p = 8
        padded = cv2.copyMakeBorder(cur, p, p, p, p, cv2.BORDER_WRAP)
        cur = np.ascontiguousarray(cv2.pyrDown(padded)[p // 2 : -p // 2, p // 2 : -p // 2])
        out.append(np.round(cur * 65535.0).astype(np.uint16))
    return tuple(out)


# ----------------------------------------------------------------------------------------------
# Geometry
# ----------------------------------------------------------------------------------------------


def _smoothstep(x: npt.ArrayLike) -> F64:
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _rotation(axis: F64, angle: F64) -> F64:
    """Rotation matrices (...x3x3) about a fixed unit axis by angles (...)."""
    return Rotation.from_rotvec(np.asarray(angle)[..., None] * axis).as_matrix()


def _centreline(rng: np.random.Generator, s: F64) -> tuple[F64, F64]:
    """Points (Kx3) and parallel-transported frames (Kx3x3, columns n1, n2, tangent) of the tube."""
    phi = rng.uniform(0, 2 * np.pi)
    bend_axis = np.array([np.cos(phi), np.sin(phi), 0.0])
    wiggle_axis = np.array([-np.sin(phi), np.cos(phi), 0.0])
    bend = np.deg2rad(rng.uniform(60, 75)) * _smoothstep((s - 0.03) / 0.05)
    wiggle = np.deg2rad(6.0) * np.sin(2 * np.pi * s / 0.09 + rng.uniform(0, 2 * np.pi))
    R_bend = _rotation(bend_axis, bend) @ _rotation(wiggle_axis, wiggle)
    tangent = R_bend[:, :, 2]
    ds = np.gradient(s)
    p = np.cumsum(tangent * ds[:, None], axis=0)
    p -= p[np.argmin(np.abs(s))]
    # Parallel transport keeps the frame from twisting along the curve.
    frames = np.empty((len(s), 3, 3))
    n1 = np.array([1.0, 0.0, 0.0])
    for k in range(len(s)):
        t = tangent[k] / np.linalg.norm(tangent[k])
        n1 = n1 - np.dot(n1, t) * t
        n1 /= np.linalg.norm(n1)
        frames[k] = np.stack([n1, np.cross(t, n1), t], axis=1)
    return p, frames


def _tube_scene(seed: int, atlas_width: int) -> Scene:
    """A bent tube (lumen radius ~30 mm) with bumps and partial ring folds, closed at both ends."""
    rng = np.random.default_rng([seed, 1])
    R0 = TUBE_RADIUS
    s0, s1, cap = -0.01, 0.115, 0.025
    path_s = np.arange(s0, s1 + 1e-9, 0.00025)
    path_p, path_R = _centreline(rng, path_s)
    # Rings along the meridian: start cap (pole -> equator), tube, end cap (equator -> pole).
    n_theta = 384
    psi_cap = np.linspace(1.5, 0.0, 40, endpoint=False)
    s_tube = np.arange(s0, s1 + 1e-9, 0.0005)
    centres, frames, rho = [], [], []
    for psi in psi_cap:
        centres.append(path_p[0] - path_R[0][:, 2] * cap * np.sin(psi))
        frames.append(path_R[0])
        rho.append(R0 * np.cos(psi))
    idx = np.searchsorted(path_s, s_tube - 1e-9).clip(0, len(path_s) - 1)
    for k in idx:
        centres.append(path_p[k])
        frames.append(path_R[k])
        rho.append(R0)
    for psi in psi_cap[::-1][1:].tolist() + [1.5]:
        centres.append(path_p[-1] + path_R[-1][:, 2] * cap * np.sin(psi))
        frames.append(path_R[-1])
        rho.append(R0 * np.cos(psi))
    centres, frames, rho = np.array(centres), np.array(frames), np.array(rho)
    K = len(rho)
    psi_all = np.concatenate([psi_cap, np.zeros(len(s_tube)), psi_cap[::-1][1:], [1.5]])
    cap_w = _smoothstep((psi_all - 0.5) / 0.6)
    # Texture row coordinate: centreline arc length along the tube, profile arc on the caps.
    prof = centres + frames[:, :, 0] * rho[:, None]
    step_prof = np.linalg.norm(np.diff(prof, axis=0), axis=1)
    step_centre = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    in_tube = (np.arange(1, K) > len(psi_cap)) & (np.arange(1, K) < len(psi_cap) + len(s_tube))
    m = np.concatenate([[0.0], np.cumsum(np.where(in_tube, step_centre, step_prof))])
    m += cap * 0.1
    theta = np.linspace(0.0, 2 * np.pi, n_theta + 1)
    M, TH = np.meshgrid(m, theta, indexing="ij")
    # Radius perturbation: non-circular cross-section, bumps, partial ring folds (relative).
    pert = np.zeros_like(M)
    for k in (2, 3, 4):
        pert += rng.uniform(0.015, 0.035) * np.cos(
            k * TH + rng.uniform(0, 2 * np.pi) + M * rng.uniform(-60, 60)
        )
    bumps = np.zeros_like(M)
    dth = 2 * np.pi / n_theta
    for big in [True] * 160 + [False] * 500:
        mc, tc = rng.uniform(0, m[-1]), rng.uniform(0, 2 * np.pi)
        sig = rng.uniform(0.0012, 0.006) if big else rng.uniform(0.0008, 0.0018)
        h = rng.uniform(0.015, 0.07) if big else rng.uniform(0.008, 0.02)
        h *= rng.choice([-1.0, 1.0], p=[0.25, 0.75])
        # Evaluate each Gaussian bump only in its +-4 sigma window (wrapping around theta).
        r0, r1 = np.searchsorted(m, [mc - 4 * sig, mc + 4 * sig])
        hw = min(int(np.ceil(4 * sig / R0 / dth)), (n_theta - 1) // 2)
        cols = (int(round(tc / dth)) + np.arange(-hw, hw + 1)) % n_theta
        dv = R0 * (np.mod(theta[cols] - tc + np.pi, 2 * np.pi) - np.pi)
        dm = m[r0:r1] - mc
        bumps[r0:r1, cols] += h * np.exp(-(dm[:, None] ** 2 + dv[None, :] ** 2) / (2 * sig**2))
    bumps[:, -1] = bumps[:, 0]
    pert += bumps
    m_cam = np.interp(0.0, s_tube, m[len(psi_cap) : len(psi_cap) + len(s_tube)])
    for mf in (m_cam - 0.025, m_cam + 0.05, m_cam + 0.072, m_cam + 0.095):
        tf = rng.uniform(0, 2 * np.pi)
        amp = rng.uniform(0.13, 0.2)
        wid = rng.uniform(0.0018, 0.003)
        ang = (0.5 + 0.5 * np.cos(TH - tf)) ** rng.uniform(0.8, 2.0)
        pert += amp * np.exp(-(((M - mf) / wid) ** 2)) * ang
    r = rho[:, None] * np.clip(1.0 - pert, 0.55, 1.2)
    ct, st = np.cos(TH), np.sin(TH)
    P = centres[:, None, :] + r[..., None] * (
        ct[..., None] * frames[:, None, :, 0] + st[..., None] * frames[:, None, :, 1]
    )
    # Vertex normals from grid derivatives (periodic around theta), oriented into the lumen.
    dPdm = np.gradient(P, axis=0)
    core = P[:, :-1]
    dPdt = np.roll(core, -1, axis=1) - np.roll(core, 1, axis=1)
    dPdt = np.concatenate([dPdt, dPdt[:, :1]], axis=1)
    N = np.cross(dPdm, dPdt)
    N /= np.linalg.norm(N, axis=2, keepdims=True) + 1e-18
    inward = np.sign(np.sum(N * (centres[:, None, :] - P), axis=2, keepdims=True))
    N *= np.where(inward == 0, 1.0, inward)
    # Texture coordinates: (meridian, arc) on the tube; planar disc coordinates on the caps.
    tex_a = np.stack([M, TH * R0], axis=-1)
    side = np.where(np.arange(K) < K // 2, 0.11, 0.05)[:, None]
    tex_b = np.stack([side + r * ct, 0.05 + r * st], axis=-1)
    tex_w = np.repeat(cap_w[:, None], n_theta + 1, axis=1)
    # Poles close both ends with a triangle fan.
    poles = np.array(
        [path_p[0] - path_R[0][:, 2] * cap, path_p[-1] + path_R[-1][:, 2] * cap], np.float64
    )
    pole_n = np.array([path_R[0][:, 2], -path_R[-1][:, 2]])
    J = n_theta + 1
    verts = np.concatenate([P.reshape(-1, 3), poles])
    norms = np.concatenate([N.reshape(-1, 3), pole_n])
    ta = np.concatenate([tex_a.reshape(-1, 2), [[0.0, 0.0], [m[-1], 0.0]]])
    tb = np.concatenate([tex_b.reshape(-1, 2), [[0.11, 0.05], [0.05, 0.05]]])
    tw = np.concatenate([tex_w.ravel(), [1.0, 1.0]])
    kk, jj = np.meshgrid(np.arange(K - 1), np.arange(J - 1), indexing="ij")
    a = (kk * J + jj).ravel()
    b, c, d = a + J, a + J + 1, a + 1
    tris = [np.stack([a, b, c], 1), np.stack([a, c, d], 1)]
    j = np.arange(J - 1)
    tris.append(np.stack([np.full_like(j, K * J), j + 1, j], 1))
    tris.append(np.stack([np.full_like(j, K * J + 1), (K - 1) * J + j, (K - 1) * J + j + 1], 1))
    triangles = np.concatenate(tris).astype(np.uint32)
    if m[-1] > _ATLAS_EXTENT:
        raise InputError(f"tube meridian {m[-1]:.3f} m exceeds the texture atlas")
    atlas, texel = _atlas(seed, _ATLAS_EXTENT, atlas_width)
    return Scene(
        kind="tube",
        seed=seed,
        vertices=verts.astype(np.float32),
        triangles=triangles,
        normals=norms.astype(np.float32),
        tex_a=ta.astype(np.float32),
        tex_b=tb.astype(np.float32),
        tex_w=tw.astype(np.float32),
        atlas=atlas,
        texel=texel,
        path_s=path_s,
        path_p=path_p,
        path_R=path_R,
    )


def _plane_scene(seed: int, atlas_width: int) -> Scene:
    """A flat textured square (0.3 m side) at z = 50 mm facing a scope that looks along +z."""
    half, z = 0.15, 0.05
    verts = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    tris = np.array([[0, 1, 2], [0, 2, 3]], np.uint32)
    tex = verts[:, [1, 0]] + 0.2  # (row, col) = (y, x) shifted into positive atlas coordinates
    path_s = np.arange(-0.05, 0.1 + 1e-9, 0.00025)
    path_p = np.stack([path_s, np.zeros_like(path_s), np.zeros_like(path_s)], axis=1)
    atlas, texel = _atlas(seed, _ATLAS_EXTENT, atlas_width)
    return Scene(
        kind="plane",
        seed=seed,
        vertices=verts.astype(np.float32),
        triangles=tris,
        normals=np.tile(np.array([[0.0, 0.0, -1.0]], np.float32), (4, 1)),
        tex_a=tex.astype(np.float32),
        tex_b=tex.astype(np.float32),
        tex_w=np.zeros(4, np.float32),
        atlas=atlas,
        texel=texel,
        path_s=path_s,
        path_p=path_p,
        path_R=np.tile(np.eye(3), (len(path_s), 1, 1)),
    )


@lru_cache(maxsize=3)
def _atlas_cached(seed: int, rows: int, width: int) -> tuple[npt.NDArray[np.uint16], ...]:
    texel = 2 * np.pi * TUBE_RADIUS / width
    rng = np.random.default_rng([seed, 2])
    rgb = _tissue_albedo(rng, (rows, width), texel)
    return _mip_pyramid(np.ascontiguousarray(rgb[..., ::-1]), _MIP_LEVELS)


def _atlas(
    seed: int, extent: float, width: int
) -> tuple[tuple[npt.NDArray[np.uint16], ...], float]:
    """The periodic albedo atlas (BGR mip levels) covering `extent` m of rows, and its texel."""
    if width % 256:
        raise InputError(f"atlas_width must be a multiple of 256, got {width}")
    texel = 2 * np.pi * TUBE_RADIUS / width
    rows = int(np.ceil(extent / texel / 256.0)) * 256
    return _atlas_cached(seed, rows, width), texel


@lru_cache(maxsize=4)
def make_scene(kind: str = "tube", seed: int = 0, atlas_width: int = ATLAS_WIDTH) -> Scene:
    """Build a procedural scene (cached per kind, seed and atlas size).

    Args:
        kind: "tube" (bent, folded tissue lumen closed at both ends) or "plane" (textured plane
            at z = 50 mm).
        seed: makes the geometry and texture deterministic.
        atlas_width: texels around the tube circumference (multiple of 256; smaller is faster
            to build and blurrier).

    Returns:
        The Scene.
    """
    if kind == "tube":
        return _tube_scene(seed, atlas_width)
    if kind == "plane":
        return _plane_scene(seed, atlas_width)
    raise InputError(f"unknown synthetic scene {kind!r}; expected one of {SCENES}")


# ----------------------------------------------------------------------------------------------
# Camera rig and trajectory
# ----------------------------------------------------------------------------------------------


def make_rig(width: int = 640, height: int = 480) -> StereoRig:
    """The synthetic stereo endoscope: fx ~ 520 px at 640x480 (HFOV ~63 deg), k1 ~ -0.05,
    5 mm baseline along x and a 0.3 deg rotation between the cameras.

    Args:
        width, height: image size; the intrinsics scale with the width.

    Returns:
        The StereoRig (T in metres, x_right = R @ x_left + T).
    """
    s = width / 640.0
    K1 = np.array([[520.0 * s, 0, 322.0 * s], [0, 521.0 * s, 238.0 * s], [0, 0, 1]])
    K2 = np.array([[522.0 * s, 0, 317.5 * s], [0, 522.6 * s, 241.5 * s], [0, 0, 1]])
    D1 = np.array([-0.050, 0.012, 0.0002, -0.0001, 0.0])
    D2 = np.array([-0.046, 0.010, -0.0001, 0.0002, 0.0])
    R = Rotation.from_rotvec(
        np.deg2rad(0.3) * np.array([0.3, 0.9, 0.3]) / np.sqrt(0.99)
    ).as_matrix()
    C_right = np.array([0.005, 0.00002, -0.00003])  # right centre in the left frame (m)
    T = -R @ C_right
    return StereoRig(
        left=CameraModel(K=K1, D=D1, width=width, height=height),
        right=CameraModel(K=K2, D=D2, width=width, height=height),
        R=R,
        T=T,
    )


def make_trajectory(
    scene: Scene,
    n_frames: int = 250,
    fps: float = 25.0,
    seed: int = 0,
    loop: bool = False,
    advance: float = 0.02,
    duration: float | None = None,
) -> F64:
    """A smooth scope trajectory through the scene: forward along the path with yaw/pitch/roll.

    Args:
        scene: the scene whose reference path (centreline) the scope follows.
        n_frames, fps: length and rate.
        seed: makes the motion deterministic.
        loop: out and back with periodic wobble so the last pose equals the first.
        advance: distance travelled along the path (m) (the maximum excursion for a loop).
        duration: seconds the forward motion spans (default max(10 s, sequence length)), so a
            shorter sequence is a prefix of the default one; a loop always spans the sequence.

    Returns:
        (N, 4, 4) float64 poses T_world_left.
    """
    rng = np.random.default_rng([seed, 3])
    t = np.arange(n_frames) / fps
    T_total = max((n_frames - 1) / fps, 1e-9)
    if not loop:
        T_total = duration if duration is not None else max(10.0, T_total)
    u = t / T_total

    def wobble(amp: float) -> F64:
        if loop:
            k = rng.integers(1, 4)
            return amp * np.sin(2 * np.pi * k * u + rng.uniform(0, 2 * np.pi))
        f = rng.uniform(0.5, 1.5)
        return amp * np.sin(2 * np.pi * f * u + rng.uniform(0, 2 * np.pi))

    # Progress along the path (ease in/out forward, or out and back for a loop).
    if loop:
        s = 0.015 + advance * 0.5 * (1.0 - np.cos(2 * np.pi * u))
    else:
        s = 0.015 + advance * _smoothstep(u) + wobble(0.001)
    yaw, pitch, roll = (np.deg2rad(wobble(a)) for a in (12.0, 10.0, 12.0))
    off = np.stack([wobble(0.002), wobble(0.002), wobble(0.006 if scene.kind == "plane" else 0)])
    # Reference frames along the path, interpolated smoothly.
    pos = CubicSpline(scene.path_s, scene.path_p)(s)
    frame = Slerp(scene.path_s, Rotation.from_matrix(scene.path_R))(s).as_matrix()
    R_osc = Rotation.from_euler("zyx", np.stack([roll, yaw, pitch], axis=1)).as_matrix()
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    poses[:, :3, :3] = frame @ R_osc
    poses[:, :3, 3] = pos + np.einsum("nij,jn->ni", frame, off)
    return poses


# ----------------------------------------------------------------------------------------------
# Renderer
# ----------------------------------------------------------------------------------------------


class StereoRenderer:
    """Raycasts a Scene through a StereoRig with a point light at the scope tip."""

    def __init__(
        self,
        scene: Scene,
        rig: StereoRig,
        noise_sigma: float = 1.2,
        seed: int = 0,
        specular: float = SPECULAR,
    ):
        """Args:
        scene: the scene to render. rig: the stereo rig (metres).
        noise_sigma: sensor noise std in grey levels (0 disables). seed: noise seed.
        specular: Blinn-Phong highlight strength (0 renders a purely diffuse surface).
        """
        import open3d as o3d

        self.scene, self.rig = scene, rig
        self.noise_sigma, self.seed, self.specular = noise_sigma, seed, specular
        self._rc = o3d.t.geometry.RaycastingScene()
        self._rc.add_triangles(o3d.core.Tensor(scene.vertices), o3d.core.Tensor(scene.triangles))
        self._o3d = o3d
        self._rays = [pixel_rays(cam).astype(np.float32) for cam in (rig.left, rig.right)]
        self.T_left_right = pose_inverse(rig.T_right_left)
        self.light_left = np.array([rig.baseline / 2, 0.0015, 0.0])  # scope tip light (left frame)
        self._vignette = []
        for cam in (rig.left, rig.right):
            u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
            rho2 = ((u - cam.cx) ** 2 + (v - cam.cy) ** 2) / (0.25 * (cam.width**2 + cam.height**2))
            self._vignette.append((1.0 - 0.45 * rho2).astype(np.float32)[..., None])

    def surface_distance(self, points: npt.ArrayLike) -> F32:
        """Distance (metres) of Nx3 world points to the scene's surface (for evaluation)."""
        P = self._o3d.core.Tensor(np.asarray(points, np.float32).reshape(-1, 3))
        return self._rc.compute_distance(P).numpy()

    def render(self, T_world_left: F64, index: int = 0, right: bool = True) -> tuple[U8, U8, F32]:
        """Render the stereo pair at one pose.

        Args:
            T_world_left: 4x4 pose of the left camera.
            index: frame index (seeds the sensor noise).
            right: also render the right image (else it is returned as None).

        Returns:
            (left BGR uint8, right BGR uint8 or None, left z-depth HxW float32 metres, NaN no hit).
        """
        light = T_world_left[:3, :3] @ self.light_left + T_world_left[:3, 3]
        left, depth = self._view(T_world_left, 0, light, index)
        rimg = None
        if right:
            rimg, _ = self._view(T_world_left @ self.T_left_right, 1, light, index)
        return left, rimg, depth

    def render_albedo(self, T_world_left: F64) -> tuple[F32, F32]:
        """The left camera's unlit view: the surface albedo at every pixel (no light, vignetting,
        blur, noise or gamma), e.g. the truth for texture benchmarks.

        Args:
            T_world_left: 4x4 pose of the left camera.

        Returns:
            (linear BGR albedo HxWx3 float32 in 0..1, zeros where no surface; z-depth HxW float32
            metres, NaN no hit).
        """
        light = T_world_left[:3, :3] @ self.light_left + T_world_left[:3, 3]
        albedo, _, _, t = self._surface(T_world_left, 0, light)
        H, W = self.rig.left.height, self.rig.left.width
        albedo[~np.isfinite(t).reshape(H, W)] = 0.0
        return albedo, np.where(np.isfinite(t), t, np.nan).astype(np.float32).reshape(H, W)

    def _surface(self, T_world_cam: F64, cam_i: int, light: F64) -> tuple[F32, F32, F32, F32]:
        """Raycast one camera: albedo (HxWx3), diffuse and specular factors (HxW), ray t (H*W)."""
        sc = self.scene
        cam = self.rig.left if cam_i == 0 else self.rig.right
        H, W = cam.height, cam.width
        # Cast one ray per pixel in the world frame (direction keeps z_cam = 1, so t = z-depth).
        R = T_world_cam[:3, :3].astype(np.float32)
        o = T_world_cam[:3, 3]
        d = self._rays[cam_i].reshape(-1, 3) @ R.T
        rays = np.concatenate([np.broadcast_to(o.astype(np.float32), d.shape), d], axis=1)
        ans = self._rc.cast_rays(self._o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        # Interpolate normals and texture coordinates at the hits; Lambert + Blinn-Phong factors.
        attrs = _shade_hits(
            t, ans["primitive_ids"].numpy(), ans["primitive_uvs"].numpy(), d,
            o.astype(np.float32), light.astype(np.float32), sc.triangles, sc.normals,
            sc.tex_a, sc.tex_b, sc.tex_w, np.float32(sc.texel * cam.fx), np.float32(self.specular),
        )  # fmt: skip
        ta_r, ta_c, tb_r, tb_c, tw, lod, diff, spec = (a.reshape(H, W) for a in attrs)
        # Albedo from the mip-mapped atlas (level by pixel footprint), planar blend on the caps.
        albedo = self._lookup(ta_r, ta_c, lod)
        if np.any(tw > 0):
            albedo += tw[..., None] * (self._lookup(tb_r, tb_c, lod) - albedo)
        return albedo, diff, spec, t

    def _view(self, T_world_cam: F64, cam_i: int, light: F64, index: int) -> tuple[U8, F32]:
        """Render one camera: raycast, interpolate attributes, shade, post-process."""
        cam = self.rig.left if cam_i == 0 else self.rig.right
        H, W = cam.height, cam.width
        albedo, diff, spec, t = self._surface(T_world_cam, cam_i, light)
        img = (albedo * diff[..., None] + spec[..., None]) * self._vignette[cam_i]
        # Optics blur, gamma, sensor noise, 8-bit quantisation.
        img = cv2.GaussianBlur(img, (0, 0), 0.6)
        img = 255.0 * np.clip(img, 0.0, 1.0) ** (1.0 / 2.2)
        if self.noise_sigma > 0:
            rng = np.random.default_rng([self.seed, index, cam_i])
            img += rng.normal(0.0, self.noise_sigma, img.shape).astype(np.float32)
        out = np.clip(np.round(img), 0, 255).astype(np.uint8)
        depth = np.where(np.isfinite(t), t, np.nan).astype(np.float32)
        return out, depth.reshape(H, W)

    def _lookup(self, rows: F32, cols: F32, lod: F32) -> F32:
        """Trilinear (mip-mapped) albedo lookup at texture coordinates (m), HxW -> HxWx3."""
        sc = self.scene
        lod = np.clip(lod, 0.0, len(sc.atlas) - 1.0)
        out = np.zeros((*rows.shape, 3), np.float32)
        for level, img in enumerate(sc.atlas):
            w = np.clip(1.0 - np.abs(lod - level), 0.0, 1.0)
            if not np.any(w > 0):
                continue
            scale = np.float32(1.0 / (sc.texel * 2.0**level))
            mx = np.mod(cols * scale, np.float32(img.shape[1]))
            my = np.mod(rows * scale, np.float32(img.shape[0]))
            s = cv2.remap(img, mx, my, cv2.INTER_LINEAR, None, cv2.BORDER_WRAP)
            out += (w * np.float32(1.0 / 65535.0))[..., None] * s
        return out


@numba.njit(parallel=True, cache=True, fastmath=True)
def _shade_hits(
    t, prim, buv, d, o, light, tris, normals, tex_a, tex_b, tex_w, texel_fx, specular
):  # pragma: no cover - compiled
    """Per ray: texture coordinates, mip level and the diffuse/specular shading factors."""
    n_rays = t.shape[0]
    out = np.zeros((8, n_rays), np.float32)
    for k in numba.prange(n_rays):
        tk = t[k]
        if not np.isfinite(tk):
            continue
        i0, i1, i2 = tris[prim[k], 0], tris[prim[k], 1], tris[prim[k], 2]
        b1, b2 = buv[k, 0], buv[k, 1]
        b0 = 1.0 - b1 - b2
        nx = b0 * normals[i0, 0] + b1 * normals[i1, 0] + b2 * normals[i2, 0]
        ny = b0 * normals[i0, 1] + b1 * normals[i1, 1] + b2 * normals[i2, 1]
        nz = b0 * normals[i0, 2] + b1 * normals[i1, 2] + b2 * normals[i2, 2]
        nn = np.sqrt(nx * nx + ny * ny + nz * nz) + 1e-12
        px, py, pz = o[0] + tk * d[k, 0], o[1] + tk * d[k, 1], o[2] + tk * d[k, 2]
        vx, vy, vz = o[0] - px, o[1] - py, o[2] - pz
        vn = np.sqrt(vx * vx + vy * vy + vz * vz)
        vx, vy, vz = vx / vn, vy / vn, vz / vn
        cos_v = (nx * vx + ny * vy + nz * vz) / nn
        sgn = 1.0 if cos_v >= 0 else -1.0
        nx, ny, nz = sgn * nx / nn, sgn * ny / nn, sgn * nz / nn
        cos_v = max(abs(cos_v), 0.05)
        lx, ly, lz = light[0] - px, light[1] - py, light[2] - pz
        r2 = lx * lx + ly * ly + lz * lz
        ln = np.sqrt(r2)
        lx, ly, lz = lx / ln, ly / ln, lz / ln
        cos_i = max(nx * lx + ny * ly + nz * lz, 0.0)
        hx, hy, hz = lx + vx, ly + vy, lz + vz
        hn = np.sqrt(hx * hx + hy * hy + hz * hz) + 1e-12
        cos_h = max((nx * hx + ny * hy + nz * hz) / hn, 0.0)
        fall = _EXPOSURE * _LIGHT_REF**2 / r2
        out[0, k] = b0 * tex_a[i0, 0] + b1 * tex_a[i1, 0] + b2 * tex_a[i2, 0]
        out[1, k] = b0 * tex_a[i0, 1] + b1 * tex_a[i1, 1] + b2 * tex_a[i2, 1]
        out[2, k] = b0 * tex_b[i0, 0] + b1 * tex_b[i1, 0] + b2 * tex_b[i2, 0]
        out[3, k] = b0 * tex_b[i0, 1] + b1 * tex_b[i1, 1] + b2 * tex_b[i2, 1]
        out[4, k] = b0 * tex_w[i0] + b1 * tex_w[i1] + b2 * tex_w[i2]
        out[5, k] = np.log2(tk / texel_fx / np.sqrt(cos_v))
        out[6, k] = fall * (_AMBIENT + cos_i)
        out[7, k] = fall * specular * cos_i * cos_h**_SHININESS
    return out


# ----------------------------------------------------------------------------------------------
# The FrameSource
# ----------------------------------------------------------------------------------------------


class SyntheticStereoSource:
    """A rendered stereo (or mono) endoscope sequence with exact ground truth.

    Implements the FrameSource protocol: `calibration`, `mode`, `dropped`, iteration yields
    Frame(index, timestamp, image=left BGR, right=right BGR or None), `ground_truth()` and
    `depth(i)` (GT z-depth of the left unrectified camera, metres, NaN where no surface).
    """

    def __init__(
        self,
        seed: int = 0,
        n_frames: int = 250,
        fps: float = 25.0,
        scene: str = "tube",
        width: int = 640,
        height: int = 480,
        loop: bool = False,
        poses: npt.ArrayLike | None = None,
        mono: bool = False,
        noise_sigma: float = 1.2,
        atlas_width: int = ATLAS_WIDTH,
        specular: float = SPECULAR,
    ):
        """Args:
        seed: scene, trajectory and noise seed. n_frames, fps: length and rate (ignored length
            when `poses` is given). scene: "tube" or "plane". width, height: image size.
        loop: trajectory returns to its start. poses: explicit (N,4,4) T_world_left instead.
        mono: yield only left images (mode "mono", calibration = the left CameraModel).
        noise_sigma: sensor noise std in grey levels. atlas_width: texture resolution (see
            make_scene). specular: highlight strength (0 = diffuse only).
        """
        self.seed, self.fps, self.scene_kind = seed, float(fps), scene
        self.scene = make_scene(scene, seed, atlas_width)
        self.rig = make_rig(width, height)
        if poses is None:
            self.poses = make_trajectory(self.scene, n_frames, fps, seed, loop)
        else:
            self.poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        self.timestamps = np.arange(len(self.poses)) / self.fps
        self.mono = mono
        self.mode = "mono" if mono else "stereo"
        self.calibration: StereoRig | CameraModel = self.rig.left if mono else self.rig
        self.dropped = 0
        self.renderer = StereoRenderer(self.scene, self.rig, noise_sigma, seed, specular)
        self._cache: OrderedDict[int, tuple[U8, U8 | None, F32]] = OrderedDict()

    def __len__(self) -> int:
        return len(self.poses)

    def render(self, i: int) -> tuple[U8, U8 | None, F32]:
        """Left image, right image (None in mono mode) and left GT depth of frame i (cached)."""
        if not 0 <= i < len(self):
            raise FrameError(f"frame index out of range 0..{len(self) - 1}", frame=i)
        if i not in self._cache:
            self._cache[i] = self.renderer.render(self.poses[i], i, right=not self.mono)
            while len(self._cache) > 3:
                self._cache.popitem(last=False)
        return self._cache[i]

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            left, right, _ = self.render(i)
            yield Frame(index=i, timestamp=float(self.timestamps[i]), image=left, right=right)

    def ground_truth(self) -> tuple[F64, F64]:
        """(timestamps (N,) s, poses (N,4,4) T_world_left in metres)."""
        return self.timestamps.copy(), self.poses.copy()

    def depth(self, i: int) -> F32:
        """GT z-depth (HxW float32 metres, NaN no hit) of frame i in the left unrectified camera."""
        return self.render(i)[2]


# ----------------------------------------------------------------------------------------------
# Recording writer
# ----------------------------------------------------------------------------------------------


def _ffmpeg_writer(path: Path, width: int, height: int, fps: float, crf: int) -> subprocess.Popen:
    cmd = [
        "ffmpeg", "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "bgr24",
        "-s", f"{width}x{height}", "-r", f"{fps:g}", "-i", "-", "-c:v", "libx264",
        "-preset", "slow", "-crf", str(crf), "-pix_fmt", "yuv420p", "-movflags", "+faststart",
        str(path),
    ]  # fmt: skip
    try:
        return subprocess.Popen(cmd, stdin=subprocess.PIPE)
    except FileNotFoundError as e:
        raise InputError("ffmpeg not found on PATH (install ffmpeg to write mp4)") from e


def write_recording(
    source: FrameSource,
    out_dir: str | Path,
    crf: int = 16,
    depth_every: int = 25,
    meta: dict | None = None,
    progress: bool = True,
) -> Path:
    """Write a stereo source as a recording folder (left/right.mp4, calib.yaml, timestamps.txt,
    groundtruth.tum, depth_gt.npz, meta.json); see recordings/README.md.

    Args:
        source: a stereo source with a StereoRig calibration; `ground_truth()` and `depth(i)` are
            used when present.
        out_dir: destination folder (created).
        crf: libx264 quality (lower is better and bigger).
        depth_every: keep GT depth of every n-th frame (0 disables).
        meta: extra fields for meta.json.
        progress: show a tqdm bar.

    Returns:
        The folder path.
    """
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rig = source.calibration
    if not isinstance(rig, StereoRig):
        raise InputError("write_recording needs a stereo source (calibration must be a StereoRig)")
    W, H = rig.left.width, rig.left.height
    fps = float(getattr(source, "fps", 25.0))
    writers = [_ffmpeg_writer(out / f"{n}.mp4", W, H, fps, crf) for n in ("left", "right")]
    stamps, depth_frames, depths = [], [], []
    has_depth = depth_every > 0 and hasattr(source, "depth")
    t0 = time.perf_counter()
    try:
        for fr in tqdm(source, total=len(source), disable=not progress, desc="render"):
            # Stream both images to the encoders and keep the GT depth of every n-th frame.
            writers[0].stdin.write(np.ascontiguousarray(fr.image).tobytes())
            writers[1].stdin.write(np.ascontiguousarray(fr.right).tobytes())
            stamps.append(fr.timestamp)
            if has_depth and fr.index % depth_every == 0:
                depth_frames.append(fr.index)
                depths.append(source.depth(fr.index))
    finally:
        for w in writers:
            w.stdin.close()
            w.wait()
    elapsed = time.perf_counter() - t0
    if any(w.returncode != 0 for w in writers):
        raise StreamError("ffmpeg failed while encoding", path=out)
    save_calibration(rig, out / "calib.yaml")  # T in mm
    (out / "timestamps.txt").write_text("".join(f"{t:.6f}\n" for t in stamps))
    gt = source.ground_truth() if hasattr(source, "ground_truth") else None
    if gt is not None:
        write_tum(out / "groundtruth.tum", *gt)
    if depths:
        np.savez_compressed(
            out / "depth_gt.npz",
            frames=np.asarray(depth_frames, np.int64),
            depth=np.stack(depths).astype(np.float32),
        )
    info = {
        "generator": "frontends.sources.sim.synthetic",
        "n_frames": len(stamps),
        "fps": fps,
        "units": {"calib.yaml": "mm", "groundtruth.tum": "m", "depth_gt.npz": "m"},
        "baseline_mm": rig.baseline * 1000.0,
    }
    info.update(meta or {})
    (out / "meta.json").write_text(json.dumps(info, indent=2) + "\n")
    log.info(
        "wrote %s: %d frames, %.1f ms per frame", out, len(stamps), 1000 * elapsed / len(stamps)
    )
    return out


def render_recording(
    out_dir: str | Path,
    seed: int = 0,
    n_frames: int = 250,
    fps: float = 25.0,
    depth_every: int = 25,
    crf: int = 16,
    scene: str = "tube",
) -> Path:
    """Render the synthetic stereo endoscope sequence and write it as a recording folder.

    Args:
        out_dir: destination folder. seed: scene/trajectory/noise seed.
        n_frames, fps: sequence length and rate. depth_every: GT depth every n-th frame.
        crf: libx264 quality. scene: "tube" or "plane".

    Returns:
        The folder path.
    """
    src = SyntheticStereoSource(seed=seed, n_frames=n_frames, fps=fps, scene=scene)
    meta = {
        "seed": seed,
        "scene": scene,
        "description": (
            "Synthetic stereo endoscope flying through a bent, folded tissue lumen (procedural "
            "vessel texture, tip light with specular highlights, k1~-0.05 distortion, 5 mm "
            "baseline). GT poses are world-from-left-camera; depth is left unrectified z-depth."
        ),
    }
    return write_recording(src, out_dir, crf=crf, depth_every=depth_every, meta=meta)


def main(argv: list[str] | None = None) -> None:
    """CLI: python -m frontends.sources.sim.synthetic --out recordings/default.

    The settings are the config's [synthetic] section (engine/config.py; `--config FILE.toml`),
    each option given here over it.
    """
    from engine.config import Config

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("recordings/default"))
    ap.add_argument("--config", type=Path, help="TOML config: its [synthetic] section")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--frames", type=int)
    ap.add_argument("--fps", type=float)
    ap.add_argument("--depth-every", type=int)
    ap.add_argument("--crf", type=int)
    ap.add_argument("--scene", choices=SCENES)
    a = vars(ap.parse_args(argv))
    out, config = a.pop("out"), a.pop("config")
    try:
        s = Config.load(config, overrides={"synthetic": a}).synthetic
    except InputError as e:
        ap.error(str(e))
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    t0 = time.perf_counter()
    out = render_recording(out, s.seed, s.frames, s.fps, s.depth_every, s.crf, s.scene)
    dt = time.perf_counter() - t0
    print(f"wrote {out} in {dt:.1f} s ({1000 * dt / s.frames:.0f} ms per stereo frame incl. setup)")


if __name__ == "__main__":
    main()


def out_and_back_source(seed: int, n_frames: int, advance: float, width: int = 320):
    """A mono out-and-back sequence in the tube (last pose = first pose), for loop closure."""
    poses = make_trajectory(make_scene("tube", seed, 1024), n_frames, 25.0, seed, True, advance)
    return SyntheticStereoSource(
        seed=seed, mono=True, width=width, height=width * 3 // 4, atlas_width=1024, poses=poses
    )
