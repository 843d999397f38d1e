"""Simulated multi-view fringe-projection microscope (issue 17): rigs, specimens, captures.

The rig follows the published system: one vertical telecentric projector and four telecentric
cameras tilted around it (25-40 deg from vertical), their sensors tilted by the Scheimpflug rule
so that each camera's plane of focus is horizontal (z = const) at that camera's own, staggered,
focus height. Every device is a near-telecentric lens: a pixel's ray leaves the object-side
transverse plane at the pixel's (distorted) position q, with a slope spread * q (the rays are
not quite parallel), and the distortion is radial + decentring on q (a few pixels at the
corners): neither a pinhole nor an affine model fits it exactly.

World frame (the capture contract): the calibration target's frame in pose0, metres; x along the
display's columns, y along its rows, z = x cross y; the cameras and the projector look along +z;
a specimen's surface lies near z = 0 and heights towards the rig are negative z. Each device has
a rotation `R` (world from device; device z = optical axis, device x = pixel u, device y =
pixel v) and a `centre` (the world point where its axis meets its transverse reference plane).

Rendering a camera image (2x2 supersampled): the pixel's true ray -> its first hit on the
specimen's height field (ray marching from the rig side + bisection, so a vertical wall hides
what lies behind it) -> the hit's projector pixel coordinates by inverting the projector model
(Newton on the distortion) -> the contract's pattern value (engine/active/fringe/capture.py) on
the projector's pixel grid, blurred by the projector's optics and sampled bilinearly ->
intensity = albedo (ambient + gain pattern) + a specular lobe (it saturates in some cameras);
wall faces (lit at grazing incidence by the vertical projector) get the ambient term only.
Then per-pixel defocus blur (Gaussian sigma in pixels = blur0 + blur_per_mm |z - focus z|, a
blend of a small stack of blurred images), Gaussian noise (grey levels at 8 bit), quantisation.
Calibration: the display (an emissive micro display, the target) shows its own sequence, and
the projector's sequence falls on the dark, matt display, in n poses.

Truth stays out of the contract folders: `calibration_poses` and `render_scan` return it from
Python; the command line writes `truth.json` beside the folders it writes.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from engine.active.fringe.capture import CaptureSpec, FrameSpec, pattern_values
from engine.errors import EndofuseError, InputError
from engine.io.atomic import write_text
from engine.types import F64

log = logging.getLogger(__name__)

MM = 1e-3
UM = 1e-6
VARIANTS = ("default", "wide", "steep", "fine")
KINDS = ("plane", "stage", "coin", "two_step", "ramp", "components")
SUPERSAMPLE = 2
# Defocus blur stack: sigmas (camera pixels) the per-pixel blur blends between.
BLUR_LEVELS = np.array([0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 13.0, 16.0])
BISECTIONS = 13
DISPLAY_BLUR = 0.5  # display pixels


def _rot(axis: str, deg: float) -> F64:
    """Rotation matrix about a coordinate axis by deg degrees."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# ----------------------------------------------------------------------------- optics


@dataclass(frozen=True)
class Telecentric:
    """One near-telecentric device (a camera or the projector), its true optics.

    Pixel (u, v) (integers at pixel centres) -> object-side transverse coordinates
    q = A (u - cx, v - cy) (metres; A 2x2: a Scheimpflug sensor's anamorphic scale) ->
    distorted q_d = D(q) (radial k1, k2 and decentring p1, p2 on q / radius) -> the ray, in
    the device frame, through (q_d, 0) with direction (spread q_d, 1); world = centre +
    R @ device. focus_z: world z of the horizontal plane of focus (Scheimpflug); blur sigma
    (pixels) = blur0 + blur_per_mm |z - focus_z| / mm.
    """

    width: int
    height: int
    R: F64
    centre: F64
    cx: float
    cy: float
    A: F64
    dist: tuple[float, float, float, float]
    radius: float
    spread: float
    focus_z: float
    blur0: float
    blur_per_mm: float

    def distort(self, q: F64) -> F64:
        """Distorted object-side coordinates of q (..., 2)."""
        k1, k2, p1, p2 = self.dist
        x, y = q[..., 0] / self.radius, q[..., 1] / self.radius
        r2 = x * x + y * y
        f = 1 + k1 * r2 + k2 * r2 * r2
        xd = x * f + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * f + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], -1) * self.radius

    def undistort(self, qd: F64, iterations: int = 3) -> F64:
        """Inverse of `distort` by Newton's method (analytic Jacobian)."""
        k1, k2, p1, p2 = self.dist
        xd, yd = qd[..., 0] / self.radius, qd[..., 1] / self.radius
        x, y = xd.copy(), yd.copy()
        for _ in range(iterations):
            r2 = x * x + y * y
            f = 1 + k1 * r2 + k2 * r2 * r2
            df = k1 + 2 * k2 * r2  # d f / d r2
            ex = x * f + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
            ey = y * f + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
            a = f + 2 * x * x * df + 2 * p1 * y + 6 * p2 * x  # d ex / dx
            b = 2 * x * y * df + 2 * p1 * x + 2 * p2 * y  # d ex / dy = d ey / dx
            c = f + 2 * y * y * df + 6 * p1 * y + 2 * p2 * x  # d ey / dy
            det = a * c - b * b
            x = x - (c * ex - b * ey) / det
            y = y - (a * ey - b * ex) / det
        return np.stack([x, y], -1) * self.radius

    def rays(self, u: npt.ArrayLike, v: npt.ArrayLike) -> tuple[F64, F64]:
        """World rays of pixels: origins on z = 0 (N, 3) and directions scaled to d_z = 1."""
        u, v = np.broadcast_arrays(np.asarray(u, float), np.asarray(v, float))
        du, dv = u.ravel() - self.cx, v.ravel() - self.cy
        (a, b), (c, e) = self.A
        qd = self.distort(np.stack([a * du + b * dv, c * du + e * dv], -1))
        x, y = qd[:, 0], qd[:, 1]
        o = np.empty((len(x), 3))
        d = np.empty((len(x), 3))
        for k in range(3):  # world = centre + R @ device, per coordinate (fast for large N)
            r0, r1, r2 = self.R[k]
            o[:, k] = self.centre[k] + r0 * x + r1 * y
            d[:, k] = self.spread * (r0 * x + r1 * y) + r2
        d /= d[:, 2:]
        o -= o[:, 2:] * d
        return o, d

    def pixels(self, X: F64) -> F64:
        """Pixel coordinates (N, 2) of world points X (N, 3): the inverse of `rays`."""
        X = np.asarray(X, float)
        x, y, z = (X[:, k] - self.centre[k] for k in range(3))
        R = self.R
        s = 1 + self.spread * (R[0, 2] * x + R[1, 2] * y + R[2, 2] * z)
        qd = np.stack([(R[0, 0] * x + R[1, 0] * y + R[2, 0] * z) / s,
                       (R[0, 1] * x + R[1, 1] * y + R[2, 1] * z) / s], -1)  # fmt: skip
        q = self.undistort(qd)
        (a, b), (c, e) = np.linalg.inv(self.A)
        return np.stack(
            [a * q[:, 0] + b * q[:, 1] + self.cx, c * q[:, 0] + e * q[:, 1] + self.cy], -1
        )

    @property
    def axis(self) -> F64:
        """The optical axis direction (world, unit), towards the object."""
        return self.R[:, 2].copy()

    def to_json(self) -> dict:
        d = asdict(self)
        d["R"], d["centre"], d["A"] = self.R.tolist(), self.centre.tolist(), self.A.tolist()
        return d


