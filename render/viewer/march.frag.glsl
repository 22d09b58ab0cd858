#version 300 es
// Ray casting of a narrow-band grid packed as a brick atlas (see distmap.render.view).
//
// Surface mode: sphere tracing of the level set (Hart, "Sphere tracing: a geometric
// method for the antialiased ray tracing of implicit surfaces", The Visual Computer 12,
// 1996), empty cells crossed in one step from the proximity map (Cohen and Sheffer,
// "Proximity clouds", 1994), the crossing refined by regula falsi, the normal by central
// differences of trilinear samples one voxel apart (the reference renderer's cd2) and
// Blinn-Phong shading with the reference renderer's lights and material.
// Volume mode: the patent's front-to-back compositing (EP 0 915 434) with its colour
// and opacity tables, post-classification, opacity corrected per step.
precision highp float;
precision highp int;
precision highp sampler3D;
precision highp usampler3D;

uniform sampler3D uAtlas;    // R16F: value / uScale
uniform usampler3D uIndex;   // RGBA8UI per leaf cell: brick (x, y, z) and flag
uniform sampler3D uErr;      // RGBA8: error layers in the atlas layout
uniform sampler2D uCmap;     // 256 x 1 colour map of the error layers
uniform sampler2D uLut;      // 256 x 1 RGBA32F colour and opacity per voxel length
uniform ivec3 uCells;
uniform ivec3 uCellLo;
uniform vec3 uAtlasSize;
uniform float uScale, uOutside, uInside;
uniform mat3 uW2iL;          // world to index, linear part
uniform vec3 uW2iT;          // world to index, translation
uniform vec3 uBoxLo, uBoxHi; // index box of the bricks
uniform vec3 uEye, uFwd, uRight, uUp;
uniform float uTanHalf;
uniform vec4 uViewport;      // x, y, width, height (pixels)
uniform vec3 uLightDir[2];
uniform vec3 uLightCol[2];
uniform int uNumLights;
uniform vec3 uColor;
uniform vec4 uMat;           // ka, kd, ks, shininess
uniform vec3 uBackground;
uniform int uMode;           // 0 surface, 1 volume
uniform int uLayer;          // -1 shaded, else the channel of uErr
uniform int uFlat;           // 1: error colours unshaded
uniform float uIso;
uniform int uLevelSet;       // 1: values are distances (sphere tracing), 0: fixed steps
uniform float uSign;         // +1 outward normal along the gradient, -1 against it
uniform float uVoxel;        // world length of one packed voxel
uniform mat4 uViewProj;
uniform float uLutLo, uLutScale, uStepVoxels;

out vec4 outColor;

// The brick texel of index point p (tc, true) or the constant of its empty cell.
bool locate(vec3 p, out vec3 tc, out float v, out int prox) {
  vec3 fp = floor(p);
  ivec3 c = ivec3(floor(fp / 8.0));
  ivec3 cc = c - uCellLo;
  tc = vec3(0.0);
  if (any(lessThan(cc, ivec3(0))) || any(greaterThanEqual(cc, uCells))) {
    v = uOutside;
    prox = 127;
    return false;
  }
  uvec4 e = texelFetch(uIndex, cc, 0);
  if (e.a != 0u) {
    v = (e.a >= 128u) ? uInside : uOutside;
    prox = int(e.a & 127u);
    return false;
  }
  vec3 local = p - vec3(c * 8);
  tc = (vec3(e.rgb) * 9.0 + local + 0.5) / uAtlasSize;
  v = 0.0;
  prox = 0;
  return true;
}

float field(vec3 p) {
  vec3 tc;
  float v;
  int prox;
  if (locate(p, tc, v, prox)) return texture(uAtlas, tc).r * uScale;
  return v;
}

vec3 gradientWorld(vec3 p) {
  vec3 g = 0.5 * vec3(field(p + vec3(1, 0, 0)) - field(p - vec3(1, 0, 0)),
                      field(p + vec3(0, 1, 0)) - field(p - vec3(0, 1, 0)),
                      field(p + vec3(0, 0, 1)) - field(p - vec3(0, 0, 1)));
  // Chain rule: d/dx_world = (d/d ijk) * (d ijk / dx_world).
  return g * uW2iL;
}

vec3 phong(vec3 n, vec3 v, vec3 c, float strength) {
  vec3 col = uMat.x * c;
  for (int i = 0; i < 2; i++) {
    if (i >= uNumLights) break;
    vec3 l = uLightDir[i];
    float ndl = dot(n, l);
    if (ndl <= 0.0) continue;
    vec3 h = l + v;
    float hn = length(h);
    float spec = 0.0;
    if (hn > 0.0) {
      float ndh = dot(n, h) / hn;
      if (ndh > 0.0) spec = uMat.z * pow(ndh, uMat.w);
    }
    col += strength * uLightCol[i] * (uMat.y * ndl * c + spec);
  }
  return col;
}

// Ray parameter interval (world t) of the index box.
vec2 slab(vec3 o, vec3 d) {
  vec3 inv = 1.0 / d;
  vec3 ta = (uBoxLo - o) * inv;
  vec3 tb = (uBoxHi - o) * inv;
  vec3 t0 = min(ta, tb);
  vec3 t1 = max(ta, tb);
  return vec2(max(max(t0.x, t0.y), max(t0.z, 0.0)), min(min(t1.x, t1.y), t1.z));
}

