"""Write a rendered image in the format its file name asks for: PNG, JPEG or OpenEXR.

``write_image("x.jpg", image)`` writes real JPEG bytes (baseline, quality 95, through
Pillow); PNG and EXR are our own encoders (:mod:`~distmap.render.png`,
:mod:`~distmap.render.exr`). Any other suffix is refused before rendering starts by
:func:`check_image_path`, so a ``.jpg`` never receives PNG bytes.
"""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path

from distmap.errors import UnsupportedFormatError
from distmap.formats.atomic import atomic_path

__all__ = ["ImageFormat", "check_image_path", "write_image"]


class ImageFormat(StrEnum):
    """Image formats by file suffix."""

    PNG = "png"
    JPEG = "jpeg"
    EXR = "exr"


_SUFFIXES = {".png": ImageFormat.PNG, ".jpg": ImageFormat.JPEG, ".jpeg": ImageFormat.JPEG,
             ".exr": ImageFormat.EXR}

#: JPEG quality (Pillow's scale, 1-95): high, since these images are for checking results.
JPEG_QUALITY = 95


def check_image_path(path) -> ImageFormat:
    """The format ``path``'s suffix names.

    Raises
    ------
    UnsupportedFormatError
        For a suffix other than ``.png``, ``.jpg``, ``.jpeg`` or ``.exr``.
    """
    p = Path(path)
    fmt = _SUFFIXES.get(p.suffix.lower())
    if fmt is None:
        raise UnsupportedFormatError(f"{p}: unknown output suffix: cannot write images of suffix "
                                     f"{p.suffix or '(none)'!r}; "
                                     f"known: {', '.join(_SUFFIXES)}")
    return fmt


def write_image(path, image, *, bits: int = 8, exr_type: str = "half") -> Path:
    """Write ``image`` to ``path`` (temporary file, then rename) in the format of its suffix.

    Parameters
    ----------
    path : str or PathLike
        ``.png`` (8 or 16 bits), ``.jpg``/``.jpeg`` (8 bits, RGB or grey; alpha refused)
        or ``.exr`` (linear half or float samples).
    image : (H, W) or (H, W, C) array_like
        Floats in [0, 1] for PNG and JPEG (clipped, NaN as 0); any finite floats for EXR.
    bits : int
        PNG bits per channel (8 or 16); JPEG takes only 8.
    exr_type : str
        ``half`` or ``float`` samples for ``.exr``.

    Returns
    -------
    Path

    Raises
    ------
    UnsupportedFormatError
        For an unknown suffix, 16-bit or alpha JPEG.
    MissingDependencyError
        JPEG without Pillow (``pip install 'distmap[render]'``).
    InvalidInputError
        For a wrong image shape or dtype.
    """
    fmt = check_image_path(path)
    p = Path(path)
    if fmt is ImageFormat.PNG:
        from distmap.render.png import write_png

        return write_png(p, image, bits=bits)
    if fmt is ImageFormat.EXR:
        from distmap.render.exr import write_exr

        write_exr(p, image, pixel_type=exr_type)
        return p
    from distmap._deps import optional_import
    from distmap.render.png import quantize

    if bits != 8:
        raise UnsupportedFormatError(f"{p}: JPEG holds 8 bits per channel, not {bits}; write a .png for 16")
    q = quantize(image, bits=8)
    if q.shape[2] in (2, 4):
        raise UnsupportedFormatError(f"{p}: JPEG has no alpha channel; write a .png")
    pil = optional_import("PIL.Image", extra="render")
    img = pil.fromarray(q[..., 0] if q.shape[2] == 1 else q)
    with atomic_path(p) as tmp:
        img.save(tmp, format="JPEG", quality=JPEG_QUALITY)
    return p