@dataclass(frozen=True)
class Display:
    """The calibration target: an emissive micro display, width x height pixels of `pitch` m."""

    width: int = 800
    height: int = 600
    pitch: float = 1.266e-05

    @property
    def centre(self) -> F64:
        """The display's centre in its own (target) frame."""
        return np.array([(self.width - 1) / 2 * self.pitch, (self.height - 1) / 2 * self.pitch, 0])

    def to_json(self) -> dict:
        return {"kind": "display", "width": self.width, "height": self.height, "pitch": self.pitch}


@dataclass(frozen=True)
class SimRig:
    """The simulated microscope's truth: projector + cameras, radiometry, noise, the target.

    ambient, gain: scan intensity = albedo (ambient + gain pattern), fractions of full scale.
    display_dark, display_gain: display emission = dark + gain pattern (times a smooth
    non-uniformity). noise: Gaussian sigma in grey levels at 8 bit (scaled by 257 at 16 bit).
    projector_blur: Gaussian sigma (projector pixels) of the projection optics.
    centre: world (x, y) of the middle of the views (the display's centre in pose0).
    """

    projector: Telecentric
    cameras: tuple[Telecentric, ...]
    display: Display
    ambient: float
    gain: float
    display_dark: float
    display_gain: float
    noise: float
    bit_depth: int
    projector_blur: float
    variant: str
    seed: int

    @property
    def centre(self) -> F64:
        return self.display.centre[:2].copy()

    def to_json(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if k not in ("projector", "cameras")}
        d["display"] = self.display.to_json()
        d["projector"] = self.projector.to_json()
        d["cameras"] = [c.to_json() for c in self.cameras]
        return d


# Per variant: projector (size, pitch um), cameras (size, pitch um), tilts (deg), azimuths
# (deg), focus heights (mm), distortion scale, blur per mm, noise, bit depth, display.
_VARIANTS: dict[str, dict] = {
    "default": dict(
        proj=((640, 400), 14.0),
        cam=((640, 480), 10.0),
        tilt=(30.0, 32.0, 34.0, 28.0),
        azimuth=(0.0, 90.0, 180.0, 270.0),
        focus=(0.0, -0.8, -1.6, -2.4),
        dist=1.0,
        blur=7.0,
        noise=2.0,
        bits=8,
        display=Display(800, 600, 1.266e-05),
    ),
    "wide": dict(
        proj=((800, 500), 17.0),
        cam=((800, 600), 12.5),
        tilt=(25.0, 27.0, 26.0, 28.0),
        azimuth=(10.0, 100.0, 190.0, 280.0),
        focus=(0.2, -0.6, -1.4, -2.2),
        dist=0.8,
        blur=5.5,
        noise=2.0,
        bits=8,
        display=Display(1024, 768, 1.5e-05),
    ),
    "steep": dict(
        proj=((640, 400), 13.0),
        cam=((512, 384), 12.0),
        tilt=(40.0, 38.0, 39.0, 37.0),
        azimuth=(45.0, 135.0, 225.0, 315.0),
        focus=(-0.2, -1.0, -1.8, -2.6),
        dist=1.6,
        blur=8.0,
        noise=3.0,
        bits=8,
        display=Display(900, 700, 1.3e-05),
    ),
    "fine": dict(
        proj=((768, 480), 11.0),
        cam=((720, 540), 9.0),
        tilt=(33.0, 31.0, 35.0, 33.0),
        azimuth=(0.0, 90.0, 180.0, 270.0),
        focus=(0.1, -0.7, -1.5, -2.3),
        dist=1.2,
        blur=8.0,
        noise=1.5,
        bits=16,
        display=Display(1000, 750, 1.05e-05),
    ),
}