float depthOf(vec3 xw) {
  vec4 c = uViewProj * vec4(xw, 1.0);
  return clamp(c.z / c.w * 0.5 + 0.5, 0.0, 1.0);
}

vec3 classify(float v, out float a) {
  float u = clamp((v - uLutLo) * uLutScale, 0.0, 1.0) * 255.0;
  int i = min(int(u), 254);
  float w = u - float(i);
  vec4 e = mix(texelFetch(uLut, ivec2(i, 0), 0), texelFetch(uLut, ivec2(i + 1, 0), 0), w);
  a = e.a;
  return e.rgb;
}

void main() {
  vec2 px = gl_FragCoord.xy - uViewport.xy;
  float aspect = uViewport.z / uViewport.w;
  float nx = (2.0 * px.x / uViewport.z - 1.0) * aspect;
  float ny = 2.0 * px.y / uViewport.w - 1.0;
  vec3 dir = normalize(uFwd + uTanHalf * (nx * uRight + ny * uUp));
  vec3 oi = uW2iL * uEye + uW2iT;
  vec3 di = uW2iL * dir;
  float dlen = length(di);  // voxels per world unit
  vec2 tt = slab(oi, di);
  gl_FragDepth = 1.0;
  if (!(tt.y > tt.x)) {
    outColor = vec4(uBackground, 1.0);
    return;
  }
  vec3 view = -dir;
  if (uMode == 1) {
    float step = uStepVoxels / dlen;
    float trans = 1.0;
    vec3 acc = vec3(0.0);
    float t = tt.x;
    float firstHit = -1.0;
    for (int n = 0; n < 8192; n++) {
      if (t > tt.y || 1.0 - trans >= 0.999) break;
      vec3 p = oi + t * di;
      vec3 tc;
      float v;
      int prox;
      bool brick = locate(p, tc, v, prox);
      if (!brick && prox >= 2 && uOutside == 0.0) {
        t += max(step, float(prox - 1) * 8.0 / dlen);
        continue;
      }
      float rho = brick ? texture(uAtlas, tc).r * uScale : v;
      float a;
      vec3 c = classify(rho, a);
      if (a > 0.0) {
        a = a >= 1.0 ? 1.0 : 1.0 - pow(1.0 - a, uStepVoxels);
        vec3 g = -gradientWorld(p);
        float gn = length(g);
        vec3 s = uMat.x * c;
        if (gn > 0.0) {
          vec3 nn = g / gn;
          if (dot(nn, view) >= 0.0) s = phong(nn, view, c, 1.0);
        }
        if (firstHit < 0.0) firstHit = t;
        acc += trans * a * s;
        trans *= 1.0 - a;
      }
      t += step;
    }
    outColor = vec4(acc + trans * uBackground, 1.0);
    if (firstHit >= 0.0 && trans < 0.5) gl_FragDepth = depthOf(uEye + firstHit * dir);
    return;
  }
  // Surface: sphere tracing.
  float minStep = 0.05 / dlen;
  float fixedStep = 0.5 / dlen;
  float t = tt.x;
  float tp = t;
  float fp = field(oi + t * di) - uIso;
  bool hit = false;
  float ta = 0.0, tb = 0.0, fa = 0.0, fb = 0.0;
  if (fp < 0.0) {
    hit = true;
    ta = t; tb = t; fa = 0.0; fb = 0.0;
  }
  for (int n = 0; n < 4096 && !hit; n++) {
    float s = uLevelSet == 1 ? max(0.9 * fp, minStep) : fixedStep;
    vec3 p = oi + (tp + s) * di;
    vec3 tc;
    float v;
    int prox;
    if (!locate(p, tc, v, prox) && prox >= 2) {
      // Nothing that can change side within prox - 1 cells (chessboard, so Euclidean too).
      s = max(s, float(prox - 1) * 8.0 / dlen);
    }
    t = tp + s;
    if (t > tt.y) break;
    float f = field(oi + t * di) - uIso;
    if (f < 0.0) {
      hit = true;
      ta = tp; fa = fp; tb = t; fb = f;
      break;
    }
    tp = t;
    fp = f;
  }
  if (!hit) {
    outColor = vec4(uBackground, 1.0);
    return;
  }
  for (int k = 0; k < 12; k++) {
    if (!(fa - fb > 0.0)) break;
    float tm = ta + (tb - ta) * fa / (fa - fb);
    float fm = field(oi + tm * di) - uIso;
    if (fm > 0.0) { ta = tm; fa = fm; } else { tb = tm; fb = fm; }
  }
  float th = (fa - fb > 0.0) ? ta + (tb - ta) * fa / (fa - fb) : tb;
  vec3 ph = oi + th * di;
  vec3 xw = uEye + th * dir;
  vec3 g = uSign * gradientWorld(ph);
  float gn = length(g);
  vec3 n = gn > 0.0 ? g / gn : -dir;
  vec3 base = uColor;
  if (uLayer >= 0) {
    vec3 tc;
    float v;
    int prox;
    float e = 1.0;
    if (locate(ph, tc, v, prox)) e = texture(uErr, tc)[uLayer];
    base = texture(uCmap, vec2(e * (255.0 / 256.0) + 0.5 / 256.0, 0.5)).rgb;
    if (uFlat == 1) {
      outColor = vec4(base, 1.0);
      gl_FragDepth = depthOf(xw);
      return;
    }
  }
  outColor = vec4(clamp(phong(n, view, base, 1.0), 0.0, 1.0), 1.0);
  gl_FragDepth = depthOf(xw);
}
