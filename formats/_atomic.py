"""The old private path of :mod:`distmap.formats.atomic`, for the modules not yet moved to it.

``batch.py`` and ``pipeline.py`` still import from here; once they import
:mod:`distmap.formats.atomic`, this module goes.
"""

from distmap.formats.atomic import atomic_path, check_output, check_output_folder, default_file_mode, temporary_target

__all__ = ["atomic_path", "check_output", "check_output_folder", "default_file_mode", "temporary_target"]