def make_rig(seed: int = 0, variant: str = "default") -> SimRig:
    """A simulated rig with its true optics.

    Args:
        seed: jitters the angles, placements, distortion, ray spread and radiometry.
        variant: one of VARIANTS ("default" 640x480 cameras at ~30 deg; "wide" a ~10 mm view;
            "steep" 40 deg cameras at diagonal azimuths, strong distortion, more noise; "fine"
            9 um pixels, 16-bit images).

    Returns:
        The SimRig: the cameras' axes cross 1.2 mm above (towards the rig) the middle of the
        display in pose0, the middle of the depth range the staggered focus heights span.

    Raises:
        InputError: an unknown variant.
    """
    if variant not in _VARIANTS:
        raise InputError(f"unknown rig variant {variant!r}, expected one of {', '.join(VARIANTS)}")
    p = _VARIANTS[variant]
    rng = np.random.default_rng([seed, VARIANTS.index(variant)])
    disp: Display = p["display"]
    mid = np.array([*disp.centre[:2], -1.2 * MM])

    def device(size, pitch_um, R, tilt, az, focus_z, dist_scale, spread, blur, jitter):
        w, h = size
        # Scheimpflug: the sensor images the horizontal focus plane with square pixels of
        # pitch_um, so the transverse pitch shrinks by cos(tilt) along the tilt's direction,
        # device direction (cos az, sin az) for R = Rz(az) Ry(tilt) Rz(-az).
        t = np.array([np.cos(np.radians(az)), np.sin(np.radians(az))])
        A = pitch_um * UM * (np.eye(2) - (1 - np.cos(np.radians(tilt))) * np.outer(t, t))
        radius = 0.5 * float(np.linalg.norm(A @ [w, h]))
        # Radial k1 of 2-4 px at the corners, k2 and decentring of a fraction of a pixel.
        px = pitch_um * UM / radius
        k1 = dist_scale * rng.uniform(2.0, 4.0) * px * rng.choice([-1, 1])
        k2 = dist_scale * rng.uniform(-0.8, 0.8) * px
        p1, p2 = dist_scale * rng.uniform(-0.6, 0.6, 2) * px
        return Telecentric(
            width=w,
            height=h,
            R=R,
            centre=mid + np.r_[rng.uniform(-jitter, jitter, 2), 0.0],
            cx=(w - 1) / 2 + rng.uniform(-3, 3),
            cy=(h - 1) / 2 + rng.uniform(-3, 3),
            A=A,
            dist=(float(k1), float(k2), float(p1), float(p2)),
            radius=radius,
            spread=float(spread),
            focus_z=float(focus_z),
            blur0=float(rng.uniform(0.5, 0.7)),
            blur_per_mm=float(blur),
        )

    proj_R = _rot("z", rng.uniform(-1.5, 1.5)) @ _rot("x", rng.uniform(-0.4, 0.4))
    spread = rng.uniform(0.8, 1.6) * rng.choice([-1, 1])
    projector = device(
        *p["proj"], proj_R, 0.0, 0.0, -1.2 * MM, 0.6 * p["dist"], spread, 0.0, 0.05 * MM
    )
    projector = replace(projector, blur0=0.0)
    cameras = []
    for tilt, az, fz in zip(p["tilt"], p["azimuth"], p["focus"], strict=True):
        # Tilted towards the azimuth, the image kept upright (u along x, v along y, roughly).
        tilt, az = tilt + rng.uniform(-1.5, 1.5), az + rng.uniform(-3, 3)
        R = _rot("z", az) @ _rot("y", tilt) @ _rot("z", -az + rng.uniform(-2, 2))
        fz = fz * MM + rng.uniform(-0.05, 0.05) * MM
        spread = rng.uniform(1.0, 2.5) * rng.choice([-1, 1])
        blur = p["blur"] * rng.uniform(0.9, 1.1)
        cameras.append(device(*p["cam"], R, tilt, az, fz, p["dist"], spread, blur, 0.15 * MM))
    return SimRig(
        projector=projector,
        cameras=tuple(cameras),
        display=disp,
        ambient=float(rng.uniform(0.05, 0.09)),
        gain=float(rng.uniform(0.78, 0.88)),
        display_dark=float(rng.uniform(0.02, 0.04)),
        display_gain=float(rng.uniform(0.8, 0.9)),
        noise=float(p["noise"]),
        bit_depth=int(p["bits"]),
        projector_blur=float(rng.uniform(0.4, 0.7)),
        variant=variant,
        seed=int(seed),
    )


def true_camera_rays(rig: SimRig, i: int, u: npt.ArrayLike, v: npt.ArrayLike) -> tuple[F64, F64]:
    """Camera i's true rays of pixels (u, v) (truth, for tests only): origins on z = 0 (N, 3),
    unit directions (N, 3)."""
    o, d = rig.cameras[i].rays(u, v)
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def true_projector_rays(rig: SimRig, x: npt.ArrayLike, y: npt.ArrayLike) -> tuple[F64, F64]:
    """The projector's true rays of source pixels (x, y): origins on z = 0, unit directions."""
    o, d = rig.projector.rays(x, y)
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


# ----------------------------------------------------------------------------- specimens

Field2 = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Specular:
    """A shiny patch: a disc (centre (x, y), radius, metres) whose facets face `normal`; a
    camera sees strength * pattern * exp(-a^2 / 2 lobe^2), a the angle between the normal and
    the half vector of the projector and that camera."""

    centre: tuple[float, float]
    radius: float
    normal: tuple[float, float, float]
    strength: float = 1.6
    lobe_deg: float = 6.0


@dataclass(frozen=True)
class Specimen:
    """A specimen: height(x, y) -> world z (metres, NaN off the specimen), albedo(x, y) in
    [0, 1], an optional specular patch, the z range its surface spans and the ray-marching
    step (metres of z). Its truth is the height function."""

    name: str
    height: Field2
    albedo: Field2
    z_range: tuple[float, float]
    step: float
    specular: Specular | None = None
    truth: dict = field(default_factory=dict)

    def specular_mask(self, x: npt.ArrayLike, y: npt.ArrayLike) -> np.ndarray:
        """True on the specular patch."""
        x, y = np.asarray(x, float), np.asarray(y, float)
        s = self.specular
        if s is None:
            return np.zeros(np.broadcast(x, y).shape, bool)
        return np.hypot(x - s.centre[0], y - s.centre[1]) < s.radius


