"""Every figure the package writes, read back from its PNG (issue #17): its colour limits
against the field it plots, its units and titles (the facts `report.save_figure` writes in
the file's metadata), its panels and its pixels (a picture in every panel, not a blank)."""

import re

import numpy as np
import pytest
from conftest import CHART, read_png

import MitralGeomLib as mg
from MitralGeomLib.phantom import PhantomShape
from MitralGeomLib.report import SCALLOP_COLOURS, figures, pyplot, save_figure

PIL = pytest.importorskip("PIL.Image")

SCALLOP_NAMES = ["A1", "A2", "A3", "P1", "P2", "P3"]


def colour_ranges(info):
    """{quantity: (lo, hi, unit)} from a PNG's Description lines."""
    out = {}
    for line in info["Description"].splitlines():
        m = re.fullmatch(r"(.+) colour range \((.+)\): (\S+) (\S+)", line)
        if m:
            out[m[1]] = (float(m[3]), float(m[4]), m[2])
    return out


def panel_pixels(pixels, panel, inset=0.06):
    """The pixels inside a panel's box, less a margin (its frame and ticks)."""
    x0, y0, x1, y1 = panel["bbox_px"]
    dx, dy = int(inset * (x1 - x0)), int(inset * (y1 - y0))
    return pixels[y0 + dy:y1 - dy, x0 + dx:x1 - dx]


def near(pixels, colour, tol=30.0):
    """Fraction of pixels within ``tol`` (RGB distance) of a colour ("#rrggbb" or (r, g, b))."""
    rgb = [int(colour[i:i + 2], 16) for i in (1, 3, 5)] if isinstance(colour, str) else colour
    return float(np.mean(np.linalg.norm(pixels - np.asarray(rgb, float), axis=-1) < tol))


def leaflet_grid(leaf, n_omega=301, n_eta=61):
    """(eta, omega) samples over a leaflet between its free edge and annulus (not the
    figures' own grid)."""
    w = np.linspace(*leaf.omega_range, n_omega)
    a = np.linspace(0, 1, n_eta)[:, None]
    e = leaf.free_edge(w) + a * (leaf.annulus(w) - leaf.free_edge(w))
    return e.ravel(), np.broadcast_to(w, e.shape).ravel()


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """A whole-valve phantom's model and its figures."""
    ph = mg.make_phantom(n_omega=160, n_s=24)
    model = mg.analyze(ph.mesh, mg.Settings(K=8, L=16))
    out = tmp_path_factory.mktemp("whole")
    return model, {p.name: p for p in figures(model, out)}


@pytest.fixture(scope="module")
def charts(tmp_path_factory):
    """A closed-valve phantom's leaflets over charts, their model and its figures."""
    from MitralGeomLib.phantom_closed import make_closed_phantom

    ph = make_closed_phantom()
    model = mg.analyze(ph.leaflets, CHART)
    out = tmp_path_factory.mktemp("charts")
    return model, {p.name: p for p in figures(model, out)}


@pytest.fixture(scope="module")
def population(tmp_path_factory):
    """Three phantoms' population (two modes with variance) and its figures."""
    from MitralGeomLib.population import analyze_population, population_figures

    settings = mg.Settings(K=6, L=12)
    models = {f"v{i}": mg.analyze(mg.make_phantom(n_omega=120, n_s=20, seed=i, shape=PhantomShape(
        saddle_eta=saddle, thickness_mean=t)).mesh, settings)
        for i, (saddle, t) in enumerate([(0.08, 0.9), (0.12, 1.1), (0.16, 1.0)])}
    pop = analyze_population(models)
    out = tmp_path_factory.mktemp("population")
    return pop, {p.name: p for p in population_figures(pop, out)}


ALL = [("whole", n) for n in ("deviation_maps.png", "thickness_map.png", "power_spectrum.png",
                              "reconstruction_error.png", "partition.png", "thickness_3d.png", "scallops.png")] + \
      [("charts", n) for n in ("anterior_thickness_map.png", "posterior_thickness_map.png", "thickness_3d.png",
                               "scallops.png")] + [("population", n) for n in ("scree.png", "modes.png")]


