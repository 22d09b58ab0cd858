// Tests of the viewer's camera math (node --test; run from tests/test_render/test_view_js.py).
"use strict";
const test = require("node:test");
const assert = require("node:assert/strict");
const path = require("node:path");
const C = require(path.join(__dirname, "..", "..", "..", "render", "viewer", "camera.js"));

const close = (a, b, tol, msg) => {
  for (let i = 0; i < a.length; i++) assert.ok(Math.abs(a[i] - b[i]) <= tol, `${msg}: ${a} vs ${b}`);
};

test("frameBox puts the box's bounding sphere tangent to the narrower image angle", () => {
  const lo = [-1, -2, -0.5], hi = [3, 1, 0.5];
  for (const [w, h] of [[512, 512], [800, 400], [300, 600]]) {
    const cam = C.frameBox(lo, hi, w, h);
    const centre = [1, -0.5, 0];
    const dist = C.norm(C.sub(cam.eye, centre));
    const radius = 0.5 * C.norm(C.sub(hi, lo)) * 1.05;
    const halfV = 15 * Math.PI / 180;
    const halfH = Math.atan(Math.tan(halfV) * w / h);
    assert.ok(Math.abs(Math.asin(radius / dist) - Math.min(halfV, halfH)) < 1e-12);
    close(C.unit(C.sub(centre, cam.eye)), cam.forward, 1e-12, "looks at the centre");
  }
});

test("a pixel's ray projects back onto that pixel", () => {
  const cam = C.frameBox([0, 0, 0], [1, 2, 3], 640, 480);
  for (const [col, row] of [[0, 0], [639, 479], [320.25, 17.5], [100, 400]]) {
    const d = C.rayDir(cam, col, row, 640, 480);
    const p = C.add(cam.eye, C.scale(d, 5));
    const q = C.project(cam, p, 640, 480);
    assert.ok(Math.abs(q.col - (col + 0.5)) < 1e-9 && Math.abs(q.row - (row + 0.5)) < 1e-9, `${col},${row}: ${q.col},${q.row}`);
  }
});

test("the view-projection matrix agrees with project and keeps the object between the planes", () => {
  const cam = C.frameBox([-1, -1, -1], [1, 1, 1], 400, 300);
  const m = C.viewProj(cam, 400, 300);
  for (const p of [[0, 0, 0], [1, 1, 1], [-1, 0.5, -1], [0.3, -0.9, 0.2]]) {
    const c = [0, 1, 2, 3].map((r) => m[r] * p[0] + m[4 + r] * p[1] + m[8 + r] * p[2] + m[12 + r]);
    const nx = c[0] / c[3], ny = c[1] / c[3], nz = c[2] / c[3];
    const q = C.project(cam, p, 400, 300);
    assert.ok(Math.abs((nx + 1) * 200 - q.col) < 1e-3 && Math.abs((1 - ny) * 150 - q.row) < 1e-3);
    assert.ok(nz > -1 && nz < 1);
  }
});

test("orbit keeps the distance to the target and the up vector unit and orthogonal", () => {
  let cam = C.frameBox([0, 0, 0], [2, 2, 2], 512, 512);
  const d0 = C.norm(C.sub(cam.eye, cam.target));
  for (let i = 0; i < 20; i++) cam = C.orbit(cam, 0.3, 0.2);
  assert.ok(Math.abs(C.norm(C.sub(cam.eye, cam.target)) - d0) < 1e-9);
  assert.ok(Math.abs(C.dot(cam.up, cam.forward)) < 1e-9 && Math.abs(C.norm(cam.up) - 1) < 1e-12);
  // Pitch stops short of the pole: the view direction never becomes parallel to up.
  assert.ok(Math.abs(C.dot(cam.forward, [0, 1, 0])) < 0.9999);
});

test("zoom and pan move as asked", () => {
  const cam = C.frameBox([0, 0, 0], [1, 1, 1], 512, 512);
  const z = C.zoom(cam, 0.5);
  assert.ok(Math.abs(C.norm(C.sub(z.eye, z.target)) - 0.5 * C.norm(C.sub(cam.eye, cam.target))) < 1e-12);
  // The scene follows the mouse: the old target moves by +dx on screen.
  const p = C.pan(cam, 40, 0, 512);
  const q = C.project(p, cam.target, 512, 512);
  assert.ok(Math.abs(q.col - (256 + 40)) < 1e-6 && Math.abs(q.row - 256) < 1e-6, `${q.col}, ${q.row}`);
});

test("default lights are the reference renderer's", () => {
  const cam = C.makeCamera([0, 0, 5], [0, 0, -1], [0, 1, 0], 30);
  const [key, fill] = C.defaultLights(cam);
  // right = (1, 0, 0), up = (0, 1, 0), back = (0, 0, 1)
  close(key.direction, C.unit([-0.45, 0.55, 1.0]), 1e-12, "key");
  close(fill.direction, C.unit([0.25, -0.1, 1.0]), 1e-12, "fill");
  assert.deepEqual(key.color, [0.8, 0.8, 0.8]);
  assert.deepEqual(fill.color, [0.35, 0.35, 0.37]);
});
