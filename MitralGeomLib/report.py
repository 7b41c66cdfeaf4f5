"""Figures and the one-page HTML report of an analysed valve (matplotlib, off-screen).

matplotlib is optional for the library (Slicer shows the same things as nodes); it is
imported here, when a report is asked for.

Every figure carries its key facts in its PNG metadata (`save_figure`), so that what it
shows can be checked by reading the file back: ``Title`` (the figure's title, else its
panels' titles), ``Description`` (a line ``<quantity> colour range (<unit>): <lo> <hi>`` a
colour bar, then any notes of the figure's own) and ``MitralGeom facts`` (JSON: per panel
its title, axis labels and limits, pixel box and those of its title and labels, texts,
legend and colour scales with their limits, data range, colour map and unit; the colour
bars' pixel boxes). Colour scales: thickness spans the field's range;
signed quantities (deviations from the superquadric, model - measured) on a diverging map
span a range symmetric about zero, +-max|value|, so that white is zero; spectra span
-100 to 0 dB (relative to the largest coefficient).
"""

from __future__ import annotations

import html
import json
import re
from pathlib import Path

import numpy as np

#: PNG text key of a figure's facts (JSON, `figure_facts`).
FACTS_KEY = "MitralGeom facts"


def _colour_scale(m, bar) -> dict:
    label = "" if bar is None else (bar.ax.get_ylabel() if bar.orientation == "vertical" else bar.ax.get_xlabel())
    match = re.fullmatch(r"(.*?)\s*\(([^()]*)\)", label)
    data = np.ma.masked_invalid(np.ma.asarray(m.get_array(), dtype=float))
    lo, hi = m.get_clim()
    return {"label": label, "quantity": match[1] if match else label, "unit": match[2] if match else None,
            "vmin": float(lo), "vmax": float(hi), "data_min": float(data.min()) if data.count() else None,
            "data_max": float(data.max()) if data.count() else None, "cmap": m.get_cmap().name,
            "colorbar": bar is not None}


def figure_facts(fig, dpi: float) -> dict:
    """What a drawn figure shows: per panel (axes other than colour bars) its title, axis
    labels and limits, its box in the image's pixels (left, top, right, bottom), the boxes
    of its title and axis labels, its texts, legend entries and colour scales (`report`
    module notes); the figure's title; the boxes of its colour bars with their ticks and
    labels."""
    from matplotlib.cm import ScalarMappable

    bars = {}
    for ax in fig.axes:
        for m in (*ax.collections, *ax.images):
            if isinstance(m, ScalarMappable) and getattr(m, "colorbar", None) is not None:
                bars[m.colorbar.ax] = m.colorbar
    width, height = fig.get_size_inches() * dpi
    renderer = fig.canvas.get_renderer()

    def pixel_box(f) -> list[int]:
        """A box in figure fractions in the saved image's pixels (left, top, right, bottom)."""
        return [round(f.x0 * width), round((1 - f.y1) * height), round(f.x1 * width), round((1 - f.y0) * height)]

    def drawn_box(bbox) -> list[int]:
        # via figure fractions: the boxes were drawn at the saved dpi, not the figure's own
        return pixel_box(bbox.transformed(fig.transFigure.inverted()))

    panels = []
    for ax in fig.axes:
        if ax in bars:
            continue
        labels = {"title": ax.title, "xlabel": ax.xaxis.label, "ylabel": ax.yaxis.label}
        if hasattr(ax, "zaxis"):
            labels["zlabel"] = ax.zaxis.label
        legend = ax.get_legend()
        panel = {"title": ax.get_title(), "xlabel": ax.get_xlabel(), "ylabel": ax.get_ylabel(),
                 "xlim": [float(v) for v in ax.get_xlim()], "ylim": [float(v) for v in ax.get_ylim()],
                 "bbox_px": pixel_box(ax.get_position()),
                 "label_boxes_px": {k: drawn_box(t.get_window_extent(renderer)) for k, t in labels.items()
                                    if t.get_visible() and t.get_text()},
                 "texts": [t.get_text() for t in ax.texts],
                 "legend": [t.get_text() for t in legend.get_texts()] if legend is not None else [],
                 "colour": [_colour_scale(m, getattr(m, "colorbar", None)) for m in (*ax.collections, *ax.images)
                            if isinstance(m, ScalarMappable) and m.get_array() is not None]}
        if "zlabel" in labels:
            panel["zlabel"] = labels["zlabel"].get_text()
        panels.append(panel)
    sup = getattr(fig, "_suptitle", None)
    colour_bars = [drawn_box(bar.ax.get_tightbbox(renderer)) for bar in bars.values()]
    title = sup.get_text() if sup is not None and sup.get_text() else " | ".join(p["title"] for p in panels if p["title"])
    return {"title": title, "size_px": [round(width), round(height)], "panels": panels,
            "colour_bar_boxes_px": colour_bars}