@pytest.mark.parametrize(("source", "name"), ALL)
def test_every_figure_states_its_facts_and_shows_something(request, source, name):
    _, paths = request.getfixturevalue(source)
    facts, info, pixels = read_png(paths[name])
    assert pixels.shape[:2] == tuple(facts["size_px"][::-1])
    assert info["Title"] == facts["title"] and facts["title"].strip()
    assert pixels.std() > 10  # a picture, not a blank page
    ranges = colour_ranges(info)
    for panel in facts["panels"]:
        assert panel["title"].strip(), name
        assert panel_pixels(pixels, panel).std() > 5, f"{name}: panel {panel['title']!r} is empty"
        for c in panel["colour"]:
            assert c["vmin"] < c["vmax"], (name, panel["title"])
            if c["colorbar"]:  # every colour bar names its quantity and unit, in the Description too
                assert c["unit"] in ("mm", "dB"), (name, c["label"])
                assert ranges[c["quantity"]] == pytest.approx((c["vmin"], c["vmax"], c["unit"]), rel=1e-5)
        if "zlabel" not in panel and panel["colour"]:  # 2-D maps: their axes are labelled
            assert panel["xlabel"] and panel["ylabel"], name
    assert len(ranges) == sum(c["colorbar"] for p in facts["panels"] for c in p["colour"]) or name in (
        "reconstruction_error.png",)  # measured and model share a quantity (and a range)
    # titles and axis labels clear of the colour bars (their ticks and labels) and inside the image
    width, height = facts["size_px"]
    for panel in facts["panels"]:
        for label, (x0, y0, x1, y1) in panel["label_boxes_px"].items():
            assert x0 >= 0 and y0 >= 0 and x1 <= width and y1 <= height, (name, panel["title"], label)
            for b0, c0, b1, c1 in facts["colour_bar_boxes_px"]:
                assert min(x1, b1) <= max(x0, b0) or min(y1, c1) <= max(y0, c0), (name, panel["title"], label)


def test_facts_catch_a_label_under_a_colour_bar(tmp_path):
    """The label and colour-bar boxes the facts carry find an axis label moved over the
    neighbouring panel's colour bar, and see it clear where the layout put it."""
    plt = pyplot()
    boxes = {}
    for moved in (False, True):
        fig, axes = plt.subplots(1, 2, figsize=(8, 3))  # no layout engine to make room again
        im = axes[0].pcolormesh(np.arange(12.0).reshape(3, 4))
        fig.colorbar(im, ax=axes[0], label="thickness (mm)")
        axes[1].plot([0.0, 1.0])
        axes[1].set_ylabel("height (mm)")
        if moved:  # left by a quarter of its panel: over the colour bar beside it
            axes[1].yaxis.set_label_coords(-0.25, 0.5)
        facts, _, _ = read_png(save_figure(fig, tmp_path / "labels.png"))
        (bar,) = facts["colour_bar_boxes_px"]
        boxes[moved] = facts["panels"][1]["label_boxes_px"]["ylabel"], bar
    (label, bar), (moved_label, moved_bar) = boxes[False], boxes[True]
    assert label[0] > bar[2]  # clear, to the right of the bar's tick labels
    assert moved_label[0] < moved_bar[2] and moved_label[2] > moved_bar[0]  # across it
    assert moved_label[1] < moved_bar[3] and moved_label[3] > moved_bar[1]


def test_facts_catch_colour_limits_of_the_wrong_field(tmp_path):
    """The read-back checks fail on a figure whose colours span another field's range."""
    plt = pyplot()
    a, b = np.linspace(0.5, 1.5, 60).reshape(6, 10), np.linspace(-12.0, -3.0, 60).reshape(6, 10)
    fig, ax = plt.subplots()
    im = ax.pcolormesh(a, cmap="viridis")
    im.set_clim(float(b.min()), float(b.max()))  # the mistake: limits of the heights
    fig.colorbar(im, ax=ax, label="thickness (mm)")
    ax.set_title("wrong")
    facts, info, _ = read_png(save_figure(fig, tmp_path / "wrong.png"))
    c = facts["panels"][0]["colour"][0]
    assert (c["data_min"], c["data_max"]) == pytest.approx((0.5, 1.5))
    assert (c["vmin"], c["vmax"]) == pytest.approx((-12.0, -3.0)) != (c["data_min"], c["data_max"])
    assert colour_ranges(info)["thickness"][:2] == pytest.approx((-12.0, -3.0))


