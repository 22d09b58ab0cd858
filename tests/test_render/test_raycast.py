"""The renderer against oracles: a brute-force NumPy ray marcher, analytic hits and
normals, hand-computed Phong values and closed-form compositing."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from distmap.errors import InvalidInputError
from distmap.formats.grid import Grid, GridClass, GridSet
from distmap.formats.transform import Transform
from distmap.render.camera import Camera, frame_bbox
from distmap.render.raycast import (
    Light,
    Material,
    density_from_level_set,
    phong,
    render_grid,
    trace_surface,
)

H = 0.05  # voxel size


def _sphere(n=40, r_vox=12.0, center_vox=(19.3, 20.1, 19.6), origin=(-1.0, -1.0, -1.0)):
    c = np.asarray(center_vox)
    ii = np.indices((n, n, n)).astype(np.float64)
    d = ((np.sqrt(((ii - c[:, None, None, None]) ** 2).sum(0)) - r_vox) * H).astype(np.float32)
    t = Transform.uniform(H, origin=origin)
    g = Grid.from_dense(d, transform=t, background=3 * H)
    return g, t.index_to_world(c), r_vox * H


@pytest.fixture(scope="module")
def sphere():
    return _sphere()


def _brute_march(grid: Grid, origins, dirs, t_min, t_max, dt):
    """First zero crossing along each ray by tiny fixed steps on the dense field (oracle)."""
    lo = grid.bbox_index[0] - 8
    shape = grid.bbox_index[1] - lo + 17
    dense = grid.to_dense(lo, shape).astype(np.float64)
    ts = np.arange(t_min, t_max, dt)
    out = np.full(len(origins), np.nan)
    for r in range(len(origins)):
        p = origins[r] + ts[:, None] * dirs[r]
        uvw = grid.transform.world_to_index(p) - lo
        f = map_coordinates(dense, uvw.T, order=1, mode="nearest")
        s = np.flatnonzero(np.signbit(f[1:]) != np.signbit(f[:-1]))
        if s.size:
            i = s[0]
            out[r] = ts[i] + dt * f[i] / (f[i] - f[i + 1])
    return out


@pytest.mark.parametrize("projection", ["perspective", "orthographic"], ids=["persp", "ortho"])
def test_sphere_tracing_matches_brute_force_marcher(sphere, projection):
    g, c, r = sphere
    lo, hi = g.bbox_world
    cam = frame_bbox(lo, hi, size=(28, 22), projection=projection, view=(0.4, 0.3, 1.0))
    hits = trace_surface(g, cam, (28, 22))
    o, d = cam.rays((28, 22))
    # The sphere lies within 2 r of its centre's depth, well inside the band's box.
    depth = float((c - cam.eye) @ cam.forward)
    want = _brute_march(g, o, d, t_min=depth - 2 * r, t_max=(depth + 2 * r) * 1.2, dt=0.01 * H)
    got = hits.t.reshape(-1)
    both = np.isfinite(got) & np.isfinite(want)
    # Grazing rays may disagree on hit or miss; anything else must match.
    assert (np.isfinite(got) != np.isfinite(want)).sum() <= 2
    assert both.sum() > 60
    np.testing.assert_allclose(got[both], want[both], rtol=0, atol=2e-3 * H)


def test_hits_lie_on_the_sphere_with_radial_normals(sphere):
    g, c, r = sphere
    cam = frame_bbox(*g.bbox_world, size=64)
    hits = trace_surface(g, cam, 64, normals="cd2")
    p = hits.points[hits.hit]
    radial = (p - c) / np.linalg.norm(p - c, axis=1, keepdims=True)
    # The trilinear zero set sits within a few hundredths of a voxel of the sphere.
    assert np.abs(np.linalg.norm(p - c, axis=1) - r).max() < 0.03 * H
    ang = np.degrees(np.arccos(np.clip((hits.normals[hits.hit] * radial).sum(1), -1, 1)))
    assert ang.max() < 0.3
    # Outside is right: every normal faces the eye.
    assert np.all((hits.normals[hits.hit] * hits.view[hits.hit]).sum(1) > 0)


def test_orthographic_silhouette_is_the_projected_disk(sphere):
    g, c, r = sphere
    size = 48
    cam = Camera.look_at(c + np.array([0.0, 0.0, 5.0]), c, projection="orthographic", height=4 * r)
    hits = trace_surface(g, cam, size)
    o, d = cam.rays(size)
    off = o - c
    dist = np.linalg.norm(off - (off @ d[0])[:, None] * d[0], axis=1).reshape(size, size)
    inside = dist < r - 0.6 * H
    outside = dist > r + 0.6 * H
    assert np.all(hits.hit[inside]) and not np.any(hits.hit[outside])


def test_inverted_level_set_faces_away():
    # Negating a level set swaps inside and outside: the renderer must show it, its
    # normals at the sphere now point away from the eye (no silent two-sided shading).
    g, c, r = _sphere(n=32, r_vox=9.0, center_vox=(15.5, 15.2, 15.8))
    neg = g.replace(leaf_values=-g.leaf_values, tile_values=-g.tile_values, background=-g.background)
    cam = Camera.look_at(c + np.array([0.0, 0.0, 3.0]), c, fov_deg=20)
    ok = trace_surface(g, cam, 32)
    bad = trace_surface(neg, cam, 32)
    assert np.all((ok.normals[ok.hit] * ok.view[ok.hit]).sum(1) > 0)
    front = bad.hit & (np.abs(bad.t - ok.t) < 2 * H)
    assert front.sum() > 100
    assert np.all((bad.normals[front] * bad.view[front]).sum(1) < 0)
    light = [Light((0.0, 0.0, 1.0))]
    img_ok = render_grid(g, camera=cam, size=32, lights=light, background=(0, 0, 0))
    img_bad = render_grid(neg, camera=cam, size=32, lights=light, background=(0, 0, 0))
    assert img_ok[front].mean() > 3 * img_bad[front].mean()


def test_phong_matches_hand_computed_values():
    mat = Material(ka=0.1, kd=0.8, ks=0.5, shininess=10.0)
    s2 = math.sqrt(0.5)
    light = Light((1.0, 0.0, 1.0), (1.0, 0.9, 0.8))
    c = np.array([0.5, 0.6, 0.7])
    got = phong([[0.0, 0.0, 1.0]], [[0.0, 0.0, 1.0]], c, lights=[light], material=mat)[0]
    # n.l = cos 45 deg; the halfway vector bisects l and v, so n.h = cos 22.5 deg.
    spec = 0.5 * math.cos(math.pi / 8) ** 10
    want = 0.1 * c + np.array([1.0, 0.9, 0.8]) * (0.8 * s2 * c + spec)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # A light behind the surface leaves the ambient term only (no specular either).
    back = phong([[0.0, 0.0, 1.0]], [[0.0, 0.0, 1.0]], c, lights=[Light((0.2, 0.0, -1.0))], material=mat)[0]
    np.testing.assert_allclose(back, 0.1 * c, rtol=1e-12)
    # Two lights add.
    two = phong([[0.0, 0.0, 1.0]], [[0.0, 0.0, 1.0]], c, lights=[light, light], material=mat)[0]
    np.testing.assert_allclose(two - 0.1 * c, 2 * (want - 0.1 * c), rtol=1e-12)


def test_render_surface_image(sphere):
    g, c, r = sphere
    bg = (0.2, 0.3, 0.4)
    img = render_grid(g, size=(40, 30), background=bg)
    assert img.shape == (30, 40, 3) and img.dtype == np.float32
    np.testing.assert_allclose(img[0, 0], bg, atol=1e-7)
    lit = img[15, 20]
    assert np.all(lit > 0.2)
    rgba = render_grid(g, size=(40, 30), background=None)
    assert rgba.shape == (30, 40, 4)
    assert rgba[0, 0, 3] == 0 and rgba[15, 20, 3] == 1
    # A GridSet renders its surface grid.
    again = render_grid(GridSet([g]), size=(40, 30), background=bg)
    np.testing.assert_array_equal(img, again)


def test_render_is_smooth_without_speckle(sphere):
    # Speckle is a pixel brighter or darker than all 8 of its neighbours by a margin;
    # smooth shading has no such isolated extremum inside the disk.
    g, c, r = sphere
    cam = Camera.look_at(c + np.array([0.3, 0.2, 2.0]), c, fov_deg=30)
    img = render_grid(g, camera=cam, size=64, background=None)
    lum = img[..., :3].mean(2)
    a = img[..., 3] > 0
    core = a.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            core &= np.roll(np.roll(a, dy, 0), dx, 1)
    nb = np.stack([np.roll(np.roll(lum, dy, 0), dx, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1)
                   if (dy, dx) != (0, 0)])
    above = (lum - nb.max(0))[core]
    below = (nb.min(0) - lum)[core]
    assert core.sum() > 2000
    assert max(above.max(), below.max()) < 0.01


def _slab_density(n=32, lo=8, hi=24):
    v = np.zeros((n, n, n), np.float32)
    v[lo:hi, lo:hi, lo:hi] = 1.0
    return Grid.from_dense(v, transform=Transform.uniform(1.0), background=0.0,
                           grid_class=GridClass.FOG_VOLUME, name="density")


@pytest.mark.parametrize("classification", ["post", "pre"], ids=["post", "pre"])
def test_volume_compositing_matches_closed_form(classification):
    # Opacity a*rho per voxel length and a constant colour: along a ray the
    # transmittance is exp(integral of log(1 - a rho)); premultiplied colour = c (1 - T).
    g = _slab_density()
    a = 0.08
    n = 256
    u = np.linspace(0, 1, n)
    clut = np.tile([0.9, 0.5, 0.2], (n, 1))
    olut = a * u
    cam = Camera.look_at((15.7, 16.2, 60.0), (15.7, 16.2, 0.0), projection="orthographic", height=2.0)
    img = render_grid(g, camera=cam, size=3, mode="volume", lights=[], color_lut=clut, opacity_lut=olut,
                      background=None, step_voxels=0.05, classification=classification)
    z = np.linspace(-2.0, 34.0, 72001)
    pts = np.stack([np.full_like(z, 15.7), np.full_like(z, 16.2), z])
    rho = map_coordinates(np.pad(np.zeros((32, 32, 32)), 0) + (g.to_dense((0, 0, 0), (32, 32, 32))), pts,
                          order=1, mode="constant")
    trans = np.exp(np.trapezoid(np.log1p(-a * rho), z))
    alpha = img[1, 1, 3]
    assert abs(alpha - (1 - trans)) < 2e-3
    np.testing.assert_allclose(img[1, 1, :3], np.array([0.9, 0.5, 0.2]) * alpha, rtol=1e-5)


def test_volume_early_termination_and_opacity_bounds():
    g = _slab_density()
    n = 256
    cam = Camera.look_at((16.0, 16.0, 60.0), (16.0, 16.0, 0.0), projection="orthographic", height=40.0)
    img = render_grid(g, camera=cam, size=16, mode="volume", lights=[], opacity_lut=np.full(n, 0.9),
                      color_lut=np.ones((n, 3)), background=None, max_opacity=0.95)
    a = img[..., 3]
    assert a.max() <= 1.0 and a.min() >= 0.0
    # Through the slab the ray stops as soon as 0.95 is reached (one or two samples).
    centre = a[8, 8]
    assert 0.95 <= centre < 0.9999


def test_volume_mode_of_a_level_set_is_shaded_and_framed(sphere):
    g, c, r = sphere
    cam = Camera.look_at(c + np.array([0.0, 0.0, 2.5]), c, fov_deg=30)
    key = [Light((0.0, 0.0, 1.0))]
    img = render_grid(g, camera=cam, size=48, mode="volume", lights=key, background=None)
    hits = trace_surface(g, cam, 48)
    # Covered where the surface is, clear elsewhere.
    assert np.all(img[..., 3][~hits.hit] < 1e-6)
    core = hits.hit & (np.abs((hits.normals * hits.view).sum(2)) > 0.5)
    assert np.all(img[..., 3][core] > 0.95)
    # Lit from the eye: the centre facing the light is brighter than the rim.
    lum = img[..., :3].sum(2)
    facing = (hits.normals * hits.view).sum(2)
    assert lum[facing > 0.95].mean() > lum[hits.hit & (facing < 0.6)].mean()


def test_density_from_level_set_is_half_on_the_surface(sphere):
    g, c, r = sphere
    dens = density_from_level_set(g)
    assert dens.grid_class is GridClass.FOG_VOLUME and dens.background == 0.0
    rng = np.random.default_rng(3)
    u = rng.normal(size=(100, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    np.testing.assert_allclose(dens.sample_trilinear(c + r * u), 0.5, atol=0.01)
    assert np.all(dens.sample_trilinear(np.array([c])) == 1.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(mode="xray"), "mode must be one of surface, volume"),
        (dict(normals="cd3"), "estimator must be one of"),
        (dict(size=0), "size must be between"),
        (dict(background=(1, 2)), "background must be 3 numbers"),
        (dict(camera="front"), "camera must be a Camera"),
        (dict(lights=["sun"]), "lights must be Light objects"),
        (dict(mode="volume", opacity_lut=np.ones(3)), r"opacity_lut must be \(256,\)"),
        (dict(mode="volume", step_voxels=0), "step_voxels must be"),
        (dict(mode="volume", classification="mid"), "classification must be one of post, pre"),
        (dict(material=Material(ka=0.1), isovalue=float("nan")), "isovalue must be finite"),
    ],
    ids=["mode", "normals", "size", "background", "camera", "lights", "lut", "step", "classification", "iso"],
)
def test_render_options_are_checked(sphere, kwargs, match):
    g, _, _ = sphere
    with pytest.raises(InvalidInputError, match=match):
        render_grid(g, **{"size": 8, **kwargs})


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: Light((0, 0, 0)), "light direction must be a non-zero 3-vector"),
        (lambda: Material(shininess=0), "shininess must be positive"),
        (lambda: Material(kd=-1), "kd must be a non-negative number"),
    ],
    ids=["light", "shininess", "kd"],
)
def test_light_and_material_are_checked(call, match):
    with pytest.raises(InvalidInputError, match=match):
        call()


@pytest.mark.parametrize("relax", [1.0, 1.6, 1.95], ids=["plain", "relaxed", "max-relaxed"])
def test_relaxed_sphere_tracing_never_steps_over_a_thin_wall(relax):
    # A slab 1.4 voxels thick (its sampled field dips below zero at two voxel layers
    # only) in front of a sphere: every ray must stop at the slab's front face,
    # whatever the over-relaxation.
    n = 48
    ii = np.indices((n, n, n)).astype(np.float64)
    sphere = np.sqrt(((ii - np.array([24.0, 24.0, 16.0])[:, None, None, None]) ** 2).sum(0)) - 10.0
    slab = np.abs(ii[2] - 33.5) - 0.7
    d = (np.minimum(sphere, slab) * H).astype(np.float32)
    g = Grid.from_dense(d, transform=Transform.uniform(H), background=3 * H)
    z_front = 34.2 * H
    cam = Camera.look_at((24 * H, 24 * H, 80 * H), (24 * H, 24 * H, 0.0), fov_deg=40)
    hits = trace_surface(g, cam, 32, relax=relax)
    p = hits.points[hits.hit]
    assert hits.hit.all()
    np.testing.assert_allclose(p[:, 2], z_front, atol=0.02 * H)


def test_turntable_frames_circle_the_object(sphere):
    from distmap.render.raycast import render_turntable

    g, c, r = sphere
    imgs = render_turntable(g, 4, size=24, background=None)
    assert len(imgs) == 4 and all(i.shape == (24, 24, 4) for i in imgs)
    # A sphere looks the same from every side: the same coverage in every frame.
    cover = [int((i[..., 3] > 0).sum()) for i in imgs]
    assert max(cover) - min(cover) <= 0.05 * max(cover)
    with pytest.raises(InvalidInputError, match="places its own cameras"):
        render_turntable(g, 2, size=8, camera=None)


@pytest.mark.parametrize("projection", ["perspective", "orthographic"], ids=["persp", "ortho"])
@pytest.mark.parametrize("normals", ["cd2", "bspline"], ids=["cd2", "bspline"])
def test_fused_render_equals_trace_then_phong(sphere, projection, normals):
    # render_grid's one-kernel path against the step-by-step oracle: rays, trace,
    # normals, Blinn-Phong.
    g, c, r = sphere
    cam = frame_bbox(*g.bbox_world, size=(30, 20), projection=projection, view=(0.2, 0.5, 1.0))
    lights = [Light((0.3, 0.6, 1.0), (0.9, 0.8, 0.7)), Light((-1.0, 0.0, 0.4), (0.2, 0.2, 0.3))]
    mat = Material(color=(0.7, 0.5, 0.3))
    img = render_grid(g, camera=cam, size=(30, 20), normals=normals, lights=lights, material=mat, background=None)
    hits = trace_surface(g, cam, (30, 20), normals=normals)
    np.testing.assert_array_equal(img[..., 3] > 0, hits.hit)
    want = phong(hits.normals[hits.hit], hits.view[hits.hit], mat.color, lights=lights, material=mat)
    np.testing.assert_allclose(img[hits.hit][:, :3], want, rtol=1e-5, atol=1e-6)


def test_empty_space_skips_never_pass_a_surface():
    # Small spheres scattered through a large box: rays cross wide empty regions in the
    # proximity map's long skips and pass close by, or just graze, small objects. Every
    # hit must be the first crossing the brute-force marcher finds.
    n = 96
    rng = np.random.default_rng(7)
    centres = rng.uniform(10, n - 10, (16, 3))
    radii = rng.uniform(3.0, 7.0, 16)
    ii = np.indices((n, n, n)).astype(np.float64)
    d = np.full((n, n, n), np.inf)
    for c, r in zip(centres, radii):
        d = np.minimum(d, np.sqrt(((ii - c[:, None, None, None]) ** 2).sum(0)) - r)
    g = Grid.from_dense((d * H).astype(np.float32), transform=Transform.uniform(H), background=3 * H)
    for view in ((0.4, 0.3, 1.0), (-1.0, 0.2, 0.1), (0.3, -1.0, -0.6)):
        cam = frame_bbox(*g.bbox_world, size=(36, 36), view=view)
        hits = trace_surface(g, cam, (36, 36))
        o, dirs = cam.rays((36, 36))
        depth = float((0.5 * n * H - cam.eye) @ cam.forward)
        want = _brute_march(g, o, dirs, t_min=max(0.0, depth - n * H), t_max=depth + n * H, dt=0.02 * H)
        got = hits.t.reshape(-1)
        both = np.isfinite(got) & np.isfinite(want)
        assert (np.isfinite(got) != np.isfinite(want)).sum() <= 2
        assert both.sum() > 50, both.sum()
        np.testing.assert_allclose(got[both], want[both], rtol=0, atol=4e-3 * H)


def test_surface_image_over_a_background_is_the_rgba_composited(sphere):
    # The kernel composites over the background itself (no float64 RGBA image in between):
    # the same float32 numbers as compositing its RGBA in float64.
    g, c, r = sphere
    cam = frame_bbox(*g.bbox_world, size=(31, 23), view=(0.2, 0.5, 1.0))
    bg = np.array([0.11, 0.3, 0.13])
    rgba = render_grid(g, camera=cam, size=(31, 23), background=None)
    img = render_grid(g, camera=cam, size=(31, 23), background=bg)
    assert img.dtype == np.float32 and img.shape == (23, 31, 3)
    assert 0 < (rgba[..., 3] > 0).mean() < 1
    want = (rgba[..., :3].astype(np.float64) + (1.0 - rgba[..., 3:4]) * bg).astype(np.float32)
    np.testing.assert_array_equal(img, want)
