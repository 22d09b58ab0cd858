"""Index-to-world transforms.

``xyz = transform.index_to_world(ijk)``: voxel centres sit at integer ``ijk``. A
transform is a 4x4 affine matrix (last row ``0 0 0 1``) mapping homogeneous index
coordinates to world coordinates; the common case is a uniform voxel size plus a
translation (OpenVDB's ``UniformScaleTranslateMap``), scans bring anisotropic
spacing and tilted axes (a full affine, OpenVDB's ``AffineMap``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from distmap.errors import InvalidInputError

__all__ = ["Transform", "check_voxel_size"]


def check_voxel_size(voxel_size, *, name: str = "voxel_size") -> float:
    """Return ``voxel_size`` as a float, or raise if it is not finite and positive."""
    try:
        value = float(voxel_size)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a positive number, got {voxel_size!r}") from exc
    if not np.isfinite(value) or value <= 0.0:
        raise InvalidInputError(f"{name} must be a finite positive number, got {voxel_size!r}")
    return value


@dataclass(frozen=True, eq=False)
class Transform:
    """An affine map from index space (``ijk``) to world space (``xyz``).

    Parameters
    ----------
    matrix : (4, 4) array_like of float
        Homogeneous affine; ``xyz = matrix[:3, :3] @ ijk + matrix[:3, 3]``.
    """

    matrix: np.ndarray = field(repr=False)

    def __post_init__(self):
        m = np.array(self.matrix, dtype=np.float64)
        if m.shape != (4, 4):
            raise InvalidInputError(f"transform matrix must be 4x4, got shape {m.shape}")
        if not np.all(np.isfinite(m)):
            raise InvalidInputError("transform matrix must be finite")
        if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0]):
            raise InvalidInputError(f"transform matrix last row must be 0 0 0 1, got {m[3]}")
        det = np.linalg.det(m[:3, :3])
        if not abs(det) > 0.0:
            raise InvalidInputError("transform matrix is singular")
        m.setflags(write=False)
        object.__setattr__(self, "matrix", m)

    # -- construction -------------------------------------------------------------
    @classmethod
    def uniform(cls, voxel_size: float, origin=(0.0, 0.0, 0.0)) -> Transform:
        """Uniform voxel size plus translation: ``xyz = voxel_size * ijk + origin``.

        Parameters
        ----------
        voxel_size : float
            Edge length of a voxel, world units.
        origin : (3,) array_like of float
            World position of the centre of voxel ``ijk = (0, 0, 0)``.
        """
        h = check_voxel_size(voxel_size)
        m = np.eye(4)
        m[:3, :3] *= h
        m[:3, 3] = np.asarray(origin, dtype=np.float64).reshape(3)
        return cls(m)

    @classmethod
    def from_affine(cls, affine) -> Transform:
        """Build from a (4, 4) or (3, 4) affine."""
        a = np.asarray(affine, dtype=np.float64)
        if a.shape == (3, 4):
            a = np.vstack([a, [0.0, 0.0, 0.0, 1.0]])
        return cls(a)

    # -- properties ---------------------------------------------------------------
    @cached_property
    def inverse_matrix(self) -> np.ndarray:
        """(4, 4) float64 world-to-index matrix."""
        inv = np.linalg.inv(self.matrix)
        inv.setflags(write=False)
        return inv

    @property
    def linear(self) -> np.ndarray:
        """(3, 3) float64 linear part (columns are the world vectors of the index axes)."""
        return self.matrix[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        """(3,) float64 world position of ``ijk = (0, 0, 0)``."""
        return self.matrix[:3, 3]

    @cached_property
    def voxel_sizes(self) -> np.ndarray:
        """(3,) float64 world length of one step along each index axis."""
        return np.linalg.norm(self.linear, axis=0)

    @property
    def voxel_size(self) -> float:
        """Smallest voxel edge, world units (the voxel size for uniform transforms)."""
        return float(self.voxel_sizes.min())

    @cached_property
    def is_uniform(self) -> bool:
        """True when the linear part is a uniform scale times a rotation."""
        a = self.linear
        s = self.voxel_sizes
        return bool(
            np.allclose(s, s[0], rtol=1e-9, atol=0.0)
            and np.allclose(a.T @ a, np.eye(3) * s[0] ** 2, rtol=1e-9, atol=1e-12 * s[0] ** 2)
        )

    @cached_property
    def is_scale_translate(self) -> bool:
        """True when the linear part is diagonal (axis-aligned voxels)."""
        a = self.linear
        return bool(np.count_nonzero(a - np.diag(np.diag(a))) == 0)

    @property
    def voxel_volume(self) -> float:
        """Volume of one voxel, world units cubed."""
        return float(abs(np.linalg.det(self.linear)))

    # -- mapping ------------------------------------------------------------------
    def index_to_world(self, ijk) -> np.ndarray:
        """Map (..., 3) index coordinates to (..., 3) float64 world coordinates."""
        p = np.asarray(ijk, dtype=np.float64)
        return p @ self.linear.T + self.translation

    def world_to_index(self, xyz) -> np.ndarray:
        """Map (..., 3) world coordinates to (..., 3) float64 index coordinates."""
        p = np.asarray(xyz, dtype=np.float64)
        inv = self.inverse_matrix
        return p @ inv[:3, :3].T + inv[:3, 3]

    def gradient_to_world(self, grad_ijk) -> np.ndarray:
        """Map (..., 3) gradients with respect to ``ijk`` to gradients with respect to ``xyz``.

        By the chain rule, ``grad_xyz = A^-T grad_ijk`` where ``A`` is the linear part.
        """
        g = np.asarray(grad_ijk, dtype=np.float64)
        return g @ self.inverse_matrix[:3, :3]

    # -- comparisons and serialisation --------------------------------------------
    def __eq__(self, other) -> bool:
        return isinstance(other, Transform) and np.array_equal(self.matrix, other.matrix)

    def __hash__(self) -> int:
        return hash(self.matrix.tobytes())

    def __repr__(self) -> str:
        if self.is_uniform and self.is_scale_translate:
            return f"Transform.uniform({self.voxel_size!r}, origin={self.translation.tolist()!r})"
        return f"Transform.from_affine({self.matrix.tolist()!r})"

    def to_dict(self) -> dict:
        """JSON-friendly form: ``{"matrix": 4x4 nested list}``."""
        return {"matrix": self.matrix.tolist()}

    @classmethod
    def from_dict(cls, data: dict) -> Transform:
        """Inverse of :meth:`to_dict`."""
        return cls.from_affine(data["matrix"])
