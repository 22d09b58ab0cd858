// The distmap viewer: WebGL2 ray casting of the scene that distmap.render.view
// inlined into this page (no network, no server). window.distmapViewer exposes the
// state to tests: ready, camera, setLayer(name), pickAt(x, y), render().
(function () {
  "use strict";
  const C = globalThis.DistmapCamera;
  const canvas = document.getElementById("view");
  const $ = (id) => document.getElementById(id);

  function fail(msg) {
    $("error").textContent = msg;
    document.body.setAttribute("data-viewer-error", msg);
    throw new Error(msg);
  }

  function decodeBlob(ref) {
    const text = $("distmap-blob-" + ref.blob).textContent.trim();
    const bin = atob(text);
    const bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    if (ref.dtype === "uint16") return new Uint16Array(bytes.buffer);
    return bytes;
  }

  const scene = JSON.parse($("distmap-scene").textContent);
  const gl = canvas.getContext("webgl2", { preserveDrawingBuffer: true, antialias: false });
  if (!gl) fail("This browser has no WebGL2: see the static images of the report.");

  function shader(type, id) {
    const s = gl.createShader(type);
    gl.shaderSource(s, $(id).textContent.trim());
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) fail(id + ": " + gl.getShaderInfoLog(s));
    return s;
  }
  function program(vs, fs) {
    const p = gl.createProgram();
    gl.attachShader(p, shader(gl.VERTEX_SHADER, vs));
    gl.attachShader(p, shader(gl.FRAGMENT_SHADER, fs));
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) fail("link: " + gl.getProgramInfoLog(p));
    return p;
  }
  const march = program("quad-vert", "march-frag");
  const pointsProg = program("points-vert", "points-frag");
  const maxTex3D = gl.getParameter(gl.MAX_3D_TEXTURE_SIZE);

  function tex3D(data, w, h, d, internal, format, type, filter) {
    if (Math.max(w, h, d) > maxTex3D) fail("grid too large for this GPU's 3D textures (" + maxTex3D + ")");
    const t = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_3D, t);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    gl.texImage3D(gl.TEXTURE_3D, 0, internal, w, h, d, 0, format, type, data);
    for (const p of [gl.TEXTURE_MIN_FILTER, gl.TEXTURE_MAG_FILTER]) gl.texParameteri(gl.TEXTURE_3D, p, filter);
    for (const p of [gl.TEXTURE_WRAP_S, gl.TEXTURE_WRAP_T, gl.TEXTURE_WRAP_R]) gl.texParameteri(gl.TEXTURE_3D, p, gl.CLAMP_TO_EDGE);
    return t;
  }
  function tex2D(data, w, internal, format, type, filter) {
    const t = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, t);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    gl.texImage2D(gl.TEXTURE_2D, 0, internal, w, 1, 0, format, type, data);
    for (const p of [gl.TEXTURE_MIN_FILTER, gl.TEXTURE_MAG_FILTER]) gl.texParameteri(gl.TEXTURE_2D, p, filter);
    for (const p of [gl.TEXTURE_WRAP_S, gl.TEXTURE_WRAP_T]) gl.texParameteri(gl.TEXTURE_2D, p, gl.CLAMP_TO_EDGE);
    return t;
  }
  function cmapTexture(colors) {
    const n = colors.length / 3;
    const px = new Uint8Array(n * 4);
    for (let i = 0; i < n; i++) {
      for (let c = 0; c < 3; c++) px[4 * i + c] = Math.round(255 * colors[3 * i + c]);
      px[4 * i + 3] = 255;
    }
    return tex2D(px, n, gl.RGBA8, gl.RGBA, gl.UNSIGNED_BYTE, gl.LINEAR);
  }

  // Textures of every field, shared between panes that show the same blob.
  const fieldCache = new Map();
  function fieldTextures(f) {
    const key = f.atlas.blob;
    if (fieldCache.has(key)) return fieldCache.get(key);
    const [cx, cy, cz] = f.cells;
    const [ax, ay, az] = f.atlas_size;
    const out = {
      index: tex3D(decodeBlob(f.index), cx, cy, cz, gl.RGBA8UI, gl.RGBA_INTEGER, gl.UNSIGNED_BYTE, gl.NEAREST),
      atlas: tex3D(decodeBlob(f.atlas), ax, ay, az, gl.R16F, gl.RED, gl.HALF_FLOAT, gl.LINEAR),
    };
    if (f.lut) out.lut = tex2D(new Float32Array(f.lut), f.lut.length / 4, gl.RGBA32F, gl.RGBA, gl.FLOAT, gl.NEAREST);
    fieldCache.set(key, out);
    return out;
  }
  const dummy3D = tex3D(new Uint8Array(4), 1, 1, 1, gl.RGBA8, gl.RGBA, gl.UNSIGNED_BYTE, gl.NEAREST);
  const dummy2D = tex2D(new Float32Array(4), 1, gl.RGBA32F, gl.RGBA, gl.FLOAT, gl.NEAREST);
  const palettes = {};
  for (const [name, cb] of Object.entries(scene.colorbar || {})) palettes[name] = cmapTexture(cb.colors);

  const panes = scene.panes.map((p) => {
    const f = p.field;
    const pane = { spec: p, field: f, tex: fieldTextures(f) };
    if (p.errors) {
      const [ax, ay, az] = f.atlas_size;
      pane.err = tex3D(decodeBlob(p.errors), ax, ay, az, gl.RGBA8, gl.RGBA, gl.UNSIGNED_BYTE, gl.LINEAR);
    }
    if (p.points) {
      const pos = new Float32Array(p.points.position);
      pane.pointBuf = gl.createBuffer();
      gl.bindBuffer(gl.ARRAY_BUFFER, pane.pointBuf);
      gl.bufferData(gl.ARRAY_BUFFER, pos, gl.STATIC_DRAW);
      pane.pointPos = p.points.position;
      pane.elemBuf = gl.createBuffer();
    }
    return pane;
  });

  const layers = scene.layers;
  const state = { layer: 0, flat: false, camera: null, defaultFor: null };

  // -- user interface ------------------------------------------------------------
  const sel = $("layer");
  layers.forEach((l, i) => {
    const o = document.createElement("option");
    o.value = String(i);
    o.textContent = l.kind === "error" ? l.name + " error" : l.name;
    sel.appendChild(o);
  });
  if (layers.length < 2) $("layer-box").style.display = "none";
  sel.addEventListener("change", () => setLayer(Number(sel.value)));
  $("flat").addEventListener("change", (e) => { state.flat = e.target.checked; render(); });
  $("reset").addEventListener("click", () => resetView());
  $("notes").textContent = (scene.notes || []).join(" ");
  $("titles").innerHTML = "";
  if (panes.length > 1) {
    for (const p of panes) {
      const d = document.createElement("div");
      d.textContent = p.spec.title;
      $("titles").appendChild(d);
    }
  }

  function drawColorbar() {
    const box = $("colorbar");
    box.innerHTML = "";
    const l = layers[state.layer];
    if (!l || l.kind !== "error") return;
    const names = [...new Set(panes.map((p) => p.spec.palette).filter(Boolean))];
    for (const name of names) {
      const cb = scene.colorbar[name];
      const c = document.createElement("canvas");
      c.width = 256;
      c.height = 1;
      const ctx = c.getContext("2d");
      const img = ctx.createImageData(256, 1);
      const n = cb.colors.length / 3;
      for (let i = 0; i < 256; i++) {
        const j = Math.min(n - 1, Math.round(i * (n - 1) / 255));
        for (let k = 0; k < 3; k++) img.data[4 * i + k] = Math.round(255 * cb.colors[3 * j + k]);
        img.data[4 * i + 3] = 255;
      }
      ctx.putImageData(img, 0, 0);
      const label = document.createElement("div");
      label.className = "colorbar-range";
      label.setAttribute("data-lo", cb.lo);
      label.setAttribute("data-hi", cb.hi);
      label.textContent = `${cb.label} (${l.name}): ${cb.lo.toPrecision(4)} to ${cb.hi.toPrecision(4)} ${cb.unit}; ${cb.clip}`;
      box.appendChild(label);
      box.appendChild(c);
    }
  }

  function setLayer(i) {
    if (typeof i === "string") i = layers.findIndex((l) => l.name === i);
    if (!(i >= 0 && i < layers.length)) throw new Error("no layer " + i);
    state.layer = i;
    sel.value = String(i);
    document.body.setAttribute("data-layer", layers[i].name);
    drawColorbar();
    render();
  }

  // -- camera ----------------------------------------------------------------------
  function paneSize() {
    return { w: canvas.width / panes.length, h: canvas.height };
  }
  function resetView() {
    const { w, h } = paneSize();
    const c = scene.camera;
    state.camera = C.frameBox(c.lo, c.hi, w, h, { view: c.view, up: c.up, fovDeg: c.fov_deg, margin: c.margin });
    render();
  }
  function resize() {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(window.innerWidth * dpr));
    const h = Math.max(1, Math.round(window.innerHeight * dpr));
    if (canvas.width !== w || canvas.height !== h || !state.camera) {
      canvas.width = w;
      canvas.height = h;
      resetView();
    }
  }

  // -- drawing -----------------------------------------------------------------------
  const u = {};
  function loc(p, name) {
    const key = p === march ? "m:" + name : "p:" + name;
    if (!(key in u)) u[key] = gl.getUniformLocation(p, name);
    return u[key];
  }
  function mat3Cols(rows) {
    // rows: 3 rows of 4 (row-major 3x4); GLSL mat3 wants columns.
    return new Float32Array([rows[0][0], rows[1][0], rows[2][0], rows[0][1], rows[1][1], rows[2][1],
                             rows[0][2], rows[1][2], rows[2][2]]);
  }
  let frame = 0;
  function render() {
    if (!state.camera) return;
    const { w, h } = paneSize();
    const cam = state.camera;
    const lights = C.defaultLights(cam);
    const vp = C.viewProj(cam, w, h);
    const layer = layers[state.layer];
    gl.enable(gl.SCISSOR_TEST);
    gl.enable(gl.DEPTH_TEST);
    gl.depthFunc(gl.LEQUAL);
    const m = scene.material;
    panes.forEach((pane, k) => {
      const x0 = Math.round(k * w);
      const pw = Math.round((k + 1) * w) - x0;
      gl.viewport(x0, 0, pw, h);
      gl.scissor(x0, 0, pw, h);
      gl.clearColor(scene.background[0], scene.background[1], scene.background[2], 1);
      gl.clearDepth(1);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      const f = pane.field;
      gl.useProgram(march);
      const units = [[gl.TEXTURE_3D, pane.tex.atlas, "uAtlas"], [gl.TEXTURE_3D, pane.tex.index, "uIndex"],
                     [gl.TEXTURE_3D, pane.err || dummy3D, "uErr"],
                     [gl.TEXTURE_2D, palettes[pane.spec.palette] || dummy2D, "uCmap"],
                     [gl.TEXTURE_2D, pane.tex.lut || dummy2D, "uLut"]];
      units.forEach(([target, t, name], i) => {
        gl.activeTexture(gl.TEXTURE0 + i);
        gl.bindTexture(target, t);
        gl.uniform1i(loc(march, name), i);
      });
      gl.uniform3iv(loc(march, "uCells"), f.cells);
      gl.uniform3iv(loc(march, "uCellLo"), f.cell_lo);
      gl.uniform3fv(loc(march, "uAtlasSize"), f.atlas_size);
      gl.uniform1f(loc(march, "uScale"), f.scale);
      gl.uniform1f(loc(march, "uOutside"), f.outside);
      gl.uniform1f(loc(march, "uInside"), f.inside);
      gl.uniformMatrix3fv(loc(march, "uW2iL"), false, mat3Cols(f.world_to_index));
      gl.uniform3fv(loc(march, "uW2iT"), f.world_to_index.map((r) => r[3]));
      gl.uniform3fv(loc(march, "uBoxLo"), f.box_lo);
      gl.uniform3fv(loc(march, "uBoxHi"), f.box_hi);
      gl.uniform3fv(loc(march, "uEye"), cam.eye);
      gl.uniform3fv(loc(march, "uFwd"), cam.forward);
      gl.uniform3fv(loc(march, "uRight"), cam.right);
      gl.uniform3fv(loc(march, "uUp"), cam.up);
      gl.uniform1f(loc(march, "uTanHalf"), Math.tan(cam.fovDeg * Math.PI / 360));
      gl.uniform4f(loc(march, "uViewport"), x0, 0, pw, h);
      gl.uniform3fv(loc(march, "uLightDir"), lights.flatMap((l) => l.direction));
      gl.uniform3fv(loc(march, "uLightCol"), lights.flatMap((l) => l.color));
      gl.uniform1i(loc(march, "uNumLights"), lights.length);
      gl.uniform3fv(loc(march, "uColor"), m.color);
      gl.uniform4f(loc(march, "uMat"), m.ka, m.kd, m.ks, m.shininess);
      gl.uniform3fv(loc(march, "uBackground"), scene.background);
      gl.uniform1i(loc(march, "uMode"), f.mode === "volume" ? 1 : 0);
      const errLayer = layer.kind === "error" && pane.err ? layer.channel : -1;
      gl.uniform1i(loc(march, "uLayer"), errLayer);
      gl.uniform1i(loc(march, "uFlat"), state.flat ? 1 : 0);
      gl.uniform1f(loc(march, "uIso"), f.iso);
      gl.uniform1i(loc(march, "uLevelSet"), f.level_set ? 1 : 0);
      gl.uniform1f(loc(march, "uSign"), f.sign);
      gl.uniform1f(loc(march, "uVoxel"), f.voxel_size);
      gl.uniformMatrix4fv(loc(march, "uViewProj"), false, vp);
      gl.uniform1f(loc(march, "uLutLo"), f.lut_lo || 0);
      gl.uniform1f(loc(march, "uLutScale"), f.lut_scale || 1);
      gl.uniform1f(loc(march, "uStepVoxels"), 0.5);
      gl.drawArrays(gl.TRIANGLES, 0, 3);
      const pts = pane.spec.points;
      if (pts && layer.kind === "error" && pts.worst[layer.name]) {
        const idx = new Uint16Array(pts.worst[layer.name]);
        gl.useProgram(pointsProg);
        gl.bindBuffer(gl.ARRAY_BUFFER, pane.pointBuf);
        const a = gl.getAttribLocation(pointsProg, "aPos");
        gl.enableVertexAttribArray(a);
        gl.vertexAttribPointer(a, 3, gl.FLOAT, false, 0, 0);
        gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, pane.elemBuf);
        gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, idx, gl.DYNAMIC_DRAW);
        gl.uniformMatrix4fv(loc(pointsProg, "uViewProj"), false, vp);
        gl.uniform3fv(loc(pointsProg, "uEye"), cam.eye);
        gl.uniform1f(loc(pointsProg, "uLift"), 1.5 * f.voxel_size);
        gl.uniform1f(loc(pointsProg, "uPointSize"), 7 * (window.devicePixelRatio || 1));
        gl.uniform3f(loc(pointsProg, "uMark"), 0.2, 1.0, 0.9);
        gl.drawElements(gl.POINTS, idx.length, gl.UNSIGNED_SHORT, 0);
      }
    });
    gl.finish();
    frame += 1;
    document.body.setAttribute("data-frame", String(frame));
  }

  // -- picking -------------------------------------------------------------------------
  // The marked sample nearest to a click (CSS pixels), within 10 pixels.
  function pickAt(x, y) {
    const dpr = window.devicePixelRatio || 1;
    const { w, h } = paneSize();
    const px = x * dpr, py = y * dpr;
    const k = Math.min(panes.length - 1, Math.floor(px / w));
    const pane = panes[k];
    const layer = layers[state.layer];
    const pts = pane.spec.points;
    const box = $("pick");
    if (!pts || layer.kind !== "error" || !pts.worst[layer.name]) return null;
    let best = null;
    for (const i of pts.worst[layer.name]) {
      const p = pts.position.slice(3 * i, 3 * i + 3);
      const q = C.project(state.camera, p, w, h);
      const d = Math.hypot(q.col + k * w - px, q.row - py);
      if (q.depth > 0 && d <= 10 * dpr && (!best || d < best.d)) best = { i, d, p };
    }
    if (!best) {
      box.textContent = "";
      box.removeAttribute("data-error-deg");
      return null;
    }
    const i = best.i;
    const err = pts.errors[layer.name][i];
    const ed = pts.edge_distance_voxels ? pts.edge_distance_voxels[i] : null;
    const fmt = (v, n) => (v === null || v === undefined ? "n/a" : Number(v).toPrecision(n));
    const others = Object.keys(pts.errors).map((e) => `${e} ${fmt(pts.errors[e][i], 6)}°`).join(", ");
    box.textContent = `${pane.spec.title}: ${layer.name} error ${fmt(err, 6)}°\n` +
      `distance to nearest sharp edge ${ed === null ? "none" : fmt(ed, 4) + " voxels"}\n` +
      `position ${best.p.map((v) => v.toPrecision(6)).join(", ")}\n` +
      `|phi| at the true surface ${fmt(pts.position_error_voxels[i], 4)} voxels; all: ${others}`;
    box.setAttribute("data-error-deg", err === null ? "nan" : String(err));
    box.setAttribute("data-edge-voxels", ed === null ? "none" : String(ed));
    box.setAttribute("data-position", best.p.join(","));
    return { index: i, error_deg: err, edge_distance_voxels: ed, position: best.p };
  }

  // -- mouse and keys ------------------------------------------------------------------
  let drag = null;
  canvas.addEventListener("contextmenu", (e) => e.preventDefault());
  canvas.addEventListener("mousedown", (e) => {
    drag = { x: e.clientX, y: e.clientY, x0: e.clientX, y0: e.clientY, pan: e.shiftKey || e.button === 2 };
    canvas.style.cursor = "grabbing";
  });
  window.addEventListener("mouseup", (e) => {
    if (drag && Math.hypot(e.clientX - drag.x0, e.clientY - drag.y0) < 3) pickAt(e.clientX, e.clientY);
    drag = null;
    canvas.style.cursor = "grab";
  });
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    drag.x = e.clientX;
    drag.y = e.clientY;
    const dpr = window.devicePixelRatio || 1;
    if (drag.pan) state.camera = C.pan(state.camera, dx * dpr, dy * dpr, canvas.height);
    else state.camera = C.orbit(state.camera, -dx * 0.01, -dy * 0.01, scene.camera.up);
    render();
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    state.camera = C.zoom(state.camera, Math.exp(e.deltaY * 0.001));
    render();
  }, { passive: false });
  window.addEventListener("keydown", (e) => {
    if (e.key === "r" || e.key === "R") resetView();
    const n = Number(e.key);
    if (n >= 1 && n <= layers.length) setLayer(n - 1);
  });
  window.addEventListener("resize", resize);

  // A layer named in the address (#layer=cd4) starts selected, for links and tests.
  const m = /(?:^#|&)layer=([^&]+)/.exec(location.hash);
  const start = m ? layers.findIndex((l) => l.name === decodeURIComponent(m[1])) : 0;
  if (/(?:^#|&)clean=1/.test(location.hash)) document.body.classList.add("clean");
  state.layer = start >= 0 ? start : 0;
  sel.value = String(state.layer);
  document.body.setAttribute("data-layer", layers[state.layer].name);
  drawColorbar();
  resize();
  globalThis.distmapViewer = { get camera() { return state.camera; }, setLayer, pickAt, render, resetView,
                               layers, scene, ready: true };
  document.body.setAttribute("data-ready", "1");
})();
