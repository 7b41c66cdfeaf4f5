import locale
from pathlib import Path

import numpy as np
import pytest

import MitralGeomLib as mg

ROOT = Path(__file__).resolve().parents[1]
#: Leaflets given apart, each modelled over a chart of its own (default chart settings).
CHART = mg.Settings(leaflet_model="chart")


@pytest.fixture(autouse=True)
def _process_locale_kept():
    """Each test leaves the process' locale as it found it. A C library that sets it (GDCM's
    DICOM writer sets "C") changes what every later text file and subprocess output is
    decoded with, in the tests that follow in the same process, and in a user's session when
    the library does it: the library must not, and a test that makes it happen puts it back."""
    before = locale.setlocale(locale.LC_ALL)
    yield
    after = locale.setlocale(locale.LC_ALL)
    assert after == before, f"the process' locale was changed from {before!r} to {after!r}"


def read_png(path):
    """(facts, PNG text, RGB pixels as floats) of a report figure (`report.figure_facts`)."""
    import json

    from PIL import Image

    from MitralGeomLib.report import FACTS_KEY

    with Image.open(path) as image:
        info = dict(image.info)
        pixels = np.asarray(image.convert("RGB"), float)
    return json.loads(info[FACTS_KEY]), info, pixels


@pytest.fixture(scope="session")
def phantom():
    return mg.make_phantom()


@pytest.fixture(scope="session")
def clean_model():
    """The default phantom and its analysis with default settings (shared by several suites)."""
    ph = mg.make_phantom()
    return ph, mg.analyze(ph.mesh)


@pytest.fixture(scope="session")
def clean_closed():
    """``get(family)``: a clean closed phantom of that family (60 x 120 chart rows, 8 cap
    segments) and its analysis leaflet by leaflet with default chart settings, made once
    per session (shared by several suites; read-only)."""
    from MitralGeomLib.phantom_closed import closed_phantom_family, make_closed_phantom

    made = {}

    def get(family: str):
        if family not in made:
            ph = make_closed_phantom(dict(closed_phantom_family())[family], n_s=60, n_t=120, n_cap=8)
            made[family] = (ph, mg.analyze(ph.leaflets, CHART))
        return made[family]

    return get


def sphere_mesh(radius: float, resolution: int):
    """A clean, outward-oriented VTK sphere as a Mesh (a genus-0 surface for tests)."""
    from vtkmodules.vtkFiltersSources import vtkSphereSource

    import MitralGeomLib as mg
    from MitralGeomLib.mesh import from_vtk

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


def interior_rows(n_s: int, n_omega: int, lo: float = 0.1, hi: float = 0.9, omega_margin: float = 0.0):
    """Mask of the vertices of a reconstructed (n_s rows x n_omega columns, row-major) surface
    grid away from its rims: rows strictly between ``lo`` and ``hi`` of the way from the free
    edge (s = 0) to the annulus (s = 1) and, with ``omega_margin``, columns that far from
    either end of an open omega range (a fraction of ``n_omega``)."""
    s = np.repeat(np.linspace(0, 1, n_s), n_omega)
    inner = (s > lo) & (s < hi)
    if omega_margin:
        col = np.tile(np.arange(n_omega), n_s)
        inner &= (col > omega_margin * n_omega) & (col < (1 - omega_margin) * n_omega)
    return inner


def truth_thickness_and_medial_error(model, ph, s_range=(0.05, 0.95)):
    """RMS of (thickness - truth) and of the medial surface's distance to the truth medial,
    over the medial grid's interior rows (a whole-valve model of a phantom)."""
    T = ph.truth.superquadric
    med = model.surfaces()["medial"]
    pr = T.project(med.points)

    def rm(e, w):
        return T.point(e, w) + ph.truth.medial_deviation(e, w)[:, None] * T.normal(e, w)

    h = 1e-5
    nm = np.cross(rm(pr.eta + h, pr.omega) - rm(pr.eta - h, pr.omega), rm(pr.eta, pr.omega + h) - rm(pr.eta, pr.omega - h))
    nm /= np.linalg.norm(nm, axis=1, keepdims=True)
    # truth full thickness measured on the medial normal
    t_truth = ph.truth.thickness(pr.eta, pr.omega) * np.abs(np.einsum("ij,ij->i", nm, T.normal(pr.eta, pr.omega)))
    inner = interior_rows(model.settings.n_s, model.settings.n_omega, *s_range)
    t_err = (med.point_data["thickness"] - t_truth)[inner]
    m_err = (pr.distance - ph.truth.medial_deviation(pr.eta, pr.omega))[inner]
    return np.sqrt(np.mean(t_err ** 2)), np.sqrt(np.mean(m_err ** 2))


def shipped_sample(relative: str) -> Path:
    """A shipped sample file's path (`mg.sample_data_path`); the test is skipped where it is
    not shipped."""
    try:
        path = mg.sample_data_path(relative)
    except mg.InputError:
        pytest.skip("sample data folder not found")
    if not path.is_file():
        pytest.skip(f"{path} not shipped")
    return path


@pytest.fixture(scope="session")
def tee_sample():
    """``get(name)``: a shipped 3-D TEE label map ("008_00_gt", the manual segmentation;
    "008_00_pred", a neural network's) and its model from the anterior (2) and posterior
    (3) labels with default settings, made once per session (shared by several suites;
    read-only); the test is skipped where the sample is not shipped."""
    from MitralGeomLib import imaging

    made = {}

    def get(name: str):
        if name not in made:
            image = imaging.read_image(shipped_sample(f"mvtool_3dtee/{name}.nii.gz"))
            made[name] = (image, mg.analyze(imaging.label_surfaces(image, {"anterior": 2, "posterior": 3})))
        return made[name]

    return get
