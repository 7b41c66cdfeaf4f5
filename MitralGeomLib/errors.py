"""The one family of errors the library raises for bad input or failed stages.

Every message says what was wrong, the value seen, and what to do about it, so that
the CLI can print it and exit with code 2, and Slicer can show it in an error dialog.
"""

from __future__ import annotations


class MitralGeomError(Exception):
    """Base class of every error the library raises on purpose."""


class InputError(MitralGeomError, ValueError):
    """The input (file, mesh, array, setting) cannot be used as given."""


class MeshError(InputError):
    """A mesh is empty, malformed, non-manifold or of the wrong topology."""


class FitError(MitralGeomError):
    """A model could not be fitted to the data (too few points, degenerate geometry)."""


class StageError(MitralGeomError):
    """A pipeline stage failed; the message names the stage."""