def save_figure(fig, path: Path, dpi: int = 110, description: str | None = None) -> Path:
    """Write a figure to ``path`` (PNG) with its facts in its metadata (module notes):
    ``Title``, ``Description`` (its colour ranges, then ``description``) and the JSON
    `FACTS_KEY`; close it."""
    import io

    from PIL import Image
    from PIL.PngImagePlugin import PngInfo

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)  # draws: the layout's positions are final
    facts = figure_facts(fig, dpi)
    pyplot().close(fig)
    lines = [f"{c['quantity']} colour range ({c['unit']}): {c['vmin']:.6g} {c['vmax']:.6g}"
             for p in facts["panels"] for c in p["colour"] if c["colorbar"]]
    if description:
        lines.append(description)
        facts["notes"] = description
    info = PngInfo()
    info.add_text("Title", facts["title"])
    info.add_text("Description", "\n".join(lines))
    info.add_text("Software", "MitralGeomLib (matplotlib)")
    info.add_text(FACTS_KEY, json.dumps(facts))
    buffer.seek(0)
    with Image.open(buffer) as image:
        image.save(path, pnginfo=info, dpi=(dpi, dpi))
    return path


def pyplot():
    """matplotlib.pyplot on the Agg backend (figures are written to files, no screen)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _limits(values, symmetric: bool) -> tuple[float, float]:
    """Colour limits of values (NaN ignored): their range, or +-max|value| (signed values
    on a diverging map, white at zero)."""
    if symmetric:
        top = float(np.nanmax(np.abs(values)))
        return -top, top
    return float(np.nanmin(values)), float(np.nanmax(values))


def _field_map(ax, field_, leaf, title, cmap="RdBu_r", values=None, symmetric=True):
    """A field over a leaflet's (omega, eta) domain, masked outside its rims; colour limits
    by `_limits` over the domain."""
    lo, hi = leaf.omega_range
    w = np.linspace(lo, hi, 361)
    eta_min = float(min(leaf.free_edge(w).min(), leaf.annulus(w).min())) - 0.05
    eta_max = float(max(leaf.free_edge(w).max(), leaf.annulus(w).max())) + 0.05
    e = np.linspace(eta_min, eta_max, 181)
    E, W = np.meshgrid(e, w, indexing="ij")
    F = field_.evaluate(E, W) if values is None else values(E, W)
    inside = (E <= leaf.annulus(W)) & (E >= leaf.free_edge(W))
    F = np.where(inside, F, np.nan)
    lo, hi = _limits(F, symmetric)
    im = ax.pcolormesh(W, E, F, shading="auto", cmap=cmap, vmin=lo, vmax=hi)
    ax.plot(w, leaf.annulus(w), "k-", lw=1, label="annulus")
    ax.plot(w, leaf.free_edge(w), "k--", lw=1, label="free edge")
    ax.set_xlabel("omega (rad)")
    ax.set_ylabel("eta (rad)")
    ax.set_title(title)
    return im


def _chart_figures(plt, leaf, directory: Path, tag: str) -> list[Path]:
    """Thickness over a leaflet's chart, and its spectrum (leaflets modelled over charts)."""
    g_s, g_t = np.linspace(0, 1, 121), np.linspace(0, 1, 241)
    S, T = np.meshgrid(g_s, g_t, indexing="ij")
    _, _, thick = leaf.mid_sheet(S.ravel(), T.ravel())
    thick = thick.reshape(S.shape)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), constrained_layout=True)
    im = axes[0].pcolormesh(T, S, thick, shading="auto", cmap="viridis", vmin=float(thick.min()),
                            vmax=float(thick.max()))
    axes[0].invert_yaxis()
    axes[0].set_xlabel("t (commissure to commissure)")
    axes[0].set_ylabel("s (annulus 0 to free edge 1)")
    axes[0].set_title(f"{leaf.name}: thickness over its chart (mm)")
    fig.colorbar(im, ax=axes[0], label="thickness (mm)")
    f = leaf.log_thickness.cosine
    k, l = f.mode_numbers()
    im = axes[1].imshow(f.power_spectrum(-100), origin="lower", aspect="auto", cmap="magma",
                        extent=[l[0] - 0.5, l[-1] + 0.5, k[0] - 0.5, k[-1] + 0.5], vmin=-100, vmax=0)
    axes[1].set_xlabel("l (order across, t)")
    axes[1].set_ylabel("k (order along, s)")
    axes[1].set_title(f"{leaf.name}: log-thickness cosine spectrum (dB)\n{f.nonzeros()} of {f.coefficients.size} nonzero")
    fig.colorbar(im, ax=axes[1], label="power (dB)")
    return [save_figure(fig, directory / f"{tag}thickness_map.png")]