def _texture(seed: int, lo: float = 0.45, hi: float = 0.9, n: int = 12) -> Field2:
    """A smooth albedo texture in [lo, hi]: random sinusoids of 0.4-3 mm wavelength."""
    rng = np.random.default_rng(seed)
    k = 2 * np.pi / (rng.uniform(0.4, 3.0, n) * MM)
    ang = rng.uniform(0, np.pi, n)
    kx, ky, ph = k * np.cos(ang), k * np.sin(ang), rng.uniform(0, 2 * np.pi, n)
    amp = rng.uniform(0.5, 1.0, n)
    kx, ky, ph, amp = (a.astype(np.float32) for a in (kx, ky, ph, amp))

    def albedo(x, y):
        x, y = np.asarray(x, np.float32), np.asarray(y, np.float32)
        t = sum(
            a * np.sin(a1 * x + a2 * y + p) for a, a1, a2, p in zip(amp, kx, ky, ph, strict=True)
        )
        return lo + (hi - lo) * (0.5 + 0.5 * t / amp.sum() * 2.5).clip(0, 1)

    return albedo


def _smoothstep(t):
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def specimens(kind: str, centre: Sequence[float] | None = None, seed: int = 0, **kw):
    """A test specimen (or, for "stage", the list of its six positions).

    Args:
        kind: one of KINDS: "plane" (kw tilt_deg=0.8, z=0, specular=False); "stage" (the plane
            moved in 100 um steps towards the rig: six positions z = 0, -100, ... -500 um); "coin"
            (tens of um of smooth relief, a rim and embossed shapes, a specular patch); "two_step"
            (steps 0.68 mm and 2.57 mm above a base at z = +0.1 mm); "ramp" (about 3 mm of height
            across the view); "components" (boxes 0.3-1 mm tall with vertical walls on a board,
            a shiny pad).
        centre: world (x, y) the specimen is centred on, metres; `rig.centre` for a rig (None:
            the default rig's).
        seed: the albedo texture and the component layout.

    Returns:
        A Specimen, or a list of six for "stage".

    Raises:
        InputError: an unknown kind.
    """
    if kind not in KINDS:
        raise InputError(f"unknown specimen {kind!r}, expected one of {', '.join(KINDS)}")
    cx, cy = (_VARIANTS["default"]["display"].centre[:2] if centre is None else centre)[:2]
    cx, cy = float(cx), float(cy)
    tex = _texture(seed)
    if kind in ("plane", "stage"):
        tilt = np.radians(kw.get("tilt_deg", 0.8))
        gx, gy = np.tan(tilt) * np.cos(0.6), np.tan(tilt) * np.sin(0.6)
        zs = [i * -100 * UM for i in range(6)] if kind == "stage" else [kw.get("z", 0.0)]
        spec = (
            Specular((cx + 1.0 * MM, cy - 0.8 * MM), 0.4 * MM, _facet(15.0, 180.0))
            if kw.get("specular", False)
            else None
        )
        out = []
        for i, z0 in enumerate(zs):
            span = 6 * MM * np.tan(tilt)

            def height(x, y, z0=z0):
                return z0 + gx * (np.asarray(x) - cx) + gy * (np.asarray(y) - cy)

            name = f"stage_{i}" if kind == "stage" else "plane"
            out.append(
                Specimen(name, height, tex, (z0 - span, z0 + span), 20 * UM, spec, {"z0": z0})
            )
        return out if kind == "stage" else out[0]
    if kind == "coin":
        R = 3.2 * MM
        rng = np.random.default_rng(seed + 1)
        bumps = [(rng.uniform(-1.6, 1.6) * MM, rng.uniform(-1.6, 1.6) * MM) for _ in range(5)]

        def height(x, y):
            x, y = np.asarray(x, float) - cx, np.asarray(y, float) - cy
            r = np.hypot(x, y)
            z = -30 * UM * np.exp(-0.5 * ((r - 0.92 * R) / (0.05 * MM)) ** 2)  # the rim
            z = z - 15 * UM * (1 - (r / R) ** 2).clip(0, 1)  # a gentle dome
            for bx, by in bumps:  # embossed round shapes
                z = z - 25 * UM * _smoothstep((0.35 * MM - np.hypot(x - bx, y - by)) / (0.08 * MM))
            # an embossed bar (a letter-like stroke)
            bar = _smoothstep((0.12 * MM - np.abs(y + 0.4 * x)) / (0.05 * MM))
            z = z - 20 * UM * bar * (np.abs(x) < 1.8 * MM)
            return np.where(r < R, z, 0.0)

        spec = Specular((cx - 1.2 * MM, cy + 1.0 * MM), 0.45 * MM, _facet(15.0, 180.0))
        return Specimen(
            "coin", height, _texture(seed, 0.55, 0.85), (-80 * UM, 5 * UM), 8 * UM, spec
        )
    if kind == "two_step":
        base, s1, s2 = 0.1 * MM, 0.68 * MM, 2.57 * MM

        def height(x, y):
            x = np.asarray(x, float) - cx
            y = np.asarray(y, float)
            z = np.full(np.broadcast(x, y).shape, base)
            z = np.where((x > -1.0 * MM) & (x < 0.6 * MM), base - s1, z)
            return np.where(x >= 0.6 * MM, base - s2, z)

        truth = {"base": base, "steps": [s1, s2], "edges_x": [cx - 1.0 * MM, cx + 0.6 * MM]}
        return Specimen("two_step", height, tex, (base - s2, base), 40 * UM, None, truth)
    if kind == "ramp":
        top, bottom, span = -2.8 * MM, 0.3 * MM, 6.0 * MM

        def height(x, y):
            x = np.asarray(x, float) - cx
            t = np.clip((x + span / 2) / span, 0, 1)
            return bottom + (top - bottom) * t + 0 * np.asarray(y, float)

        truth = {"z_low_x": [bottom, cx - span / 2], "z_high_x": [top, cx + span / 2]}
        return Specimen("ramp", height, tex, (top, bottom), 40 * UM, None, truth)
    # components: boxes on a board
    rng = np.random.default_rng(seed + 2)
    board = 0.2 * MM
    boxes = []
    for bx, by in [(-1.9, -1.2), (0.0, -1.3), (1.9, -1.1), (-1.8, 1.1), (0.1, 1.2), (1.9, 1.2)]:
        w, h = rng.uniform(0.6, 1.2) * MM, rng.uniform(0.4, 0.9) * MM
        boxes.append(
            (
                cx + bx * MM,
                cy + by * MM,
                w / 2,
                h / 2,
                rng.uniform(0.3, 1.0) * MM,
                rng.uniform(0.2, 0.5),
            )
        )

    def height(x, y):
        x, y = np.asarray(x, float), np.asarray(y, float)
        z = np.full(np.broadcast(x, y).shape, board)
        for bx, by, hw, hh, tall, _ in boxes:
            inside = (np.abs(x - bx) < hw) & (np.abs(y - by) < hh)
            z = np.where(inside, np.minimum(z, board - tall), z)
        return z

    def albedo(x, y):
        x, y = np.asarray(x, float), np.asarray(y, float)
        a = _texture(seed, 0.5, 0.8)(x, y)
        for bx, by, hw, hh, _, alb in boxes:
            a = np.where((np.abs(x - bx) < hw) & (np.abs(y - by) < hh), alb, a)
        return a

    spec = Specular((cx - 0.9 * MM, cy), 0.3 * MM, _facet(15.0, 180.0))
    tallest = max(b[4] for b in boxes)
    truth = {"board": board, "boxes": [list(b[:5]) for b in boxes]}
    return Specimen("components", height, albedo, (board - tallest, board), 20 * UM, spec, truth)


