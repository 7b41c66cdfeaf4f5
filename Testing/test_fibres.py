"""Direction attributes (fibre fields): recovered against the phantom's known fibres, at every
level of detail, exported to Abaqus / FEBio and parsed back, sign-free, and refused when bad."""

import copy
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest

import MitralGeomLib as mg
from MitralGeomLib.export import export_model
from MitralGeomLib.fibres import (
    FibreInput,
    add_fibre_field,
    doubled_angle,
    fibres_from_mesh,
    read_fibres,
    write_fibres_csv,
)
from MitralGeomLib.phantom_fibres import FibreShape, phantom_fibres

LEVELS = (None, 0.999, 0.99, 0.95, (8, 16))


def angle_error_deg(d, truth):
    """Angle (deg) between lines: sign free."""
    cos = np.abs(np.einsum("ij,ij->i", d, truth)) / (np.linalg.norm(d, axis=1) * np.linalg.norm(truth, axis=1))
    return np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))


@pytest.fixture(scope="module")
def open_model(clean_model):
    """The default phantom's model (a copy: fibres are added to it) and the phantom."""
    ph, model = clean_model
    return ph, copy.deepcopy(model)


@pytest.fixture(scope="module")
def dispersed(open_model):
    """Individual fibres about the truth (its splay), half of them flipped, fitted."""
    ph, model = open_model
    fib, truths = phantom_fibres(ph, dispersed=True, flip_fraction=0.5, seed=1)
    model = copy.deepcopy(model)
    report = add_fibre_field(model, fib)
    return model, truths["valve"], report


def test_direction_field_recovers_the_phantom_fibres_at_every_level(dispersed, capsys):
    model, truth, report = dispersed
    assert report.n_used == report.n_points and report.n_far == 0
    assert report.distance_max_mm < 0.8  # the sides lie half a thickness from the medial surface
    errors = {}
    for level in LEVELS:
        med = model.surfaces(level)["medial"]
        d = med.point_data["fibre"]
        assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
        # tangent to the medial surface at that level
        assert np.percentile(np.abs(np.einsum("ij,ij->i", d, med.vertex_normals())), 99) < 0.05
        true_d, true_splay = truth.at_points(med.points)
        err = angle_error_deg(d, true_d)
        splay_err = np.abs(med.point_data["fibre_splay_deg"] - true_splay)
        errors[level] = (np.median(err), np.percentile(err, 95), np.median(splay_err))
    with capsys.disabled():
        for level, (med_, p95, sp) in errors.items():
            print(f"\nopen valve, level {level}: direction error median {med_:.2f} p95 {p95:.2f} deg, "
                  f"splay error median {sp:.2f} deg", end="")
    assert errors[None][0] < 2.0 and errors[None][1] < 6.0
    assert errors[None][2] < 1.5  # the splay, from the fibres' own dispersion
    assert errors[0.999][0] < 3.0
    # fewer coefficients, larger error: the level of detail is a real cut
    assert errors[0.95][0] > errors[None][0]


@pytest.fixture(scope="module")
def small():
    """A coarse phantom and its model at low orders (fast fits)."""
    ph = mg.make_phantom(n_omega=96, n_s=16)
    return ph, mg.analyze(ph.mesh, mg.Settings(K=8, L=16))


def test_fibre_field_on_leaflets_given_apart(capsys, tmp_path):
    """A closed valve's leaflets, each over its own chart; the fibre map on a finer mesh of it."""
    from MitralGeomLib.phantom_closed import make_closed_phantom

    model = mg.analyze(make_closed_phantom().leaflets)
    fib, truths = phantom_fibres(make_closed_phantom(n_s=48, n_t=96), dispersed=True, flip_fraction=0.5, seed=1)
    report = add_fibre_field(model, fib)
    assert set(report.per_leaflet) == {"anterior", "posterior"} and report.n_far == 0
    one, _ = phantom_fibres(make_closed_phantom(), leaflet="anterior", dispersed=False)
    assert min(report.coverage.values()) > 0.95
    with pytest.raises(mg.InputError, match=r"the fibre points cover only \d+% of leaflet 'posterior'"):
        add_fibre_field(model, one)
    for level in (None, 0.99):
        surf = model.surfaces(level)
        for name in ("anterior", "posterior"):
            med = surf[f"{name}/medial"]
            err = angle_error_deg(med.point_data["fibre"], truths[name].at_points(med.points)[0])
            with capsys.disabled():
                print(f"\nclosed valve {name}, level {level}: direction error median {np.median(err):.2f} p95 "
                      f"{np.percentile(err, 95):.2f} deg", end="")
            if level is None:
                assert np.median(err) < 2.0, name
    # kept with the model: a saved and loaded model has the same field
    back = mg.ValveModel.load(model.save(tmp_path / "closed"))
    a, b = model.surfaces()["medial"], back.surfaces()["medial"]
    assert np.array_equal(a.point_data["fibre"], b.point_data["fibre"])
    assert np.array_equal(a.point_data["fibre_splay_deg"], b.point_data["fibre_splay_deg"])


