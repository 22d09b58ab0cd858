#version 300 es
precision highp float;
uniform vec3 uMark;
out vec4 outColor;
void main() {
  vec2 d = gl_PointCoord * 2.0 - 1.0;
  float r = dot(d, d);
  if (r > 1.0) discard;
  // A bright disc with a dark rim reads on both light and dark surfaces.
  outColor = vec4(r > 0.55 ? vec3(0.0) : uMark, 1.0);
}
