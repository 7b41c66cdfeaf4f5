"""MitralGeom: computational anatomy of the mitral valve.

Superquadric + sparse spectral models of mitral valve leaflets, with medial surface,
thickness, measurements and population statistics. See README.md for a tour.
"""

from ._version import __version__
from .errors import FitError, InputError, MeshError, MitralGeomError, StageError
from .mesh import Mesh, clean_mesh, read_mesh, write_mesh
from .phantom import Phantom, PhantomShape, PhantomTruth, make_phantom
from .superquadric import Superquadric

__all__ = [
    "__version__", "MitralGeomError", "InputError", "MeshError", "FitError", "StageError",
    "Mesh", "read_mesh", "write_mesh", "clean_mesh",
    "Superquadric", "make_phantom", "Phantom", "PhantomShape", "PhantomTruth",
]
