#version 300 es
// Marked samples: drawn a little towards the eye, so that a sample on the true
// surface is not hidden by the grid's surface a fraction of a voxel in front of it.
in vec3 aPos;
uniform mat4 uViewProj;
uniform vec3 uEye;
uniform float uLift;
uniform float uPointSize;
void main() {
  vec3 p = aPos + normalize(uEye - aPos) * uLift;
  gl_Position = uViewProj * vec4(p, 1.0);
  gl_PointSize = uPointSize;
}