def test_deviation_maps_span_each_sides_field_symmetrically(whole):
    model, paths = whole
    leaf = model.first_leaflet
    facts, info, pixels = read_png(paths["deviation_maps.png"])
    assert [p["title"] for p in facts["panels"]] == [f"{s} deviation from the superquadric (mm)"
                                                     for s in ("atrial", "ventricular")]
    e, w = leaflet_grid(leaf)
    tops = []
    for panel, side in zip(facts["panels"], ("atrial", "ventricular"), strict=True):
        (c,) = panel["colour"]
        top = float(np.abs(getattr(leaf, side).evaluate(e, w)).max())
        tops.append(top)
        # signed deviation on a diverging map: symmetric about zero, +-max|deviation|
        assert c["cmap"] == "RdBu_r" and c["unit"] == "mm" and c["quantity"] == f"{side} deviation"
        assert c["vmin"] == pytest.approx(-c["vmax"])
        assert c["vmax"] == pytest.approx(top, rel=0.02)
        assert max(abs(c["data_min"]), abs(c["data_max"])) == pytest.approx(c["vmax"])
    assert abs(tops[0] - tops[1]) > 0.05 * max(tops)  # the two sides' ranges tell them apart
    # the phantom's atrial side lies inside the superquadric, its ventricular side outside:
    # blue and red halves of the one diverging map
    blue, red = (33, 102, 172), (178, 24, 43)
    left, right = (panel_pixels(pixels, p) for p in facts["panels"])
    assert near(left, blue, 60) > 0.05 > near(left, red, 60)
    assert near(right, red, 60) > 0.05 > near(right, blue, 60)


def test_thickness_map_spans_the_thickness(whole):
    from MitralGeomLib.reconstruct import thickness

    model, paths = whole
    leaf, sq = model.first_leaflet, model.superquadric
    facts, info, _ = read_png(paths["thickness_map.png"])
    (panel,) = facts["panels"]
    (c,) = panel["colour"]
    e, w = leaflet_grid(leaf)
    t = thickness(sq, leaf.atrial, leaf.ventricular, e, w)
    assert c["cmap"] == "viridis" and c["unit"] == "mm" and c["quantity"] == "thickness"
    assert (c["vmin"], c["vmax"]) == pytest.approx((t.min(), t.max()), rel=0.02)
    # the Description line carries six significant figures (`report.save_figure`)
    assert colour_ranges(info)["thickness"][:2] == pytest.approx((c["vmin"], c["vmax"]), rel=1e-5)
    # the medial surface's own thickness has the same range
    med = model.surfaces()["medial"].point_data["thickness"]
    assert (c["vmin"], c["vmax"]) == pytest.approx((med.min(), med.max()), abs=0.03)


def test_power_spectra_show_every_mode_of_each_side(whole):
    model, paths = whole
    leaf = model.first_leaflet
    facts, _, _ = read_png(paths["power_spectrum.png"])
    assert len(facts["panels"]) == 2
    for panel, side in zip(facts["panels"], ("atrial", "ventricular"), strict=True):
        f = getattr(leaf, side)
        k, l = f.mode_numbers()
        assert panel["title"] == f"{side} power spectrum (dB)\n{f.nonzeros()} of {f.coefficients.size} nonzero"
        assert panel["xlim"] == pytest.approx([l[0] - 0.5, l[-1] + 0.5])
        assert panel["ylim"] == pytest.approx([k[0] - 0.5, k[-1] + 0.5])
        (c,) = panel["colour"]
        assert c["unit"] == "dB" and (c["vmin"], c["vmax"]) == (-100.0, 0.0)
        assert c["data_max"] == 0.0 and c["data_min"] >= -100.0  # relative to the largest coefficient


