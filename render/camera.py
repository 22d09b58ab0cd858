"""Cameras: orthographic and perspective look-at cameras, automatic framing, turntables.

Image conventions: an image is ``(H, W, C)``, row 0 at the top; pixel ``(row, col)``
has its centre at ``(col + 0.5, row + 0.5)`` in pixel units. Camera space has ``x``
to the right, ``y`` up and the camera looking along ``forward``; ``size`` arguments
are ``(width, height)`` as in ``vdb_render -res WxH``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from distmap.choices import coerce_choice
from distmap.errors import InvalidInputError

__all__ = ["Projection", "Camera", "frame_bbox", "turntable", "image_size"]


class Projection(StrEnum):
    """Camera projection."""

    PERSPECTIVE = "perspective"  #: pinhole camera, rays from the eye
    ORTHOGRAPHIC = "orthographic"  #: parallel rays along the view direction


def _vec3(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{name} must be 3 finite numbers, got {v!r}")
    return a


def _unit(v, name: str) -> np.ndarray:
    a = _vec3(v, name)
    n = np.linalg.norm(a)
    if not n > 0:
        raise InvalidInputError(f"{name} must be a non-zero vector, got {v!r}")
    return a / n


def image_size(size) -> tuple[int, int]:
    """``(width, height)`` from an int (square) or a pair; each in 1..16384."""
    if isinstance(size, (int, np.integer)):
        w = h = int(size)
    else:
        try:
            w, h = (int(s) for s in size)
        except (TypeError, ValueError):
            raise InvalidInputError(f"size must be an int or (width, height), got {size!r}") from None
    if not (1 <= w <= 16384 and 1 <= h <= 16384):
        raise InvalidInputError(f"size must be between 1 and 16384 pixels, got {(w, h)}")
    return w, h


@dataclass(frozen=True, eq=False)
class Camera:
    """A look-at camera.

    Parameters
    ----------
    eye : (3,) float
        World position of the eye (perspective) or of the image-plane centre
        (orthographic).
    forward, up : (3,) float
        Unit view direction and unit up vector, orthogonal (use :meth:`look_at`).
    projection : Projection or str
    fov_deg : float
        Vertical field of view in degrees (perspective).
    height : float
        World height of the view (orthographic).
    """

    eye: np.ndarray
    forward: np.ndarray
    up: np.ndarray
    projection: Projection = Projection.PERSPECTIVE
    fov_deg: float = 30.0
    height: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "projection", coerce_choice(Projection, self.projection, "projection"))
        f = _unit(self.forward, "forward")
        u = _vec3(self.up, "up")
        u = u - f * (u @ f)
        if not np.linalg.norm(u) > 1e-9:
            raise InvalidInputError("up must not be parallel to the view direction")
        u /= np.linalg.norm(u)
        object.__setattr__(self, "eye", _vec3(self.eye, "eye"))
        object.__setattr__(self, "forward", f)
        object.__setattr__(self, "up", u)
        fov = float(self.fov_deg)
        if not 0.0 < fov < 179.0:
            raise InvalidInputError(f"fov_deg must be in (0, 179), got {self.fov_deg!r}")
        object.__setattr__(self, "fov_deg", fov)
        hgt = float(self.height)
        if not (np.isfinite(hgt) and hgt > 0):
            raise InvalidInputError(f"height must be a positive number, got {self.height!r}")
        object.__setattr__(self, "height", hgt)
        for a in ("eye", "forward", "up"):
            getattr(self, a).setflags(write=False)

    @property
    def right(self) -> np.ndarray:
        """(3,) unit vector to the right of the image."""
        return np.cross(self.forward, self.up)

    @classmethod
    def look_at(cls, eye, target, *, up=(0.0, 1.0, 0.0), projection: Projection | str = Projection.PERSPECTIVE,
                fov_deg: float = 30.0, height: float | None = None) -> Camera:
        """A camera at ``eye`` looking at ``target``.

        For an orthographic camera ``height`` (world units) defaults to what the
        perspective ``fov_deg`` would show at the target's distance.
        """
        eye = _vec3(eye, "eye")
        target = _vec3(target, "target")
        f = target - eye
        dist = float(np.linalg.norm(f))
        if not dist > 0:
            raise InvalidInputError("eye and target must differ")
        if height is None:
            height = 2.0 * dist * np.tan(np.radians(fov_deg) / 2.0)
        return cls(eye, f / dist, _vec3(up, "up"), projection, fov_deg, height)

    def rays(self, size) -> tuple[np.ndarray, np.ndarray]:
        """Ray origins and unit directions for every pixel.

        Parameters
        ----------
        size : int or (width, height)

        Returns
        -------
        origins, directions : (H * W, 3) float64
            Row-major over ``(row, col)``; world units.
        """
        w, h = image_size(size)
        aspect = w / h
        x = (2.0 * (np.arange(w) + 0.5) / w - 1.0) * aspect
        y = 1.0 - 2.0 * (np.arange(h) + 0.5) / h
        xx, yy = np.meshgrid(x, y)  # (H, W)
        xx = xx.reshape(-1, 1)
        yy = yy.reshape(-1, 1)
        r = self.right
        if self.projection is Projection.PERSPECTIVE:
            s = np.tan(np.radians(self.fov_deg) / 2.0)
            d = self.forward + s * (xx * r + yy * self.up)
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            o = np.broadcast_to(self.eye, d.shape).copy()
        else:
            half = self.height / 2.0
            o = self.eye + half * (xx * r + yy * self.up)
            d = np.broadcast_to(self.forward, o.shape).copy()
        return np.ascontiguousarray(o), np.ascontiguousarray(d)

    def project(self, xyz, size) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates ``(col, row)`` (continuous, centre of pixel 0 at 0.5) and the
        depth along ``forward`` of (M, 3) world points."""
        p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3) - self.eye
        w, h = image_size(size)
        aspect = w / h
        xc = p @ self.right
        yc = p @ self.up
        zc = p @ self.forward
        if self.projection is Projection.PERSPECTIVE:
            s = np.tan(np.radians(self.fov_deg) / 2.0)
            with np.errstate(divide="ignore", invalid="ignore"):
                nx = xc / (zc * s * aspect)
                ny = yc / (zc * s)
        else:
            nx = xc / (self.height / 2.0 * aspect)
            ny = yc / (self.height / 2.0)
        col = (nx + 1.0) * w / 2.0
        row = (1.0 - ny) * h / 2.0
        return np.stack([col, row], 1), zc

    def to_dict(self) -> dict:
        return {
            "eye": self.eye.tolist(), "forward": self.forward.tolist(), "up": self.up.tolist(),
            "projection": self.projection.value, "fov_deg": self.fov_deg, "height": self.height,
        }