def _facet(tilt_deg: float, towards_deg: float) -> tuple[float, float, float]:
    """A unit facet normal facing the rig (-z), tilted by tilt_deg towards the azimuth."""
    t, a = np.radians(tilt_deg), np.radians(towards_deg)
    return (float(np.sin(t) * np.cos(a)), float(np.sin(t) * np.sin(a)), float(-np.cos(t)))


# ----------------------------------------------------------------------------- sequences


def scan_sequence(
    width: int = 640,
    height: int = 400,
    period: float = 20,
    steps: int = 4,
    gray: bool = True,
    periods: Sequence[float] | None = None,
) -> CaptureSpec:
    """The scan's projector sequence.

    Args:
        width, height: the projector's size.
        period: the phase period (projector pixels) with Gray code.
        steps: phase steps per period.
        gray: white, black, Gray code x and y (each bit and its inverse; the finest stripe at
            most one period wide), then phase x and y at `period`. False: white, black and a
            multi-frequency phase set (temporal unwrapping) at `periods`.
        periods: the multi-frequency periods, finest first (default period, 8 period, 64
            period: the coarsest longer than the source).

    Returns:
        The CaptureSpec (source kind projector).
    """
    frames = [FrameSpec("white"), FrameSpec("black")]
    if gray:
        for axis, length in (("x", width), ("y", height)):
            bits = max(1, math.ceil(math.log2(length / period)))
            for b in range(bits):
                for inv in (False, True):
                    frames.append(FrameSpec("gray", axis, bit=b, bits=bits, inverse=inv))
        periods = [period]
    elif periods is None:
        periods = [period, 8 * period, 64 * period]
    for axis in ("x", "y"):
        for p in periods:
            for s in range(steps):
                frames.append(FrameSpec("phase", axis, period=float(p), step=s, steps=steps))
    return CaptureSpec("projector", width, height, tuple(frames))


def display_sequence(width: int, height: int, period: float = 24) -> CaptureSpec:
    """The display target's sequence: white, black, Gray code x and y with inverses and the
    complementary binary fringes x and y whose half period equals the finest Gray stripe.

    Per axis (length L) bits = floor(log2(2 L / period)) and the binary period is 2 L / 2^bits
    (at least `period`, not always an integer): the binary edges then fall exactly on the finest
    Gray code's stripe boundaries, between display pixels ceil(m P / 2) - 1 and ceil(m P / 2).
    """
    frames = [FrameSpec("white"), FrameSpec("black")]
    binary = []
    for axis, length in (("x", width), ("y", height)):
        bits = max(1, math.floor(math.log2(2 * length / period)))
        for b in range(bits):
            for inv in (False, True):
                frames.append(FrameSpec("gray", axis, bit=b, bits=bits, inverse=inv))
        p = 2 * length / 2**bits
        binary += [FrameSpec("binary", axis, period=p, inverse=inv) for inv in (False, True)]
    return CaptureSpec("display", width, height, tuple(frames + binary))


# ----------------------------------------------------------------------------- rendering


@dataclass(frozen=True)
class CameraTruth:
    """What camera i saw, per pixel (H, W): the mean world z of its hits (NaN where a
    supersample missed the specimen), the mean projector coordinates of the hits (H, W, 2), the
    pixels that saw a wall face, and the defocus blur sigma (pixels)."""

    z: F64
    proj_xy: F64
    wall: np.ndarray
    sigma: F64


@dataclass(frozen=True)
class SimScan:
    """A rendered capture: its spec, per camera the (F, H, W) integer images, and the truth."""

    spec: CaptureSpec
    images: list[np.ndarray]
    truth: list[CameraTruth]
    bit_depth: int


@dataclass(frozen=True)
class _View:
    """One camera's hit points, once per specimen or pose (supersampled grids (Hs, Ws))."""

    hit: np.ndarray
    X: F64
    wall: np.ndarray
    src: np.ndarray  # float32 (Hs, Ws, 2) source coordinates of the hits (-1e4 where none)
    plan: tuple  # defocus blend plan at 1x
    truth: CameraTruth


def _pixel_grid(dev: Telecentric, ss: int = SUPERSAMPLE) -> tuple[F64, F64]:
    """Supersample positions (Hs, Ws): ss x ss per pixel, pixel centres at integers."""
    off = (np.arange(ss) + 0.5) / ss - 0.5
    us = (np.arange(dev.width)[:, None] + off).ravel()
    vs = (np.arange(dev.height)[:, None] + off).ravel()
    return np.meshgrid(us, vs)


def _down(img: np.ndarray, ss: int = SUPERSAMPLE) -> np.ndarray:
    """Average ss x ss supersamples into pixels (a NaN spreads to its pixel)."""
    h, w = img.shape[0] // ss, img.shape[1] // ss
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def _below(specimen: Specimen, r: tuple, z: F64) -> np.ndarray:
    """Rays r = (ox, oy, dx, dy) at z have reached or passed the surface (never off it)."""
    with np.errstate(invalid="ignore"):
        return z >= specimen.height(r[0] + z * r[2], r[1] + z * r[3])