def test_reconstruction_error_panels_against_the_samples(whole):
    from MitralGeomLib.spectral import deviation_samples

    model, paths = whole
    leaf, sq = model.first_leaflet, model.superquadric
    part = leaf.partition
    facts, _, _ = read_png(paths["reconstruction_error.png"])
    panels = facts["panels"]
    assert len(panels) == 6
    e_grid, w_grid = leaflet_grid(leaf)
    for row, (side, (mesh, _)) in enumerate((("atrial", part.atrial), ("ventricular", part.ventricular))):
        f = getattr(leaf, side)
        smp = deviation_samples(mesh, sq, part.rim_curves, model.settings.rim_band_mm)
        measured, fitted, error = panels[3 * row: 3 * row + 3]
        (cm,), (cf,), (ce,) = measured["colour"], fitted["colour"], error["colour"]
        # the measured samples span about the field's range; measured and model on its symmetric scale
        top = float(np.abs(f.evaluate(e_grid, w_grid)).max())
        assert cm["vmax"] == pytest.approx(top, rel=0.05) and cm["vmin"] == pytest.approx(-cm["vmax"])
        assert max(-cm["data_min"], cm["data_max"]) == pytest.approx(cm["vmax"])
        assert np.abs(smp.deviation).max() == pytest.approx(cm["vmax"], rel=0.02)
        assert (cf["vmin"], cf["vmax"]) == (cm["vmin"], cm["vmax"])
        assert measured["title"] == f"{side}: measured deviation (mm)"
        # the residual: its own symmetric scale, far below the deviation; its RMS in the title
        assert ce["vmin"] == pytest.approx(-ce["vmax"]) and ce["cmap"] == "PuOr"
        assert max(-ce["data_min"], ce["data_max"]) == pytest.approx(ce["vmax"])
        assert ce["vmax"] < 0.05 * cm["vmax"]
        rms = float(re.search(r"RMS (\S+)$", error["title"])[1])
        assert 0 < rms < 0.01 and rms <= ce["vmax"]
        assert error["title"].startswith(f"{side}: model - measured (mm)")


def test_partition_shows_both_sides_in_both_views(whole):
    _, paths = whole
    facts, _, pixels = read_png(paths["partition.png"])
    assert [p["title"] for p in facts["panels"]] == ["partition (side view), superquadric wireframe",
                                                     "partition (from the atrium), superquadric wireframe"]
    assert facts["panels"][1]["legend"] == ["atrial", "ventricular"]
    for panel in facts["panels"]:
        px = panel_pixels(pixels, panel)
        # tab:red and tab:blue points (the atrial side lies mostly behind the other in the side view)
        assert near(px, (214, 39, 40), 60) > 0.003 and near(px, (31, 119, 180), 60) > 0.003


@pytest.mark.parametrize("source", ["whole", "charts"])
def test_thickness_3d_spans_the_medial_thickness(request, source):
    model, paths = request.getfixturevalue(source)
    facts, info, _ = read_png(paths["thickness_3d.png"])
    (panel,) = facts["panels"]
    (c,) = panel["colour"]
    med = model.surfaces()["medial"]
    per_face = med.point_data["thickness"][med.faces].mean(axis=1)
    z = med.points[:, 2]
    # the colours span the thickness (mm), not the surface's heights (plotted first)
    assert (c["vmin"], c["vmax"]) == pytest.approx((per_face.min(), per_face.max()), rel=1e-5)
    assert (c["data_min"], c["data_max"]) == pytest.approx((per_face.min(), per_face.max()), rel=1e-5)
    assert abs(c["vmax"] - c["vmin"] - np.ptp(z)) > 1.0
    assert colour_ranges(info)["thickness"] == pytest.approx((per_face.min(), per_face.max(), "mm"), rel=1e-5)
    assert panel["zlabel"] == "z (mm, to the atrium)" and panel["xlabel"] == "x (mm)"


@pytest.mark.parametrize("source", ["whole", "charts"])
def test_scallop_map_shows_the_six_scallops(request, source):
    from MitralGeomLib.valve_measures import scallop_split

    model, paths = request.getfixturevalue(source)
    facts, _, pixels = read_png(paths["scallops.png"])
    (panel,) = facts["panels"]
    labels = [t for t in panel["texts"] if t in SCALLOP_NAMES]
    assert sorted(labels) == SCALLOP_NAMES  # each once
    assert {"AL", "PM", "A", "P"} <= set(panel["texts"]) and panel["legend"] == ["annulus"]
    for colour in SCALLOP_COLOURS:  # every scallop painted
        assert near(pixels, colour, 12) > 0.01, colour
    how = scallop_split(model)[1]
    assert ("indentations" in facts["title"]) == (how == "indentations")
    assert panel["xlabel"] == "valve frame x (mm)"


