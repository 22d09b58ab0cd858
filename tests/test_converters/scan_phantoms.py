"""Partial-volume phantoms with known surfaces, for the scan converter's tests and bench.

A voxel's density is the fraction of its parallelepiped (the index cell
``ijk + [-1/2, 1/2]^3`` mapped by the affine) inside the shape, integrated on
``k x k`` lines along index axis 0: exactly (a quadratic in the line parameter) for
ellipsoids, by bisection on the exact distance for the torus. Loaded by path
(``importlib``) so that it is not a test module.
"""

from __future__ import annotations

import numpy as np


def _cells(shape, affine, k):
    """World start points and direction of the k*k sub-lines of every voxel."""
    a = np.asarray(affine, float)
    lin, t = a[:3, :3], a[:3, 3]
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3).astype(float)
    centres = ijk @ lin.T + t
    s = (np.arange(k) + 0.5) / k - 0.5
    sj, sk = np.meshgrid(s, s, indexing="ij")
    offs = np.stack([np.full(k * k, -0.5), sj.ravel(), sk.ravel()], 1) @ lin.T
    return centres, offs, lin[:, 0]


def ellipsoid_density(shape, affine, centre, radii, *, k=12):
    """Partial-volume density (0..1) of an axis-aligned world ellipsoid, float64 (X, Y, Z)."""
    centres, offs, d = _cells(shape, affine, k)
    c = np.asarray(centre, float)
    r = np.asarray(radii, float)
    out = np.zeros(len(centres))
    # Voxels far from the surface are 0 or 1 outright.
    q = (((centres - c) / r) ** 2).sum(1)
    reach = np.linalg.norm(affine[:3, :3], axis=0).sum() / r.min()
    inner = np.sqrt(q) < 1 - reach
    near = ~inner & (np.sqrt(q) < 1 + reach)
    out[inner] = 1.0
    p = centres[near][:, None, :] + offs[None]  # (n, k*k, 3) line starts; line x = p + t d, t in [0, 1]
    e = (p - c) / r
    f = d / r
    qa = (f * f).sum()
    qb = 2 * (e * f).sum(-1)
    qc = (e * e).sum(-1) - 1
    disc = qb * qb - 4 * qa * qc
    sq = np.sqrt(np.maximum(disc, 0))
    t0 = np.clip((-qb - sq) / (2 * qa), 0, 1)
    t1 = np.clip((-qb + sq) / (2 * qa), 0, 1)
    length = np.where(disc > 0, t1 - t0, 0.0)
    out[near] = length.mean(1)
    return out.reshape(shape)


def ellipsoid_truth(centre, radii, n, *, seed=0):
    """``n`` points on the ellipsoid and their unit outward normals (world)."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    r = np.asarray(radii, float)
    p = np.asarray(centre, float) + v * r
    nrm = v / r
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return p, nrm


def torus_sdf(p, centre, major, minor):
    """Exact signed distance to a torus about the world z axis."""
    q = np.asarray(p, float) - centre
    ring = np.sqrt(q[..., 0] ** 2 + q[..., 1] ** 2) - major
    return np.sqrt(ring**2 + q[..., 2] ** 2) - minor


def torus_density(shape, affine, centre, major, minor, *, k=8, steps=8, iters=30):
    """Partial-volume density of a torus, by bisection of sign changes on each sub-line."""
    centres, offs, d = _cells(shape, affine, k)
    c = np.asarray(centre, float)
    sdf0 = torus_sdf(centres, c, major, minor)
    reach = 0.5 * np.linalg.norm(affine[:3, :3], axis=0).sum()
    out = (sdf0 < 0).astype(float)
    near = np.abs(sdf0) < reach
    p = (centres[near][:, None, :] + offs[None]).reshape(-1, 3)
    ts = np.linspace(0, 1, steps + 1)
    vals = np.stack([torus_sdf(p + t * d, c, major, minor) for t in ts], 1)
    length = np.zeros(len(p))
    dt = ts[1] - ts[0]
    for s in range(steps):
        a, b = vals[:, s], vals[:, s + 1]
        length += ((a < 0) & (b < 0)) * dt
        ch = np.nonzero((a < 0) != (b < 0))[0]
        lo = np.full(ch.size, ts[s])
        hi = np.full(ch.size, ts[s + 1])
        neg_lo = a[ch] < 0
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            vm = torus_sdf(p[ch] + mid[:, None] * d, c, major, minor) < 0
            same = vm == neg_lo
            lo = np.where(same, mid, lo)
            hi = np.where(same, hi, mid)
        root = 0.5 * (lo + hi)
        length[ch] += np.where(neg_lo, root - ts[s], ts[s + 1] - root)
    out[near] = length.reshape(-1, k * k).mean(1)
    return out.reshape(shape)


def torus_truth(centre, major, minor, n, *, seed=0):
    """``n`` points on the torus and their unit outward normals."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(0, 2 * np.pi, n)
    v = rng.uniform(0, 2 * np.pi, n)
    nrm = np.stack([np.cos(u) * np.cos(v), np.sin(u) * np.cos(v), np.sin(v)], 1)
    ring = np.stack([np.cos(u), np.sin(u), np.zeros(n)], 1) * major
    return np.asarray(centre, float) + ring + minor * nrm, nrm


