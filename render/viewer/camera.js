// Camera math of the distmap viewer: the reference renderer's look-at camera
// (distmap/render/camera.py), its framing of a box (frame_bbox), its default lights
// (raycast.default_lights), and the orbit, zoom and pan of the mouse.
// Vectors are arrays of 3 numbers; matrices are column-major Float32Arrays (WebGL).
(function (root) {
  "use strict";

  function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
  function add(a, b) { return [a[0] + b[0], a[1] + b[1], a[2] + b[2]]; }
  function scale(a, s) { return [a[0] * s, a[1] * s, a[2] * s]; }
  function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
  function cross(a, b) {
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
  }
  function norm(a) { return Math.sqrt(dot(a, a)); }
  function unit(a) {
    const n = norm(a);
    if (!(n > 0)) throw new Error("zero vector");
    return scale(a, 1 / n);
  }

  // A camera as camera.py's Camera: eye, unit forward, up orthogonalised against it,
  // vertical field of view in degrees; right = forward x up.
  function makeCamera(eye, forward, up, fovDeg) {
    const f = unit(forward);
    let u = sub(up, scale(f, dot(up, f)));
    u = unit(u);
    return { eye: eye.slice(), forward: f, up: u, right: cross(f, u), fovDeg: fovDeg };
  }

  // frame_bbox with the perspective projection: the box's bounding sphere (times
  // margin) fitted into the smaller of the two image angles of a width x height image.
  function frameBox(lo, hi, width, height, opts) {
    const o = Object.assign({ view: [0.55, 0.45, 1.0], up: [0, 1, 0], fovDeg: 30, margin: 1.05 }, opts || {});
    const centre = scale(add(lo, hi), 0.5);
    const radius = Math.max(0.5 * norm(sub(hi, lo)), 1e-9) * o.margin;
    const v = unit(o.view);
    const aspect = width / height;
    const halfV = (o.fovDeg * Math.PI / 180) / 2;
    const halfH = Math.atan(Math.tan(halfV) * aspect);
    const dist = radius / Math.sin(Math.min(halfV, halfH));
    const cam = makeCamera(add(centre, scale(v, dist)), scale(v, -1), o.up, o.fovDeg);
    cam.target = centre;
    cam.radius = radius;
    return cam;
  }

  // Unit direction of the ray through pixel (col, row) (row 0 at the top, centres at
  // +0.5), as Camera.rays.
  function rayDir(cam, col, row, width, height) {
    const aspect = width / height;
    const x = (2 * (col + 0.5) / width - 1) * aspect;
    const y = 1 - 2 * (row + 0.5) / height;
    const s = Math.tan(cam.fovDeg * Math.PI / 360);
    return unit(add(cam.forward, scale(add(scale(cam.right, x), scale(cam.up, y)), s)));
  }

  // Pixel (col, row) of a world point, continuous (pixel 0's centre at 0.5), and its
  // depth along forward, as Camera.project.
  function project(cam, p, width, height) {
    const d = sub(p, cam.eye);
    const aspect = width / height;
    const s = Math.tan(cam.fovDeg * Math.PI / 360);
    const zc = dot(d, cam.forward);
    const nx = dot(d, cam.right) / (zc * s * aspect);
    const ny = dot(d, cam.up) / (zc * s);
    return { col: (nx + 1) * width / 2, row: (1 - ny) * height / 2, depth: zc };
  }

  // raycast.default_lights: a key light above-left of the camera and a weaker fill.
  function defaultLights(cam) {
    const r = cam.right, u = cam.up, b = scale(cam.forward, -1);
    const key = add(add(scale(r, -0.45), scale(u, 0.55)), b);
    const fill = add(add(scale(r, 0.25), scale(u, -0.1)), b);
    return [{ direction: unit(key), color: [0.8, 0.8, 0.8] }, { direction: unit(fill), color: [0.35, 0.35, 0.37] }];
  }

  // Rodrigues rotation of v about the unit axis k by angle a (radians).
  function rotate(v, k, a) {
    const c = Math.cos(a), s = Math.sin(a);
    return add(add(scale(v, c), scale(cross(k, v), s)), scale(k, dot(k, v) * (1 - c)));
  }

  // Orbit about the target: yaw about the world up, pitch about the camera's right
  // (kept short of the poles so that up stays defined).
  function orbit(cam, yaw, pitch, worldUp) {
    const wu = unit(worldUp || [0, 1, 0]);
    let off = sub(cam.eye, cam.target);
    let up = cam.up;
    off = rotate(off, wu, yaw);
    up = rotate(up, wu, yaw);
    const right = unit(cross(scale(off, -1), up));
    const elev = Math.asin(Math.max(-1, Math.min(1, dot(unit(off), wu))));
    const limit = Math.PI / 2 - 0.02;
    const p = Math.max(-limit - elev, Math.min(limit - elev, pitch));
    off = rotate(off, right, -p);
    up = rotate(up, right, -p);
    const eye = add(cam.target, off);
    const out = makeCamera(eye, scale(off, -1), up, cam.fovDeg);
    out.target = cam.target.slice();
    out.radius = cam.radius;
    return out;
  }

  // Dolly towards the target by a factor (< 1 closer).
  function zoom(cam, factor) {
    const off = scale(sub(cam.eye, cam.target), factor);
    const out = makeCamera(add(cam.target, off), cam.forward, cam.up, cam.fovDeg);
    out.target = cam.target.slice();
    out.radius = cam.radius;
    return out;
  }

  // Move eye and target in the image plane by (dx, dy) pixels of an image height px tall.
  function pan(cam, dx, dy, height) {
    const dist = norm(sub(cam.eye, cam.target));
    const perPixel = 2 * dist * Math.tan(cam.fovDeg * Math.PI / 360) / height;
    const shift = add(scale(cam.right, -dx * perPixel), scale(cam.up, dy * perPixel));
    const out = makeCamera(add(cam.eye, shift), cam.forward, cam.up, cam.fovDeg);
    out.target = add(cam.target, shift);
    out.radius = cam.radius;
    return out;
  }

  // View-projection matrix (column-major) matching the rays: OpenGL perspective with
  // the vertical fov, near and far planes around the target's bounding sphere.
  function viewProj(cam, width, height) {
    const dist = norm(sub(cam.eye, cam.target));
    const far = dist + 4 * cam.radius;
    const near = Math.max(dist - 2 * cam.radius, far * 1e-4);
    const f = 1 / Math.tan(cam.fovDeg * Math.PI / 360);
    const aspect = width / height;
    const r = cam.right, u = cam.up, b = scale(cam.forward, -1), e = cam.eye;
    // view rows: r, u, b; translation -R e.
    const v = [r[0], u[0], b[0], 0, r[1], u[1], b[1], 0, r[2], u[2], b[2], 0, -dot(r, e), -dot(u, e), -dot(b, e), 1];
    const p = [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) / (near - far), -1, 0, 0, 2 * far * near / (near - far), 0];
    const m = new Float32Array(16);
    for (let c = 0; c < 4; c++) {
      for (let rr = 0; rr < 4; rr++) {
        let s = 0;
        for (let k = 0; k < 4; k++) s += p[k * 4 + rr] * v[c * 4 + k];
        m[c * 4 + rr] = s;
      }
    }
    return m;
  }

  const api = { sub, add, scale, dot, cross, norm, unit, makeCamera, frameBox, rayDir, project, defaultLights,
                orbit, zoom, pan, viewProj, rotate };
  root.DistmapCamera = api;
  if (typeof module !== "undefined" && module.exports) module.exports = api;
})(typeof globalThis !== "undefined" ? globalThis : this);
