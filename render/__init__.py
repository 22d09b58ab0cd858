"""The half of distmap that checks results: a reference renderer and a normal-accuracy evaluator.

* :func:`render_grid` (:mod:`~distmap.render.raycast`): sphere-traced level sets and the
  patent's volume ray caster, Phong-shaded with the estimators of
  :mod:`~distmap.render.normals`; :func:`write_png` (8 or 16 bits) or
  :func:`write_exr` (half or float OpenEXR) writes the image.
* :func:`distmap.render.evaluate.evaluate` and :func:`evaluate_phantom`:
  angular normal error against ground truth (:mod:`~distmap.render.truth`), the
  Fig. 7 phantoms, the error view; :func:`write_report_html`
  (:mod:`~distmap.render.report`) writes a self-contained report.
* :func:`plan_voxel_size` (:mod:`~distmap.render.error_model`): the coarsest voxel
  size that meets a normal-error target; :func:`convert_for_normal_error` converts
  at it and checks the result.

Names are imported on first use, so ``import distmap.render`` stays cheap. The
evaluator's main function is not re-exported: ``distmap.render.evaluate`` is its
module, so use ``from distmap.render.evaluate import evaluate``.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "render_grid": "raycast",
    "render_turntable": "raycast",
    "trace_surface": "raycast",
    "Light": "raycast",
    "Material": "raycast",
    "Mode": "raycast",
    "Camera": "camera",
    "frame_bbox": "camera",
    "turntable": "camera",
    "write_png": "png",
    "write_exr": "exr",
    "write_image": "image",
    "Estimator": "normals",
    "estimate_normals": "normals",
    "evaluate_phantom": "evaluate",
    "make_phantom": "evaluate",
    "error_view": "evaluate",
    "EvaluationResult": "evaluate",
    "truth_from_source": "truth",
    "write_report_html": "report",
    "plan_voxel_size": "error_model",
    "VoxelSizePlan": "error_model",
    "convert_for_normal_error": "error_model",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'distmap.render' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"distmap.render.{mod}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