#: Scallop colours (A1-A3 blues, P1-P3 oranges), by label 0-5.
SCALLOP_COLOURS = ("#9ecae1", "#3182bd", "#08519c", "#fdae6b", "#e6550d", "#a63603")


def scallop_figure(plt, model, directory: Path) -> Path | None:
    """The medial surface seen from the atrium, each triangle in its Carpentier scallop's
    colour, labelled A1-A3 / P1-P3 (`scallops`); None where scallops do not apply."""
    from matplotlib.collections import PolyCollection

    from .scallops import SCALLOPS
    from .valve_measures import ring_frame_landmarks, scallop_array, scallop_split

    surf = model.surfaces()
    names = list(model.leaflets)
    parts = [(None, surf["medial"])] if len(names) == 1 else [(n, surf[f"{n}/medial"]) for n in names]
    labelled = []
    for name, mesh in parts:
        lab = scallop_array(model, mesh, name, surf)
        if lab is None:
            return None
        labelled.append((mesh, lab))
    ring, frame, marks = ring_frame_landmarks(model)
    (_, (f1, f2)), how = scallop_split(model, surf)
    centre = np.asarray(ring, float).mean(axis=0)
    # seen from the atrium: x to the right, y (anterior) up
    to2d = lambda p: np.stack([(p - centre) @ frame[:, 0], (p - centre) @ frame[:, 1]], -1)  # noqa: E731
    fig, ax = plt.subplots(figsize=(6.5, 6), constrained_layout=True)
    for mesh, lab in labelled:
        face_lab = np.array([np.bincount(r[r >= 0], minlength=6).argmax() if (r >= 0).any() else -1
                             for r in lab[mesh.faces]])
        xy = to2d(mesh.points)[mesh.faces]
        keep = face_lab >= 0
        colours = np.array(SCALLOP_COLOURS)[face_lab[keep]]
        ax.add_collection(PolyCollection(xy[keep], facecolors=colours, edgecolors="none"))
        pts = to2d(mesh.points)
        for k in np.unique(lab[lab >= 0]):
            c = pts[lab == k].mean(axis=0)
            ax.text(*c, SCALLOPS[k], ha="center", va="center", fontsize=12, weight="bold",
                    bbox={"facecolor": "white", "alpha": 0.7, "edgecolor": "none", "pad": 1})
    r2 = to2d(np.vstack([ring, ring[:1]]))
    ax.plot(*r2.T, "k-", lw=1.2, label="annulus")
    for key, p in marks.items():
        q = to2d(np.asarray(p)[None])[0]
        ax.plot(*q, "ko", ms=4)
        ax.annotate(key, q, textcoords="offset points", xytext=(6, 6), fontsize=9)
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("valve frame x (mm)")
    ax.set_ylabel("valve frame y (mm), anterior up")
    split = (f"split at the posterior indentations ({f1:.2f} and {f2:.2f} of the arc from AL)" if how == "indentations"
             else "split in thirds of angle about the valve axis")
    ax.set_title(f"Carpentier scallops seen from the atrium\n({split})")
    ax.legend(loc="lower right", fontsize=8)
    return save_figure(fig, directory / "scallops.png")