#: Default view direction (from the target towards the eye): front, right and above
#: for a y-up model.
DEFAULT_VIEW = (0.55, 0.45, 1.0)


def frame_bbox(lo, hi, *, size=(512, 512), view=DEFAULT_VIEW, up=(0.0, 1.0, 0.0),
               projection: Projection | str = Projection.PERSPECTIVE, fov_deg: float = 30.0,
               margin: float = 1.05) -> Camera:
    """A camera that sees the whole box ``[lo, hi]``.

    The box's bounding sphere is fitted into the smaller of the two image angles
    (perspective) or extents (orthographic), times ``margin``.

    Parameters
    ----------
    lo, hi : (3,) float
        World box corners.
    size : int or (width, height)
        Image size (for the aspect ratio).
    view : (3,) float
        Direction from the box centre towards the eye.
    up : (3,) float
    projection, fov_deg
        As for :class:`Camera`.
    margin : float
        Extra room, >= 1.
    """
    lo = _vec3(lo, "lo")
    hi = _vec3(hi, "hi")
    if np.any(hi < lo):
        raise InvalidInputError(f"box must have lo <= hi, got lo={lo.tolist()} hi={hi.tolist()}")
    margin = float(margin)
    if not margin >= 1.0:
        raise InvalidInputError(f"margin must be >= 1, got {margin}")
    w, h = image_size(size)
    projection = coerce_choice(Projection, projection, "projection")
    centre = 0.5 * (lo + hi)
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-9) * margin
    v = _unit(view, "view")
    aspect = w / h
    half_v = np.radians(fov_deg) / 2.0
    half_h = np.arctan(np.tan(half_v) * aspect)
    if projection is Projection.PERSPECTIVE:
        dist = radius / np.sin(min(half_v, half_h))
        height = 2.0 * dist * np.tan(half_v)
    else:
        dist = 3.0 * radius
        height = 2.0 * radius * max(1.0, 1.0 / aspect)
    return Camera(centre + v * dist, -v, _vec3(up, "up"), projection, fov_deg, height)


def turntable(lo, hi, frames: int, *, size=(512, 512), elevation_deg: float = 20.0,
              up=(0.0, 1.0, 0.0), start_deg: float = 0.0, **kwargs) -> list[Camera]:
    """``frames`` cameras circling the box about ``up`` at a fixed elevation.

    Other keyword arguments go to :func:`frame_bbox`.
    """
    frames = int(frames)
    if frames < 1:
        raise InvalidInputError(f"frames must be >= 1, got {frames}")
    u = _unit(up, "up")
    # Any vector orthogonal to up starts the circle.
    a = np.array([0.0, 0.0, 1.0]) if abs(u[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    a = a - u * (a @ u)
    a /= np.linalg.norm(a)
    b = np.cross(u, a)
    el = np.radians(elevation_deg)
    cams = []
    for i in range(frames):
        az = np.radians(start_deg) + 2.0 * np.pi * i / frames
        v = np.cos(el) * (np.cos(az) * a + np.sin(az) * b) + np.sin(el) * u
        cams.append(frame_bbox(lo, hi, size=size, view=v, up=u, **kwargs))
    return cams
