"""The viewer's JavaScript, GLSL and HTML template (package data of :mod:`distmap.render.view`)."""