def coaptation_figure(plt, model, directory: Path) -> Path | None:
    """Two leaflets given apart (`valve_measures.valve_coaptation`): seen from the atrium
    and from the side (along the valve frame's y), the leaflets, the annulus and the
    coaptation's base and margin lines with the notch the tenting height is measured at;
    where the leaflets do not touch, their closest approach. None for other valves."""
    from matplotlib.collections import PolyCollection
    from scipy.spatial import cKDTree

    from .valve_measures import ring_frame_landmarks, valve_coaptation

    names = list(model.leaflets)
    ring, frame, _ = ring_frame_landmarks(model)
    coapt, lines = valve_coaptation(model)  # the table's own, found once per model
    if not coapt or frame is None:
        return None
    surf = model.surfaces()
    centre = np.asarray(ring, float).mean(axis=0)
    local = lambda p: (np.asarray(p, float) - centre) @ frame  # noqa: E731  (x, y, z in the valve frame)
    fig, (plan, side) = plt.subplots(1, 2, figsize=(12, 5.5), constrained_layout=True)
    for name, grey in zip(names, ("0.78", "0.6"), strict=True):
        m = surf[f"{name}/atrial"]
        plan.add_collection(PolyCollection(local(m.points)[:, :2][m.faces], facecolors=grey, edgecolors="none",
                                           label=f"{name} (atrial side)"))
        edge = local(model.leaflets[name].free_edge_curve)
        side.plot(edge[:, 0], edge[:, 2], "-", color=grey, lw=1.5, label=f"{name} free edge")
    r = local(np.vstack([ring, ring[:1]]))
    plan.plot(r[:, 0], r[:, 1], "k-", lw=1.2, label="annulus")
    side.plot(r[:, 0], r[:, 2], "k.", ms=2, label="annulus")
    pre = f"Coaptation {names[0]} - {names[1]}"
    if tuple(names) in lines:
        got = lines[tuple(names)]
        notch = local(got.notch)
        for ax, j in ((plan, 1), (side, 2)):
            # each run on its own: the lines break where the contact does
            for runs, style, label in ((got.base_runs, "r-", "coaptation base line"),
                                       (got.margin_runs, "b-", "coaptation margin line")):
                for k, run in enumerate(runs):
                    run = local(run)
                    ax.plot(run[:, 0], run[:, j], style, lw=1.5, label=None if k else label)
        if len(notch):
            deep = notch[np.argmin(notch[:, 2])]
            for ax, j in ((plan, 1), (side, 2)):
                ax.plot(deep[0], deep[j], "kv", ms=7, label="notch (tenting height)")
        # the heights as good as the base line, for the model's own error
        within = coapt.get(f"{pre} height uncertainty")
        known = within is not None and np.isfinite(within)
        area_within = coapt.get(f"{pre} area uncertainty", np.nan)
        title = (f"coaptation: base line {coapt[f'{pre} base line length']:.1f} mm "
                 f"({coapt[f'{pre} base line extrapolated length']:.1f} carried on to the commissures),\n"
                 f"mean height {coapt[f'{pre} height (mean)']:.2f} mm"
                 f"{f' (heights to ±{within:.2f} mm)' if known else ''}, "
                 f"area {coapt[f'{pre} area (3D)']:.1f} mm^2"
                 f"{f' (±{area_within:.0f} mm^2)' if known else ''}")
    else:
        sides = [np.vstack([surf[f"{n}/atrial"].points, surf[f"{n}/ventricular"].points]) for n in names]
        d, i = cKDTree(sides[1]).query(sides[0])
        k = int(np.argmin(d))
        ends = local(np.stack([sides[0][k], sides[1][i[k]]]))
        for ax, j in ((plan, 1), (side, 2)):
            ax.plot(ends[:, 0], ends[:, j], "m-o", ms=4, label="closest approach")
        title = (f"the leaflets do not touch: {coapt[f'{pre} leaflet distance (min)']:.2f} mm apart at the closest "
                 f"(contact tolerance {coapt['Coaptation contact tolerance']:.2f} mm)")
    plan.set_aspect("equal")
    plan.autoscale_view()
    plan.set(xlabel="valve frame x (mm)", ylabel="valve frame y (mm), anterior up", title="seen from the atrium")
    side.set_aspect("equal")
    side.set(xlabel="valve frame x (mm)", ylabel="valve frame z (mm), to the atrium", title="seen from the side (along y)")
    plan.legend(loc="lower right", fontsize=7)
    side.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
    fig.suptitle(title)
    return save_figure(fig, directory / "coaptation.png")