def surface_errors(grid, points, normals):
    """(position error in output voxels (n,), normal error in degrees (n,)) at true surface points.

    The position error is ``|phi(p)|`` (trilinear), the normal error the angle between
    ``grid.normal(p)`` (central differences of trilinear samples) and the truth.
    """
    pos = np.abs(grid.sample_trilinear(points)) / grid.voxel_size
    n = grid.normal(points)
    ang = np.degrees(np.arccos(np.clip((n * normals).sum(1), -1.0, 1.0)))
    return pos, ang


def rotation(axis, angle_deg):
    """(3, 3) rotation about a unit axis (Rodrigues)."""
    a = np.asarray(axis, float)
    a /= np.linalg.norm(a)
    t = np.radians(angle_deg)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k


# -- fidelity to the data's own iso-surface ------------------------------------------------
def raw_surface(volume, iso):
    """Marching cubes of the raw volume (Lewiner), vertices in world units by the file's affine.

    Returns ``(vertices (V, 3) world, component (V,) int, sizes (C,) extent in input voxels)``;
    components are the mesh's connected pieces (through shared vertices), ``sizes`` the
    largest edge of each piece's index-space bounding box.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from skimage.measure import marching_cubes

    d = np.asarray(volume.data, np.float32)
    v, f, _, _ = marching_cubes(d, level=float(iso), method="lewiner", allow_degenerate=False)
    n = len(v)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    nc, comp = connected_components(g, directed=False)
    lo = np.full((nc, 3), np.inf)
    hi = np.full((nc, 3), -np.inf)
    np.minimum.at(lo, comp, v)
    np.maximum.at(hi, comp, v)
    return volume.transform.index_to_world(v.astype(np.float64)), comp, (hi - lo).max(1)


def fidelity(grid, volume, iso, *, min_size=2.0):
    """The grid's zero set against the raw iso-surface, output voxels.

    ``|phi|`` (trilinear) at the raw marching-cubes vertices: median, p95 and max;
    a component of that surface larger than ``min_size`` input voxels is *lost* when
    fewer than half of its vertices lie within half a voxel of the zero set.
    """
    xyz, comp, size = raw_surface(volume, iso)
    phi = np.abs(grid.sample_trilinear(xyz)) / grid.voxel_size
    near = np.bincount(comp, phi < 0.5, minlength=len(size)) / np.bincount(comp, minlength=len(size))
    big = size > min_size
    return dict(median=float(np.median(phi)), p95=float(np.percentile(phi, 95)), max=float(phi.max()),
                components=int(big.sum()), lost=int((big & (near < 0.5)).sum()))


def thin_structures(shape=(64, 64, 64), *, noise=0.0, seed=0):
    """Density (0..1, float64) of thin tubes and sheets, partial-volume, with optional noise.

    Tubes of diameter 0.6, 0.8, 1.0 and 1.5 voxels along tilted lines and sheets of
    thickness 0.5, 0.8 and 1.0 voxels on tilted planes (each a capped slab), sampled
    as the fraction of each voxel (4^3 sub-samples) inside. Iso 0.5 of such a
    structure thinner than a voxel still has a raw surface wherever a voxel is more
    than half covered: those are what a filter must not erase.
    """
    rng = np.random.default_rng(seed)
    s = (np.arange(4) + 0.5) / 4 - 0.5
    sub = np.stack(np.meshgrid(s, s, s, indexing="ij"), -1).reshape(-1, 3)
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3).astype(float)
    inside = np.zeros((len(ijk), len(sub)), bool)
    tubes = [((10.3, 12.2, 8.1), (0.9, 0.3, 0.3), 0.6), ((12.1, 30.4, 10.3), (0.8, 0.1, 0.55), 0.8),
             ((8.6, 48.3, 12.7), (0.7, -0.2, 0.65), 1.0), ((30.2, 10.5, 40.1), (0.1, 0.95, 0.2), 1.5)]
    sheets = [((40.3, 32.2, 20.1), (0.95, 0.2, 0.25), 0.5), ((48.6, 32.1, 32.4), (0.9, -0.3, 0.3), 0.8),
              ((56.2, 30.3, 44.7), (0.85, 0.25, -0.45), 1.0)]
    for chunk in np.array_split(np.arange(len(ijk)), 16):
        p = ijk[chunk][:, None, :] + sub[None]
        acc = np.zeros(p.shape[:2], bool)
        for c, d, dia in tubes:
            d = np.asarray(d) / np.linalg.norm(d)
            q = p - np.asarray(c)
            t = q @ d
            r = np.linalg.norm(q - t[..., None] * d, axis=-1)
            acc |= (r < dia / 2) & (np.abs(t) < 24)
        for c, nrm, th in sheets:
            nrm = np.asarray(nrm) / np.linalg.norm(nrm)
            q = p - np.asarray(c)
            t = q @ nrm
            lat = np.linalg.norm(q - t[..., None] * nrm, axis=-1)
            acc |= (np.abs(t) < th / 2) & (lat < 10)
        inside[chunk] = acc
    f = inside.mean(1).reshape(shape)
    if noise:
        f = f + rng.normal(0.0, noise, f.shape)
    return f