def test_fibres_from_the_command_line(small, tmp_path, capsys):
    from MitralGeomLib.cli import main

    ph, model = small
    result = model.save(tmp_path / "valve")
    fib, _ = phantom_fibres(ph, dispersed=False, seed=6)
    csv_path = write_fibres_csv(fib, tmp_path / "fibres.csv")
    assert main(["export", str(result), "--format", "febio", "--fibres", str(csv_path), "--out",
                 str(tmp_path / "fe")]) == 0
    assert f"fibres: {len(fib.points)} of {len(fib.points)} points matched" in capsys.readouterr().out
    feb = ET.parse(tmp_path / "fe" / "medial_shells.feb").getroot()
    assert len(feb.findall("./MeshData/ElementData[@type='mat_axis']/e")) == model.surfaces()["medial"].n_faces
    assert main(["export", str(result), "--format", "abaqus", "--fibres", str(tmp_path / "none.csv")]) == 2
    # analyze takes the field too, and keeps it with the saved model
    mesh_path = mg.write_mesh(ph.mesh, tmp_path / "valve.vtp")
    assert main(["analyze", str(mesh_path), "--out", str(tmp_path / "analysed"), "-K", "8", "-L", "16",
                 "--fibres", str(csv_path)]) == 0
    assert "points matched" in capsys.readouterr().out
    saved = mg.ValveModel.load(tmp_path / "analysed").surfaces()["medial"]
    assert saved.point_data["fibre"].shape == (saved.n_points, 3)
    # a bad fibre file stops analyze before the analysis, with nothing written
    assert main(["analyze", str(mesh_path), "--out", str(tmp_path / "not"), "--fibres", str(tmp_path / "none.csv")]) == 2
    assert not (tmp_path / "not").exists()


def test_fibre_field_is_sign_free(small):
    ph, model = small
    fields = []
    for flip in (0.0, 0.5):
        fib, _ = phantom_fibres(ph, dispersed=True, flip_fraction=flip, seed=4)
        m = copy.deepcopy(model)
        add_fibre_field(m, fib, estimate_splay=False)
        fields.append(m.first_leaflet.attributes)
    assert set(fields[0]) == {"fibre_cos2a", "fibre_sin2a"}
    for k in fields[0]:
        assert np.array_equal(fields[0][k].coefficients, fields[1][k].coefficients), k
    rng = np.random.default_rng(0)
    d = rng.normal(size=(50, 3))
    e1, e2 = np.eye(3)[[0] * 50], np.eye(3)[[1] * 50]
    assert all(np.array_equal(a, b) for a, b in zip(doubled_angle(d, e1, e2), doubled_angle(-d, e1, e2), strict=True))


def _abaqus_sections(lines):
    sec, cur = {}, None
    for line in lines:
        if line.startswith("**"):
            continue
        if line.startswith("*"):
            cur = line.split(",")[0].upper()
            sec.setdefault(cur, []).append([line])
        elif cur:
            sec[cur][-1].append(line)
    return sec


def _numbers(line):
    return [float(v) for v in line.split(",")[1:]]