def figures(model, directory) -> list[Path]:
    """Write the report's PNG figures in ``directory`` (made if missing); returns their paths."""
    plt = pyplot()
    from .reconstruct import thickness

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    sq = model.superquadric
    from .leaflets import ChartLeaflet

    for name, leaf in model.leaflets.items():
        tag = "" if len(model.leaflets) == 1 else f"{name}_"
        if isinstance(leaf, ChartLeaflet):
            out += _chart_figures(plt, leaf, directory, tag)
            continue
        # deviation maps
        fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
        for ax, (side, f) in zip(axes, (("atrial", leaf.atrial), ("ventricular", leaf.ventricular)), strict=True):
            im = _field_map(ax, f, leaf, f"{side} deviation from the superquadric (mm)")
            fig.colorbar(im, ax=ax, label=f"{side} deviation (mm)")
        axes[0].legend(loc="lower right", fontsize=8)
        out.append(save_figure(fig, directory / f"{tag}deviation_maps.png"))
        # thickness map
        fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
        im = _field_map(ax, None, leaf, "thickness (mm)", cmap="viridis", symmetric=False,
                        values=lambda E, W, leaf=leaf: thickness(sq, leaf.atrial, leaf.ventricular, E.ravel(),
                                                                 W.ravel()).reshape(E.shape))
        fig.colorbar(im, ax=ax, label="thickness (mm)")
        out.append(save_figure(fig, directory / f"{tag}thickness_map.png"))
        # power spectra
        fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
        for ax, (side, f) in zip(axes, (("atrial", leaf.atrial), ("ventricular", leaf.ventricular)), strict=True):
            k, l = f.mode_numbers()
            im = ax.imshow(f.power_spectrum(-100), origin="lower", aspect="auto", cmap="magma",
                           extent=[l[0] - 0.5, l[-1] + 0.5, k[0] - 0.5, k[-1] + 0.5], vmin=-100, vmax=0)
            ax.set_xlabel("l (omega order)")
            ax.set_ylabel("k (u = 2 eta order)")
            nz = f.nonzeros()
            ax.set_title(f"{side} power spectrum (dB)\n{nz} of {f.coefficients.size} nonzero")
            fig.colorbar(im, ax=ax, label=f"{side} power (dB)")
        out.append(save_figure(fig, directory / f"{tag}power_spectrum.png"))
        # samples, their reconstruction and its error (the figures of the source thesis, docs/method.md)
        part = leaf.partition
        if part is not None and part.kind != "single-sheet":
            from .spectral import deviation_samples

            fig, axes = plt.subplots(2, 3, figsize=(15, 7), constrained_layout=True)
            rims = part.rim_curves
            for row, (side, f, (side_mesh, _)) in enumerate((("atrial", leaf.atrial, part.atrial),
                                                            ("ventricular", leaf.ventricular, part.ventricular))):
                smp = deviation_samples(side_mesh, sq, rims, model.settings.rim_band_mm)
                step = max(1, len(smp.eta) // 20000)
                e, w_, d = smp.eta[::step], smp.omega[::step], smp.deviation[::step]
                fit_vals = f.evaluate(e, w_)
                # measured and model on one scale, symmetric about zero as the deviation maps
                lim = _limits(d, symmetric=True)
                for col, (vals, title, label, cmap, clim) in enumerate((
                        (d, f"{side}: measured deviation (mm)", f"{side} deviation (mm)", "RdBu_r", lim),
                        (fit_vals, f"{side}: spectral model (mm)", f"{side} deviation (mm)", "RdBu_r", lim),
                        (fit_vals - d, f"{side}: model - measured (mm)", f"{side} model - measured (mm)", "PuOr",
                         _limits(fit_vals - d, symmetric=True)))):
                    ax = axes[row, col]
                    sc = ax.scatter(w_, e, c=vals, s=1, cmap=cmap, vmin=clim[0], vmax=clim[1])
                    ww = np.linspace(*leaf.omega_range, 361)
                    ax.plot(ww, leaf.annulus(ww), "k-", lw=0.8)
                    ax.plot(ww, leaf.free_edge(ww), "k--", lw=0.8)
                    ax.set_title(title)
                    ax.set_xlabel("omega (rad)")
                    ax.set_ylabel("eta (rad)")
                    fig.colorbar(sc, ax=ax, label=label)
                rms = float(np.sqrt(np.average((fit_vals - d) ** 2, weights=smp.weight[::step])))
                axes[row, 2].set_title(f"{side}: model - measured (mm), RMS {rms:.4f}")
            out.append(save_figure(fig, directory / f"{tag}reconstruction_error.png", 100))
        # partition and fit overlay (when the partition is at hand)
        if part is not None:
            fig = plt.figure(figsize=(11, 5), constrained_layout=True)
            for i, (title, view) in enumerate((("partition (side view)", (10, -60)), ("partition (from the atrium)", (90, -90)))):
                ax = fig.add_subplot(1, 2, i + 1, projection="3d")
                for side_name, colour in (("atrial", "tab:red"), ("ventricular", "tab:blue")):
                    m = part.atrial[0] if side_name == "atrial" else part.ventricular[0]
                    local = sq.to_local(m.points[:: max(1, m.n_points // 4000)])
                    ax.scatter(*local.T, s=0.5, c=colour, label=side_name)
                for curve, style in ((part.annulus, "k-"), (part.free_edge, "k--")):
                    c = sq.to_local(curve)
                    ax.plot(*c.T, style, lw=1.5)
                band = sq.surface((float(leaf.free_edge(np.linspace(-3, 3, 50)).min()),
                                   float(leaf.annulus(np.linspace(-3, 3, 50)).max())), n_eta=12, n_omega=48)
                bl = sq.to_local(band.points).reshape(12, 48, 3)
                bl = np.concatenate([bl, bl[:, :1]], axis=1)  # the band is periodic: close its seam
                ax.plot_wireframe(bl[..., 0], bl[..., 1], bl[..., 2], color="0.6", lw=0.3)
                ax.view_init(*view)
                ax.set_title(title + ", superquadric wireframe")
                ax.set_axis_off()
            ax.legend(loc="upper right", markerscale=10)
            out.append(save_figure(fig, directory / f"{tag}partition.png"))
    # thickness on the 3-D medial surface, in the valve frame
    med = model.surfaces()["medial"]
    fig = plt.figure(figsize=(6, 5), constrained_layout=True)
    ax = fig.add_subplot(projection="3d")
    charts = [l for l in model.leaflets.values() if isinstance(l, ChartLeaflet)]
    local = charts[0].axes.to_local(med.points) if charts else sq.to_local(med.points)
    tri = ax.plot_trisurf(local[:, 0], local[:, 1], local[:, 2], triangles=med.faces, cmap="viridis",
                          linewidth=0, antialiased=False)
    per_face = med.point_data["thickness"][med.faces].mean(axis=1)
    tri.set_array(per_face)
    tri.set_clim(float(per_face.min()), float(per_face.max()))  # else the limits stay those of the heights
    # padded: the 3-D axes' z label lies outside the box the layout makes room for
    fig.colorbar(tri, ax=ax, shrink=0.7, pad=0.1, label="thickness (mm)")
    ax.view_init(35, -60)
    ax.set(xlabel="x (mm)", ylabel="y (mm)", zlabel="z (mm, to the atrium)")
    ax.set_title("medial surface, thickness (valve frame)")
    # the colour range is in the file itself (Description), to be checked against the field
    out.append(save_figure(fig, directory / "thickness_3d.png"))
    for p in (scallop_figure(plt, model, directory), coaptation_figure(plt, model, directory)):
        if p is not None:
            out.append(p)
    return out


def coaptation_notes(meas: dict) -> list[str]:
    """The report's sentences on each leaflet pair's coaptation rows (``meas``, the table):
    leaflets that do not touch, and heights whose stated uncertainty is as large as their
    mean (the base line may lie that far off: the heights are not resolved) or not known."""
    notes = []
    for key, value in meas.items():
        if not key.startswith("Coaptation "):
            continue
        if key.endswith(" leaflet distance (min)"):
            pre = key.removesuffix(" leaflet distance (min)")
            if f"{pre} area (3D)" not in meas:
                notes.append(f"{pre[len('Coaptation '):]}: the leaflets do not touch. They come {value:.2f} mm close "
                             f"at the closest, more than the contact tolerance "
                             f"({meas['Coaptation contact tolerance']:.2f} mm), so no coaptation is reported: an "
                             "open or partly open valve, or a segmentation that leaves a gap between touching "
                             "leaflets (then close it).")
        elif key.endswith(" height uncertainty"):
            pre = key.removesuffix(" height uncertainty")
            mean = meas[f"{pre} height (mean)"]
            if not np.isfinite(value):
                notes.append(f"{pre[len('Coaptation '):]}: how far the coaptation heights may be off is not known: "
                             "no column's parting from the neighbour could be followed (nothing says how fast the "
                             "gap opens above the base line). Read them with care.")
            elif value >= mean:
                notes.append(f"{pre[len('Coaptation '):]}: the coaptation heights and area are not resolved. "
                             f"Their base line may lie {value:.2f} mm off for the model's own error (the leaflets "
                             "part at a grazing angle, so hundredths of a millimetre in the sides move it by "
                             f"tenths), as much as the mean height ({mean:.2f} mm) itself. A finer, less noisy "
                             "surface narrows it.")
    return notes


def write_report(model, directory) -> list[Path]:
    """report.json, the figures and report.html in ``directory`` (made if missing)."""
    directory = Path(directory)
    pngs = figures(model, directory)
    meas = model.measurements()
    doc = {"measurements": {k: {"value": v, "unit": model.units(k)} for k, v in meas.items()},
           "superquadric": model.superquadric.parameters(), "fit_report": model.fit_report.as_dict(),
           "fields": {n: {s: (getattr(l, s).report.as_dict() if getattr(l, s).report else None)
                          for s in ("atrial", "ventricular")} for n, l in model.leaflets.items() if hasattr(l, "atrial")},
           "quality": model.quality, "warnings": model.warnings,
           "stages": model.stage_reports}
    from .model import jsonable

    (directory / "report.json").write_text(json.dumps(jsonable(doc), indent=2), encoding="utf-8")
    rows = "\n".join(f"<tr><td>{html.escape(k)}</td><td>{v:.4g}</td><td>{html.escape(model.units(k))}</td></tr>"
                     for k, v in meas.items())
    sqp = model.superquadric.parameters()
    sq_rows = "\n".join(f"<tr><td>{k}</td><td>{sqp[k]:.5g}</td></tr>" for k in ("a1", "a2", "a3", "e1", "e2", "theta", "x0", "y0", "z0"))
    imgs = "\n".join(f'<figure><img src="{p.name}" alt="{p.stem}"><figcaption>{p.stem.replace("_", " ")}</figcaption></figure>' for p in pngs)
    fit = model.fit_report
    quality = "".join(f"<tr><td>{html.escape(n)}</td>" + "".join(f"<td>{v:.3g}</td>" for v in q.values()) + "</tr>"
                      for n, q in model.quality.items())
    if quality:
        head = "".join(f"<th>{html.escape(k)}</th>" for k in next(iter(model.quality.values())))
        quality = f"<h2>Self-check</h2><table><tr><th>leaflet</th>{head}</tr>{quality}</table>"
    notes = []
    if "Annulus given - ours mean distance" in meas:
        notes.append(f"The annulus measurements are on the annulus curve given with the input; it lies "
                     f"{meas['Annulus given - ours mean distance']:.2f} mm (mean) from the annulus traced here.")
    elif getattr(model, "given_annulus", None) is not None:
        notes.append("The annulus measurements are on the annulus curve given with the input.")
    if any(k.startswith("Scallop ") for k in meas):
        from .valve_measures import scallop_split

        (front, (f1, f2)), how = scallop_split(model)
        where = (f"at the posterior leaflet's two indentations, found at {f1:.2f} and {f2:.2f} of the angle from "
                 f"the AL to the PM commissure, the anterior leaflet at {front[0]:.2f} and {front[1]:.2f} (its own "
                 "indentations where it shows them, else opposite the posterior's)" if how == "indentations" else
                 "in thirds of the angle about the valve axis between the commissures (AL to PM): the posterior "
                 "leaflet shows no indentations")
        notes.append(f"Carpentier scallops A1-A3 / P1-P3 are split {where}; each point takes the scallop of where "
                     "its column leaves the annulus.")
    notes += coaptation_notes(meas)
    notes = "".join(f"<p>{html.escape(n)}</p>" for n in notes)
    warnings = "".join(f"<li>{html.escape(w)}</li>" for w in model.warnings)
    if warnings:
        warnings = f'<h2 style="color:#b00">Warnings</h2><ul style="color:#b00">{warnings}</ul>'
    page = f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>MitralGeom report</title>
<style>body{{font-family:sans-serif;max-width:1200px;margin:auto}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:2px 8px}} figure{{display:inline-block;margin:6px}} img{{max-width:560px}}</style>
</head><body>
<h1>Mitral valve model</h1>
<p>Superquadric fit ({html.escape(fit.objective_name)}, {html.escape(fit.mode)} pose): RMS radial distance
{fit.rms_radial_mm:.3f} mm, 95th percentile {fit.p95_radial_mm:.3f} mm, {fit.n_points} points.</p>
<div style="display:flex;gap:30px"><div><h2>Measurements</h2><table><tr><th>Metric</th><th>Value</th><th>Unit</th></tr>
{rows}</table></div><div><h2>Superquadric</h2><table>{sq_rows}</table></div></div>
{notes}{warnings}{quality}
<h2>Figures</h2>{imgs}
</body></html>
"""
    (directory / "report.html").write_text(page, encoding="utf-8")
    return pngs + [directory / "report.json", directory / "report.html"]
