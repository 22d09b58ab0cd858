"""Operations on level sets after conversion.

CSG, offsets and morphology, filters, resampling, levels of detail, mesh extraction, fog
volumes, segmentation and clipping. Each operation takes grids as any converter or codec
gives them (:class:`~distmap.formats.grid.GridSet`) and returns a new set that keeps the
grids and metadata it did not touch and records what it did in the result grid's
``distmap_history`` metadata (see :mod:`distmap.levelset._io`).

Where OpenVDB approximates (min/max CSG, PDE dilation, interpolating resamplers), every
level set produced here is re-distanced: its band values are the signed distance to the
result's zero set, to float32 rounding plus the stated error of the zero set itself.

Layer: ``levelset`` sits above ``converters`` (it reuses their mesh and component
kernels) and below ``render`` and ``batch``; it never imports either.
"""