@pytest.mark.parametrize("name", ["anterior", "posterior"])
def test_chart_thickness_maps(charts, name):
    model, paths = charts
    leaf = model.leaflets[name]
    facts, info, _ = read_png(paths[f"{name}_thickness_map.png"])
    thick_panel, spec_panel = facts["panels"]
    s, t = np.meshgrid(np.linspace(0, 1, 97), np.linspace(0, 1, 193), indexing="ij")
    _, _, thick = leaf.mid_sheet(s.ravel(), t.ravel())
    (c,) = thick_panel["colour"]
    assert thick_panel["title"] == f"{name}: thickness over its chart (mm)"
    assert c["quantity"] == "thickness" and c["unit"] == "mm"
    assert (c["vmin"], c["vmax"]) == pytest.approx((thick.min(), thick.max()), rel=0.01)
    assert 0.3 < c["vmin"] < c["vmax"] < 3.0  # mm, a leaflet's thickness (not its coordinates)
    f = leaf.log_thickness.cosine
    k, l = f.mode_numbers()
    (c,) = spec_panel["colour"]
    assert c["unit"] == "dB" and (c["vmin"], c["vmax"]) == (-100.0, 0.0) and c["data_max"] == 0.0
    assert spec_panel["title"].endswith(f"{f.nonzeros()} of {f.coefficients.size} nonzero")
    assert spec_panel["xlim"] == pytest.approx([l[0] - 0.5, l[-1] + 0.5])
    assert spec_panel["ylim"] == pytest.approx([k[0] - 0.5, k[-1] + 0.5])


def test_scree_states_the_explained_variance(population):
    pop, paths = population
    facts, info, _ = read_png(paths["scree.png"])
    (panel,) = facts["panels"]
    assert panel["ylabel"] == "explained variance (%)" and panel["legend"] == ["cumulative", "mode"]
    assert facts["title"] == "modes of variation (3 valves)"
    line = next(x for x in info["Description"].splitlines() if x.startswith("explained variance by mode (%): "))
    values = np.array(line.split(":")[1].split(), float)
    assert values == pytest.approx(100 * pop.explained_variance_ratio, abs=1e-4)
    assert values.sum() == pytest.approx(100.0) and values[0] > values[1] > 1.0
    assert panel["xlim"][1] > len(values)  # every mode's bar in view


def test_modes_figure_one_thickness_scale_over_modes_with_variance(population):
    pop, paths = population
    facts, info, _ = read_png(paths["modes.png"])
    n_show = int(np.count_nonzero(pop.explained_variance_ratio > 1e-9))
    assert n_show == 2  # three valves: two modes; the third has no variance and is not drawn
    panels = facts["panels"]
    assert [p["title"] for p in panels] == [f"mode {i + 1}, {k:+d} SD" for i in range(n_show) for k in (-2, 0, 2)]
    scales = [c for p in panels for c in p["colour"]]
    assert len(scales) == 3 * n_show and sum(c["colorbar"] for c in scales) == 1
    lo, hi = colour_ranges(info)["thickness"][:2]
    # one scale, spanning the thickness over all panels (not the heights)
    assert all((c["vmin"], c["vmax"]) == pytest.approx((lo, hi), rel=1e-5) for c in scales)
    assert lo == pytest.approx(min(c["data_min"] for c in scales), rel=1e-5)
    assert hi == pytest.approx(max(c["data_max"] for c in scales), rel=1e-5)
    med = pop.mean.surfaces()["medial"]
    mean_faces = med.point_data["thickness"][med.faces].mean(axis=1)
    for p in panels[1::3]:  # the +0 SD panels: the mean valve
        (c,) = p["colour"]
        assert (c["data_min"], c["data_max"]) == pytest.approx((mean_faces.min(), mean_faces.max()), rel=1e-5)
    assert 0.2 < lo < hi < 3.0