def _bisect(specimen: Specimen, o: F64, d: F64, lo: F64, hi: F64) -> tuple[F64, np.ndarray]:
    """Hits of rays o + z d inside brackets [lo, hi] of z (above the surface at lo, on or
    below it at hi) by bisection; the hits (N, 3) and the rays whose hit is on a wall face
    (the hit's z more than 1 um off the surface at its (x, y))."""
    r = (o[:, 0], o[:, 1], d[:, 0], d[:, 1])
    for _ in range(BISECTIONS):
        mid = 0.5 * (lo + hi)
        b = _below(specimen, r, mid)
        hi, lo = np.where(b, mid, hi), np.where(b, lo, mid)
    X = o + hi[:, None] * d
    with np.errstate(invalid="ignore"):
        wall = ~(np.abs(X[:, 2] - specimen.height(X[:, 0], X[:, 1])) < 1 * UM)
    return X, wall


def _march(specimen: Specimen, o: F64, d: F64) -> tuple[F64, np.ndarray]:
    """First hits of rays o + z d (d_z = 1) on the specimen's height field, marching from the
    rig side (z from the specimen's top downwards in steps of specimen.step) and bisecting the
    step where the ray first passes below the surface. Returns the hits (N, 3) (NaN where
    none) and the rays that hit a wall face."""
    z0, z1 = specimen.z_range[0] - 5 * UM, specimen.z_range[1] + 5 * UM
    n = max(1, math.ceil((z1 - z0) / specimen.step))
    step = (z1 - z0) / n
    hi = np.full(len(o), np.nan)
    start = _below(specimen, (o[:, 0], o[:, 1], d[:, 0], d[:, 1]), np.float64(z0))
    hi[start] = z0  # the surface above the march's start
    active = np.flatnonzero(~start)
    for k in range(1, n + 1):
        if not len(active):
            break
        z = z0 + k * step
        b = _below(specimen, (o[active, 0], o[active, 1], d[active, 0], d[active, 1]), z)
        hi[active[b]] = z
        active = active[~b]
    idx = np.flatnonzero(np.isfinite(hi))
    X = np.full((len(o), 3), np.nan)
    wall = np.zeros(len(o), bool)
    X[idx], wall[idx] = _bisect(specimen, o[idx], d[idx], np.maximum(hi[idx] - step, z0), hi[idx])
    return X, wall


def _plan(sigma: F64) -> tuple:
    """Where each pixel's blur falls in BLUR_LEVELS: (lower level index, weight, levels used)."""
    s = np.clip(sigma, 0, BLUR_LEVELS[-1])
    k = np.clip(np.searchsorted(BLUR_LEVELS, s, "right") - 1, 0, len(BLUR_LEVELS) - 2)
    w = ((s - BLUR_LEVELS[k]) / (BLUR_LEVELS[k + 1] - BLUR_LEVELS[k])).astype(np.float32)
    parts = [(int(j), np.flatnonzero(k.ravel() == j)) for j in np.unique(k)]
    parts = [(j, m, w.ravel()[m]) for j, m in parts]
    return parts, sorted({j for j, _, _ in parts} | {j + 1 for j, _, _ in parts})


def _defocus(img: np.ndarray, plan: tuple) -> np.ndarray:
    """Per-pixel Gaussian blur: a linear blend of the image blurred at the two stack levels
    around each pixel's sigma."""
    parts, used = plan
    img = img.astype(np.float32)
    stack = {
        j: (
            img if BLUR_LEVELS[j] == 0 else cv2.GaussianBlur(img, (0, 0), float(BLUR_LEVELS[j]))
        ).ravel()
        for j in used
    }
    out = np.empty(img.size, np.float32)
    for j, m, w in parts:
        a = stack[j][m]
        out[m] = a + w * (stack[j + 1][m] - a)
    return out.reshape(img.shape)


def _quantise(img: np.ndarray, rig: SimRig, rng: np.random.Generator) -> np.ndarray:
    """Gaussian noise (rig.noise grey levels at 8 bit) and rounding to the rig's bit depth."""
    top = 2**rig.bit_depth - 1
    noise = rng.standard_normal(img.shape, dtype=np.float32) * np.float32(rig.noise * top / 255)
    codes = np.rint(img * np.float32(top) + noise)
    return codes.clip(0, top).astype(np.uint8 if rig.bit_depth == 8 else np.uint16)


def _view(rig: SimRig, i: int, X: F64, wall: np.ndarray, source: Callable[[F64], F64]) -> _View:
    """A camera's view from its supersampled hits X: source coordinates, blur plan, truth."""
    cam = rig.cameras[i]
    shape = (cam.height * SUPERSAMPLE, cam.width * SUPERSAMPLE)
    hit = np.isfinite(X[:, 2])
    src = np.full((len(X), 2), np.nan)
    src[hit] = source(X[hit])
    z = _down(X[:, 2].reshape(shape))
    zfill = np.where(np.isfinite(z), z, cam.focus_z)
    sigma = cam.blur0 + cam.blur_per_mm * np.abs(zfill - cam.focus_z) / MM
    truth = CameraTruth(
        z=z,
        proj_xy=_down(src.reshape(*shape, 2)),
        wall=_down(wall.reshape(shape).astype(float)) > 0,
        sigma=sigma,
    )
    src32 = np.where(np.isfinite(src), src, -1e4).astype(np.float32).reshape(*shape, 2)
    return _View(hit.reshape(shape), X.reshape(*shape, 3), wall.reshape(shape), src32,
                 _plan(sigma), truth)  # fmt: skip


def _specimen_view(rig: SimRig, i: int, specimen: Specimen) -> _View:
    """Camera i's first hits on a specimen, with their projector coordinates."""
    o, d = rig.cameras[i].rays(*_pixel_grid(rig.cameras[i]))
    X, wall = _march(specimen, o, d)
    return _view(rig, i, X, wall, rig.projector.pixels)