def test_fe_exports_carry_element_directions_and_nodal_thickness(open_model, tmp_path, capsys):
    ph, model = open_model
    model = copy.deepcopy(model)
    # preferred directions with their splay given (a light-scattering map)
    fib, truths = phantom_fibres(ph, dispersed=False, with_splay=True, flip_fraction=0.5, seed=2)
    add_fibre_field(model, fib)
    truth = truths["valve"]
    med = model.surfaces()["medial"]
    p, f = med.points, med.faces
    normal = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    true_d, _ = truth.at_points(p[f].mean(axis=1))
    # the truth at each element centre, in the element's plane
    true_d -= np.einsum("ij,ij->i", true_d, normal)[:, None] * normal

    def check(a, label):
        assert a.shape == (med.n_faces, 3), label
        assert np.allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-6), label
        assert np.abs(np.einsum("ij,ij->i", a, normal)).max() < 1e-6, label
        err = angle_error_deg(a, true_d)
        with capsys.disabled():
            print(f"\n{label}: element direction error median {np.median(err):.3f} p95 "
                  f"{np.percentile(err, 95):.3f} max {err.max():.3f} deg", end="")
        assert err.max() < 2.0, label

    # ---- Abaqus
    inp = export_model(model, tmp_path / "abq", "abaqus")[0].read_text(encoding="utf-8").splitlines()
    sec = _abaqus_sections(inp)
    dist = sec["*DISTRIBUTION"][0]
    assert "LOCATION=ELEMENT" in dist[0] and "TABLE=FIBRE_TABLE" in dist[0]
    assert sec["*DISTRIBUTION TABLE"][0][1].replace(" ", "") == "COORD3D,COORD3D"
    assert dist[1].startswith(",")  # the default line, then one line per element in order
    rows = dist[2:]
    assert [int(r.split(",")[0]) for r in rows] == list(range(1, med.n_faces + 1))
    ab = np.array([_numbers(r) for r in rows])
    check(ab[:, :3], "Abaqus")
    assert np.abs(np.einsum("ij,ij->i", ab[:, :3], ab[:, 3:])).max() < 1e-6  # b in the plane, across a
    assert np.abs(np.einsum("ij,ij->i", ab[:, 3:], normal)).max() < 1e-6
    ori = sec["*ORIENTATION"][0]
    assert "NAME=FIBRE_ORI" in ori[0] and ori[1] == "FIBRE_DIST"
    assert "ORIENTATION=FIBRE_ORI" in sec["*SHELL SECTION"][0][0]
    thick = np.array([_numbers(r)[0] for r in sec["*NODAL THICKNESS"][0][1:]])
    assert np.allclose(thick, med.point_data["thickness"], rtol=1e-8)
    # scalar attributes: field variables at the nodes, named in a comment
    names = dict(re.findall(r"\*\* FIELD VARIABLE (\d+): (\S+)", "\n".join(inp)))
    assert set(names.values()) == {"fibre_orientation_index", "fibre_splay_deg"}
    for block in sec["*INITIAL CONDITIONS"]:
        var = re.search(r"VARIABLE=(\d+)", block[0]).group(1)
        vals = np.array([float(r.split(",")[1]) for r in block[1:]])
        assert block[1].startswith("MitralValve-1.1,")
        assert np.allclose(vals, med.point_data[names[var]], rtol=1e-8, atol=1e-9)
    assert "*INSTANCE" in sec

    # ---- FEBio
    feb = ET.parse(export_model(model, tmp_path / "feb", "febio")[0]).getroot()
    data = {(e.get("type") or e.get("name")): e for e in feb.findall("./MeshData/ElementData")}
    shells = np.array([[float(v) for v in e.text.split(",")] for e in data["shell thickness"].findall("e")])
    assert np.allclose(shells, med.point_data["thickness"][f], rtol=1e-8)
    axes = data["mat_axis"].findall("e")
    assert [int(e.get("lid")) for e in axes] == list(range(1, med.n_faces + 1))
    a = np.array([[float(v) for v in e.find("a").text.split(",")] for e in axes])
    d = np.array([[float(v) for v in e.find("d").text.split(",")] for e in axes])
    check(a, "FEBio mat_axis")
    assert np.abs(np.einsum("ij,ij->i", a, d)).max() < 1e-6 and np.abs(np.einsum("ij,ij->i", d, normal)).max() < 1e-6
    assert data["fibre"].get("data_type") == "vec3"
    fibre = np.array([[float(v) for v in e.text.split(",")] for e in data["fibre"].findall("e")])
    assert np.allclose(fibre, a, atol=1e-8)
    nodes = {e.get("name"): e for e in feb.findall("./MeshData/NodeData")}
    assert set(nodes) == {"fibre_orientation_index", "fibre_splay_deg"}
    assert feb.find("./Mesh/Nodes").get("name") == nodes["fibre_splay_deg"].get("node_set")
    splay = np.array([float(e.text) for e in nodes["fibre_splay_deg"].findall("node")])
    assert np.allclose(splay, med.point_data["fibre_splay_deg"], rtol=1e-8, atol=1e-9)
    # the splay given with the input comes back
    assert np.median(np.abs(splay - truth.at_points(p)[1])) < 0.3


