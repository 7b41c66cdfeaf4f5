from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def phantom():
    import MitralGeomLib as mg

    return mg.make_phantom()


@pytest.fixture(scope="session")
def clean_model():
    """The default phantom and its analysis with default settings (shared by several suites)."""
    import MitralGeomLib as mg

    ph = mg.make_phantom()
    return ph, mg.analyze(ph.mesh)



def sphere_mesh(radius: float, resolution: int):
    """A clean, outward-oriented VTK sphere as a Mesh (a genus-0 surface for tests)."""
    import MitralGeomLib as mg
    from MitralGeomLib.mesh import from_vtk
    from vtkmodules.vtkFiltersSources import vtkSphereSource

    src = vtkSphereSource()
    src.SetRadius(radius)
    src.SetThetaResolution(resolution)
    src.SetPhiResolution(resolution)
    src.Update()
    return mg.clean_mesh(from_vtk(src.GetOutput()))


def node_set(inp_lines, name):
    """Node numbers of an Abaqus *NSET."""
    at = inp_lines.index(f"*NSET, NSET={name}") + 1
    nodes = []
    while at < len(inp_lines) and not inp_lines[at].startswith("*"):
        nodes += [int(v) for v in inp_lines[at].split(",")]
        at += 1
    return nodes