def _plane_view(rig: SimRig, i: int, T_world_target: F64, source: str) -> _View:
    """Camera i's hits on the target plane in a pose; source coordinates on the display
    ("display") or in the projector ("projector")."""
    o, d = rig.cameras[i].rays(*_pixel_grid(rig.cameras[i]))
    R, t = T_world_target[:3, :3], T_world_target[:3, 3]
    n = R[:, 2]
    s = ((t - o) @ n) / (d @ n)
    X = o + s[:, None] * d
    if source == "display":
        pitch = rig.display.pitch

        def to_src(P):
            return ((P - t) @ R)[:, :2] / pitch

    else:
        to_src = rig.projector.pixels
    return _view(rig, i, X, np.zeros(len(X), bool), to_src)


def _specular_weight(rig: SimRig, i: int, specimen: Specimen, view: _View) -> np.ndarray:
    """The specular lobe's weight per supersample of camera i (0 off the patch)."""
    w = np.zeros(view.hit.shape, np.float32)
    s = specimen.specular
    if s is None:
        return w
    m = view.hit & ~view.wall & specimen.specular_mask(view.X[..., 0], view.X[..., 1])
    if not m.any():
        return w
    _, d = rig.cameras[i].rays(*[g[m] for g in _pixel_grid(rig.cameras[i])])
    h = -d / np.linalg.norm(d, axis=1, keepdims=True) - rig.projector.axis
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    a = np.arccos(np.clip(h @ np.asarray(s.normal), -1, 1))
    w[m] = s.strength * np.exp(-0.5 * (a / np.radians(s.lobe_deg)) ** 2)
    return w


def _source_images(spec: CaptureSpec, blur: float, pad: int = 6) -> list[np.ndarray]:
    """Every frame over the source's pixels (the contract's values), zero-padded by pad and
    blurred by the source's optics (float32). Sampled bilinearly at source coordinates, an edge
    between two source pixels stays exactly half-way between them."""
    ys, xs = np.mgrid[-pad : spec.height + pad, -pad : spec.width + pad].astype(np.float64)
    out = []
    for f in spec.frames:
        img = pattern_values(f, spec.width, spec.height, xs, ys).astype(np.float32)
        out.append(cv2.GaussianBlur(img, (0, 0), blur) if blur > 0 else img)
    return out


def _lit_frames(
    rig: SimRig, spec: CaptureSpec, views: list[_View], albedo: list, specw: list, seed: int
) -> list[np.ndarray]:
    """Per camera (F, H, W) codes of a projector-lit scene."""
    pad = 6
    pats = _source_images(spec, rig.projector_blur, pad)
    out = []
    for i, v in enumerate(views):
        rng = np.random.default_rng([seed, i, 1])
        lit = (v.hit & ~v.wall).astype(np.float32)
        mx, my = v.src[..., 0] + pad, v.src[..., 1] + pad
        # intensity = albedo (ambient + gain pattern) + specular pattern = a0 + a1 pattern
        a0 = albedo[i] * np.float32(rig.ambient)
        a1 = albedo[i] * np.float32(rig.gain) * lit + specw[i]
        frames = []
        for P in pats:
            p = cv2.remap(
                P, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
            )
            img = a0 + a1 * p
            frames.append(_quantise(_defocus(_down(img), v.plan), rig, rng))
        out.append(np.stack(frames))
    return out


def render_scan(
    rig: SimRig,
    specimen: Specimen,
    spec: CaptureSpec | None = None,
    seed: int = 0,
    cameras: Sequence[int] | None = None,
) -> SimScan:
    """Render a scan capture of a specimen with every camera.

    Args:
        rig: the simulated rig.
        specimen: what lies under it (e.g. `specimens("two_step", centre=rig.centre)`).
        spec: the projector sequence (default `scan_sequence` at the projector's size).
        seed: the noise.
        cameras: render only these cameras (default all), in this order.

    Returns:
        The SimScan (images and per-camera truth).
    """
    p = rig.projector
    spec = spec or scan_sequence(p.width, p.height)
    if spec.source_kind != "projector" or (spec.width, spec.height) != (p.width, p.height):
        raise InputError(
            f"scan sequence: expected source kind projector {p.width}x{p.height}, got "
            f"{spec.source_kind} {spec.width}x{spec.height}"
        )
    views, albedo, specw = [], [], []
    cams = range(len(rig.cameras)) if cameras is None else cameras
    for i in cams:
        v = _specimen_view(rig, i, specimen)
        views.append(v)
        with np.errstate(invalid="ignore"):
            a = specimen.albedo(v.X[..., 0], v.X[..., 1])
        albedo.append(np.where(v.hit, a, 0.0).astype(np.float32))
        specw.append(_specular_weight(rig, i, specimen, v))
    images = _lit_frames(rig, spec, views, albedo, specw, seed)
    return SimScan(spec, images, [v.truth for v in views], rig.bit_depth)


def calibration_poses(rig: SimRig, n_poses: int = 5, seed: int = 0) -> list[F64]:
    """The target's true poses T_world_target (4x4): pose0 = identity (the world); the others
    tilted by 6-14 deg about different axes through the display's centre and moved so that the
    centre lies 0.3-2.8 mm nearer the rig (z < 0), spanning the scan depth range."""
    if n_poses < 1:
        raise InputError(f"n_poses must be at least 1, got {n_poses}")
    rng = np.random.default_rng([seed, 7])
    c = rig.display.centre
    zs = np.linspace(-0.4, -2.7, max(n_poses - 1, 1)) * MM
    poses = [np.eye(4)]
    for k in range(1, n_poses):
        a = np.radians(k * 137.5 + rng.uniform(-20, 20))
        axis = np.array([np.cos(a), np.sin(a), 0.0])
        R = cv2.Rodrigues(axis * np.radians(rng.uniform(6, 14)))[0] @ _rot("z", rng.uniform(-4, 4))
        t = np.array([*rng.uniform(-0.3, 0.3, 2) * MM, zs[k - 1] + rng.uniform(-0.1, 0.1) * MM])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, c + t - R @ c
        poses.append(T)
    return poses