def test_fibre_files_read_back(tmp_path, open_model):
    ph, _ = open_model
    fib, _ = phantom_fibres(ph, dispersed=False, with_splay=True, seed=3)
    back = read_fibres(write_fibres_csv(fib, tmp_path / "fibres.csv"))
    assert np.allclose(back.points, fib.points, atol=1e-6) and np.allclose(back.directions, fib.directions, atol=1e-8)
    assert np.allclose(back.splay_deg, fib.splay_deg, atol=1e-6)
    # a headerless CSV, columns in the documented order
    rows = np.hstack([fib.points[:50], fib.directions[:50]])
    (tmp_path / "plain.csv").write_text("\n".join(",".join(map(str, r)) for r in rows), encoding="utf-8")
    assert np.allclose(read_fibres(tmp_path / "plain.csv").directions, fib.directions[:50], atol=1e-12)
    # saved by a spreadsheet program as "CSV UTF-8": a byte-order mark before the header
    text = (tmp_path / "fibres.csv").read_text(encoding="utf-8")
    (tmp_path / "sheet.csv").write_text(text, encoding="utf-8-sig")
    assert np.allclose(read_fibres(tmp_path / "sheet.csv").directions, fib.directions, atol=1e-8)
    (tmp_path / "latin.csv").write_bytes(("# splay in \u00b0\n" + text).encode("cp1252"))
    with pytest.raises(mg.InputError, match="not UTF-8 text"):
        read_fibres(tmp_path / "latin.csv")
    # a mesh with a vector point-data array (vertices not on the leaflet's sides dropped by the phantom)
    mesh = ph.mesh.copy()
    region = ph.truth.vertex_region
    vec = np.zeros((mesh.n_points, 3))
    vec[region <= 1] = fib.directions
    vec[region > 1] = [1.0, 0.0, 0.0]
    mesh.point_data["fibres"] = vec
    mesh.point_data["splay"] = np.full(mesh.n_points, 5.0)
    mg.write_mesh(mesh, tmp_path / "fibres.vtp")
    got = read_fibres(tmp_path / "fibres.vtp", splay_array="splay")
    assert got.points.shape == (mesh.n_points, 3) and np.allclose(got.directions[region <= 1], fib.directions,
                                                                    atol=1e-6)
    assert np.allclose(got.splay_deg, 5.0) and np.isclose(got.weights.sum(), mesh.area())
    with pytest.raises(mg.InputError, match="no point-data array 'strain'"):
        read_fibres(tmp_path / "fibres.vtp", array="strain")
    (tmp_path / "bad.csv").write_text("x,y,z,u,v,w\n1,2,3,1,0,0\n", encoding="utf-8")
    with pytest.raises(mg.InputError, match=r"lacks column\(s\) \['dx', 'dy', 'dz'\]"):
        read_fibres(tmp_path / "bad.csv")


def test_bad_fibre_input_is_refused_clearly(small):
    ph, model = small
    model = copy.deepcopy(model)
    fib, _ = phantom_fibres(ph, dispersed=False, seed=5)
    pts, dirs = fib.points, fib.directions
    zero = dirs.copy()
    zero[7] = 0.0
    with pytest.raises(mg.InputError, match="1 fibre direction\\(s\\) have zero length \\(the first at row 7\\)"):
        FibreInput(pts, zero)
    nan = dirs.copy()
    nan[3, 1] = np.nan
    with pytest.raises(mg.InputError, match="NaN or infinite \\(the first at row 3\\)"):
        FibreInput(pts, nan)
    nan_pts = pts.copy()
    nan_pts[11] = np.nan
    with pytest.raises(mg.InputError, match="NaN or infinite coordinates"):
        FibreInput(nan_pts, dirs)
    # a fifth of the points 15 mm away from the valve
    far = pts.copy()
    far[::5] += [0.0, 0.0, 15.0]
    with pytest.raises(mg.InputError, match=r"\(20%\) lie more than .* mm from the valve's medial surface"):
        add_fibre_field(model, FibreInput(far, dirs))
    # a few stray points are left out and counted
    stray = pts.copy()
    stray[:10] += [0.0, 0.0, 15.0]
    report = add_fibre_field(model, FibreInput(stray, dirs), estimate_splay=False)
    assert report.n_far == 10 and report.n_used == len(pts) - 10 and report.distance_max_mm > 5
    # the fibre field of another valve (another size and pose)
    other = mg.make_phantom(n_omega=96, n_s=16, shape=mg.PhantomShape(a1=16.0, a2=10.0, a3=15.0),
                            transform="random", seed=9)
    with pytest.raises(mg.InputError, match="of this valve"):
        add_fibre_field(model, phantom_fibres(other, dispersed=False)[0])
    # vectors across the leaflet, not along it
    normals = ph.truth.superquadric.normal(ph.truth.vertex_eta[ph.truth.vertex_region <= 1],
                                           ph.truth.vertex_omega[ph.truth.vertex_region <= 1])
    with pytest.raises(mg.InputError, match="out of the leaflet's tangent plane"):
        add_fibre_field(model, FibreInput(pts, normals))
    mesh = ph.mesh.copy()
    mesh.point_data["a"] = np.zeros((mesh.n_points, 3))
    mesh.point_data["b"] = np.zeros((mesh.n_points, 3))
    with pytest.raises(mg.InputError, match="name the fibre direction array"):
        fibres_from_mesh(mesh)


def test_fibre_shape_turns_from_circumferential_to_radial():
    shape = FibreShape()
    assert np.isclose(shape.angle(0.0), 0.0) and np.isclose(np.degrees(shape.angle(1.0)), 90.0)
    assert shape.splay_deg(0.0) < shape.splay_deg(1.0)