def render_calibration_pose(
    rig: SimRig, T_world_target: F64, seed: int = 0, display_spec: CaptureSpec | None = None,
    projector_spec: CaptureSpec | None = None,
) -> tuple[SimScan, SimScan]:  # fmt: skip
    """The two captures of one target pose: the display showing its own sequence, and the
    projector's sequence on the dark, matt display. Returns (display, projector) SimScans."""
    disp = rig.display
    dspec = display_spec or display_sequence(disp.width, disp.height)
    pspec = projector_spec or scan_sequence(rig.projector.width, rig.projector.height)
    nonuni = _texture(seed + 11, 0.93, 1.0, 4)
    matt = _texture(seed + 12, 0.55, 0.65, 6)
    # The display's pixels through the camera's in-focus optics and pixel area: a Gaussian of
    # DISPLAY_BLUR display pixels on the source grid, sampled bilinearly.
    pad = 6
    pats = _source_images(dspec, DISPLAY_BLUR, pad)
    dviews, images = [], []
    for i in range(len(rig.cameras)):
        v = _plane_view(rig, i, T_world_target, "display")
        dviews.append(v)
        rng = np.random.default_rng([seed, i, 2])
        xd, yd = v.src[..., 0], v.src[..., 1]
        on = (xd > -0.5) & (xd < disp.width - 0.5) & (yd > -0.5) & (yd < disp.height - 0.5)
        g = rig.display_gain * nonuni(xd * disp.pitch, yd * disp.pitch).astype(np.float32)
        a0 = (on * rig.display_dark).astype(np.float32)
        frames = []
        for P in pats:
            p = cv2.remap(P, xd + pad, yd + pad, cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)  # fmt: skip
            frames.append(_quantise(_defocus(_down(a0 + g * p), v.plan), rig, rng))
        images.append(np.stack(frames))
    display = SimScan(dspec, images, [v.truth for v in dviews], rig.bit_depth)
    pviews = [_plane_view(rig, i, T_world_target, "projector") for i in range(len(rig.cameras))]
    albedo = []
    for v in pviews:
        xt = (v.X - T_world_target[:3, 3]) @ T_world_target[:3, :3]
        albedo.append(matt(xt[..., 0], xt[..., 1]).astype(np.float32))
    specw = [np.zeros(v.hit.shape, np.float32) for v in pviews]
    pimages = _lit_frames(rig, pspec, pviews, albedo, specw, seed + 1)
    return display, SimScan(pspec, pimages, [v.truth for v in pviews], rig.bit_depth)


# ----------------------------------------------------------------------------- writing


def _write(path: Path, scan: SimScan) -> Path:
    """A contract capture folder (capture.json + camK/NNN.png), written atomically."""
    from frontends.fringe_io import write_capture

    return write_capture(path, scan.spec, scan.images, bit_depth=scan.bit_depth)


def write_scan(
    rig: SimRig, specimen: Specimen, out_dir: str | Path, spec: CaptureSpec | None = None,
    seed: int = 0,
) -> Path:  # fmt: skip
    """Render and write a scan capture folder (the contract: capture.json, camK/000.png ...).
    The truth is not written (see `render_scan`). Returns the folder."""
    return _write(Path(out_dir), render_scan(rig, specimen, spec, seed))


def write_calibration(rig: SimRig, out_dir: str | Path, n_poses: int = 5, seed: int = 0) -> Path:
    """Render and write a calibration folder: CALIB/target.json and CALIB/poseK/{display,
    projector}/ for the poses of `calibration_poses(rig, n_poses, seed)` (which stay unwritten).
    Returns the folder."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "target.json", json.dumps(rig.display.to_json()) + "\n")
    for k, T in enumerate(calibration_poses(rig, n_poses, seed)):
        display, projector = render_calibration_pose(rig, T, seed + 100 * k)
        _write(out / f"pose{k}" / "display", display)
        _write(out / f"pose{k}" / "projector", projector)
    return out


def main(argv: list[str] | None = None) -> None:
    """CLI: python -m frontends.sources.sim.fringe --out DIR [--rig-seed S] [--variant V]
    [--specimens two_step,ramp,...] [--poses N] [--no-calib]: DIR/calib (a calibration folder),
    DIR/<specimen> (scan capture folders; stage_0 .. stage_5 for "stage") and DIR/truth.json (the
    rig, the poses and the specimens' truth; outside the contract folders)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--rig-seed", type=int, default=0)
    ap.add_argument("--variant", default="default", choices=VARIANTS)
    ap.add_argument("--specimens", default="two_step", help=f"comma list of {', '.join(KINDS)}")
    ap.add_argument("--poses", type=int, default=5, help="calibration poses")
    ap.add_argument("--seed", type=int, default=0, help="noise and texture seed")
    ap.add_argument("--no-calib", action="store_true", help="write no calibration folder")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        rig = make_rig(a.rig_seed, a.variant)
        kinds = [k.strip() for k in a.specimens.split(",") if k.strip()]
        todo = []
        for kind in kinds:
            s = specimens(kind, centre=rig.centre, seed=a.seed)
            todo += s if isinstance(s, list) else [s]
        truth: dict = {"unit": "m", "rig": rig.to_json(), "specimens": {}}
        if not a.no_calib:
            t0 = time.perf_counter()
            write_calibration(rig, a.out / "calib", a.poses, a.seed)
            truth["poses"] = [T.tolist() for T in calibration_poses(rig, a.poses, a.seed)]
            log.info("calibration -> %s (%.1f s)", a.out / "calib", time.perf_counter() - t0)
        for s in todo:
            t0 = time.perf_counter()
            write_scan(rig, s, a.out / s.name, seed=a.seed)
            truth["specimens"][s.name] = s.truth
            log.info("scan %s -> %s (%.1f s)", s.name, a.out / s.name, time.perf_counter() - t0)
        write_text(a.out / "truth.json", json.dumps(truth, indent=1) + "\n")
    except EndofuseError as e:
        print(f"endofuse: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
