"""The whole measurement table of an analysed valve (`model.ValveModel.measurements`).

Ring metrics (`measures.ring_measurements`) on the annulus given with the input
(``ValveModel.given_annulus``, e.g. a SlicerHeart annulus curve) when there is one, else
on ours, and "Annulus given - ours mean distance" when both exist; per leaflet and for
all, SlicerHeart's "Leaflet area - <S> (3D)" (medial surface), "Leaflet volume - <S>" (the
thickness integrated over it) and "Leaflet thickness estimate - <S>" (volume / area; for
"all" the mean of the leaflets', as SlicerHeart takes it) beside the thickness field's
statistics; the anatomical leaflet length (annulus to free edge along the medial surface)
at the leaflet's middle (A2 / P2) and its mean; for leaflets given apart the closed-valve
metrics (`coaptation`); the Carpentier scallops (`scallops`); papillary metrics from
``ValveModel.papillary_tips`` (`papillary`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .measures import LEAFLET_AREA, annulus_landmarks, resample_closed, ring_measurements
from .superquadric import is_full_range

#: Per leaflet <S> ("all" for the valve): SlicerHeart's names.
AREA, VOLUME, ESTIMATE = "Leaflet area - {} (3D)", "Leaflet volume - {}", "Leaflet thickness estimate - {}"


def _midline(name: str) -> str:
    return {"anterior": "A2", "posterior": "P2"}.get(name, "middle")


def _sheet(medial) -> tuple[float, float]:
    a = medial.vertex_areas()
    return float(a.sum()), float(np.dot(a, medial.point_data["thickness"]))


def _rim_overshoot(medial, rows: int, cols: int, closed: bool) -> float:
    """Volume (mm*mm*mm) the thickness integral over a medial surface that runs to the tips
    of the rounded rims counts too much: its last strip, half a thickness wide, stands for
    a half-round cap, pi T^2 / 8 per unit length of rim instead of T^2 / 2. (Over leaflet
    charts the medial surface stops short of the commissural edges, which makes up for it.)"""
    g = medial.points.reshape(rows, cols, 3)
    t = medial.point_data["thickness"].reshape(rows, cols)
    out = 0.0
    for r in (0, rows - 1):
        # round the whole valve the rows close on themselves; a leaflet's run commissure to commissure
        row, tt = (np.vstack([g[r], g[r][:1]]), np.r_[t[r], t[r][:1]]) if closed else (g[r], t[r])
        seg = np.linalg.norm(np.diff(row, axis=0), axis=1)
        out += float(np.sum(seg * 0.25 * (tt[1:] ** 2 + tt[:-1] ** 2)))  # mean of T^2 on each segment
    return (0.5 - np.pi / 8) * out


def _column_lengths(mesh, rows: int, cols: int) -> np.ndarray:
    g = mesh.points.reshape(rows, cols, 3)
    return np.linalg.norm(np.diff(g, axis=0), axis=2).sum(axis=0)


def valve_measurements(model) -> dict:
    """Metric -> value (mm, mm*mm, mm*mm*mm, deg, %), units from `measures.unit_of`."""
    from .coaptation import tenting_measurements
    from .leaflets import ChartLeaflet
    from .model import superquadric_leaflet_length
    from .papillary import papillary_measurements
    from .scallops import scallop_labels, scallop_measurements

    leaves = model.leaflets
    out = {}
    if len(leaves) == 1:
        out.update(model.first_leaflet.measurements)
    else:
        for name, leaf in leaves.items():
            for k, v in leaf.measurements.items():
                out[f"{name} {k}"] = v
        whole = {n: l.measurements.get(LEAFLET_AREA.format("all")) for n, l in leaves.items()}
        if all(v is not None for v in whole.values()):
            out[LEAFLET_AREA.format("all")] = float(sum(whole.values()))
            for name in ("anterior", "posterior"):
                if name in whole:
                    out[LEAFLET_AREA.format(name)] = whole[name]
    # --- the ring: the given one when there is one
    ours = model.annulus_ring()
    given = getattr(model, "given_annulus", None)
    ring, frame, landmarks = ring_frame_landmarks(model)
    if given is not None or (ours is not None and len(leaves) > 1):
        out.update(ring_measurements(ring, frame))
    # (a whole valve keeps the ring metrics analyze took in the partition's own frame)
    if given is not None and ours is not None:
        dense = resample_closed(ours[0], 4000)
        out["Annulus given - ours mean distance"] = float(cKDTree(dense).query(resample_closed(ring, 720))[0].mean())

    # --- leaflets: areas, volumes, thickness
    surf = model.surfaces()
    per = {n: (surf if len(leaves) == 1 else {s: surf[f"{n}/{s}"] for s in ("atrial", "ventricular", "medial")})
           for n in leaves}
    t = surf["medial"].point_data["thickness"]
    a = surf["medial"].vertex_areas()
    out["Mean thickness"] = float(np.average(t, weights=a))
    out["Thickness SD"] = float(np.sqrt(np.average((t - out["Mean thickness"]) ** 2, weights=a)))
    out["Min thickness"] = float(t.min())
    out["Max thickness"] = float(t.max())
    estimates, total_area, total_volume = [], 0.0, 0.0
    for name, s in per.items():
        area, volume = _sheet(s["medial"])
        if not isinstance(leaves[name], ChartLeaflet):
            volume -= _rim_overshoot(s["medial"], *model.grid_shape(leaves[name]),
                                     closed=is_full_range(leaves[name].omega_range))
        label = "all" if len(leaves) == 1 else name
        out[AREA.format(label)] = area
        out[VOLUME.format(label)] = volume
        out[ESTIMATE.format(label)] = volume / area
        estimates.append(volume / area)
        total_area += area
        total_volume += volume
    if len(leaves) > 1:
        out[AREA.format("all")] = total_area
        out[VOLUME.format("all")] = total_volume
        out[ESTIMATE.format("all")] = float(np.mean(estimates))

    # --- anatomical lengths
    lengths = []
    for name, leaf in leaves.items():
        if isinstance(leaf, ChartLeaflet):
            lengths.append(leaf.leaflet_length())
            # analyze keeps the middle length with the leaflet's own measurements
            mid = leaf.measurements.get("Leaflet length (middle)")
            out[f"Leaflet length ({_midline(name)}) - {name}"] = leaf.leaflet_length(0.5) if mid is None else mid
            out[f"Leaflet length (mean) - {name}"] = lengths[-1]
            continue
        lengths.append(superquadric_leaflet_length(model.superquadric, leaf))
        rows, cols = model.grid_shape(leaf)
        col = _column_lengths(per[name]["medial"], rows, cols)
        omega = per[name]["medial"].point_data["omega"].reshape(rows, cols)[0]
        for mark, part in (("A", "A2"), ("P", "P2")):
            if mark in landmarks and len(leaves) == 1:
                w = model.superquadric.project(np.asarray(landmarks[mark])[None]).omega[0]
                k = int(np.argmin(np.abs(np.angle(np.exp(1j * (omega - w))))))
                out[f"Leaflet length ({part}) - all"] = float(col[k])
        out[f"Leaflet length (mean) - {'all' if len(leaves) == 1 else name}"] = float(col.mean())
    out["Mean leaflet length"] = float(np.mean(lengths))

    # --- closed valves: tenting, billow, coaptation
    if len(leaves) > 1 and ring is not None:
        # (three or more leaflets: neither the pairs' coaptation nor the tenting height it
        # gives the notch for is reported, see below; so it is not computed)
        coapt, lines = valve_coaptation(model, float(np.median(t)))
        # the notch where the leaflets meet: the coaptation base lines where the leaflets
        # part over the crest (not where two part side by side where a third meets them)
        notch = np.vstack([line.notch for line in lines.values()]) if lines else None
        tenting = tenting_measurements(ring, {n: s["atrial"] for n, s in per.items()}, frame, notch_points=notch)
        # Three leaflets: tenting and billow volumes and the billow height are reported
        # (within 1% / 0.005 mm on the three-leaflet phantom); the pairs' coaptation is
        # not, nor the tenting height, whose notch comes from the coaptation base lines.
        # Where the three meet, the model rounds the corner the crest makes with the Y's
        # centre, so the pairs' modelled contact ends 1-2 mm short of the construction's
        # there, its side slanting down the band: through four three-leaflet phantoms the
        # base lines come out 3-20% short, the largest heights (at that end) -1.0 to +0.5
        # mm off, and on two the notch (the deepest base point) 0.04-0.39 mm too deep. No
        # numbers rather than wrong ones; `coaptation_measurements` gives them to whoever
        # asks.
        if len(leaves) > 2:
            tenting.pop("Tenting height", None)
        out.update(tenting)
        out.update(coapt)
        # the tenting height is at least the notch's depth, a point of the base line: as
        # uncertain (where the blanket lies deeper, its own point is a modelled side's, surer)
        within = [v for k, v in coapt.items() if k.endswith(" height uncertainty")]
        if "Tenting height" in out and within and notch is not None and len(notch):
            out["Tenting height uncertainty"] = max(within)

    # --- scallops (a mitral valve: one whole valve, or anterior and posterior leaflets)
    split = scallop_split(model, surf)
    if split is not None:
        for name, s in per.items():
            med = s["medial"]
            lab = scallop_labels(_annulus_feet(med, leaves[name], *model.grid_shape(leaves[name])), ring, frame,
                                 landmarks, None if len(leaves) == 1 else np.full(med.n_points, name), split[0])
            out.update(scallop_measurements(med, lab, model.grid_shape(leaves[name])))

    # --- papillary muscles
    tips = getattr(model, "papillary_tips", None)
    if tips:
        out.update(papillary_measurements(tips, ring, frame, landmarks))
    return out


def _annulus_feet(mesh, leaf, rows: int, cols: int) -> np.ndarray:
    """Per vertex of a leaflet's grid mesh, the annulus end of its column: scallops are
    radial segments, so a point takes the scallop of where its column leaves the annulus
    (the angle of a point near the valve centre about it says little)."""
    from .leaflets import ChartLeaflet

    g = mesh.points.reshape(rows, cols, 3)
    row = 0 if isinstance(leaf, ChartLeaflet) else rows - 1  # charts start at the annulus
    return np.broadcast_to(g[row][None], (rows, cols, 3)).reshape(-1, 3)


def valve_frame(model) -> np.ndarray | None:
    """The valve frame (columns x, y, z; z towards the atrium, y anterior) from what a
    saved model keeps: the charts' axes; the joined ring's frame for leaflets given apart;
    for a whole valve its annulus plane turned away from the free edge, y towards its A
    landmark (else the superquadric's axes)."""
    from .leaflets import ChartLeaflet
    from .measures import ring_valve_frame

    charts = [l for l in model.leaflets.values() if isinstance(l, ChartLeaflet)]
    if charts:
        return charts[0].axes.rotation
    joined = model.annulus_ring()
    if len(model.leaflets) > 1:
        return None if joined is None else joined[1]
    leaf = model.first_leaflet
    if joined is None or "A" not in leaf.landmarks:
        return model.superquadric.rotation
    return ring_valve_frame(joined[0], below=leaf.free_edge_curve, anterior=np.asarray(leaf.landmarks["A"])[None])


def ring_frame_landmarks(model) -> tuple:
    """(ring (K, 3) or None, valve frame (3, 3) or None, landmarks {A, P, AL, PM}) the
    measurements use: the given annulus when there is one, else ours, and its landmarks in
    `valve_frame` (for a whole valve that frame is the ring's own, whose commissural axis
    on the phantom lies closer to the truth, by 4 deg, than the partition's)."""
    ours = model.annulus_ring()
    given = getattr(model, "given_annulus", None)
    frame = valve_frame(model)
    ring = np.asarray(given, float) if given is not None else (ours[0] if ours is not None else None)
    if ring is None:
        return None, frame, {}
    return ring, frame, annulus_landmarks(ring, frame)


def scallop_split(model, surfaces: dict | None = None) -> tuple | None:
    """(((f1, f2) anterior, (f1, f2) posterior), how) of the Carpentier split (`scallops`):
    arc fractions of the indentations and how = "indentations", or thirds and "angle";
    None for a valve that is not one whole mitral valve or its anterior and posterior
    leaflets."""
    from .scallops import THIRDS, arc_fractions, leaflet_indentations

    leaves = model.leaflets
    ring, frame, marks = ring_frame_landmarks(model)
    if ring is None or frame is None or not {"A", "P", "AL", "PM"} <= marks.keys() or \
            not (len(leaves) == 1 or set(leaves) == {"anterior", "posterior"}):
        return None
    surf = surfaces if surfaces is not None else model.surfaces()
    found = {}
    for arc, name in ((0, "anterior"), (1, "posterior")):
        name = name if len(leaves) > 1 else next(iter(leaves))
        med = surf["medial"] if len(leaves) == 1 else surf[f"{name}/medial"]
        rows, cols = model.grid_shape(leaves[name])
        lengths = _column_lengths(med, rows, cols)
        feet = _annulus_feet(med, leaves[name], rows, cols).reshape(rows, cols, 3)[0]
        found[arc] = leaflet_indentations(arc_fractions(feet, ring, frame, marks)[arc], lengths)
    if found[1] is None:
        return (THIRDS, THIRDS), "angle"
    return ((found[0] if found[0] is not None else found[1]), found[1]), "indentations"


def valve_coaptation(model, thickness_mm: float | None = None) -> tuple[dict, dict]:
    """The table's coaptation rows and {(L1, L2): `coaptation.CoaptationLines`} of a valve
    given as two chart leaflets with an annulus ring (`leaflet_coaptation` at
    ``thickness_mm``, default the median thickness of its medial surface); ({}, {}) for
    other valves. No lines where the leaflets do not touch."""
    from .leaflets import ChartLeaflet

    leaves = model.leaflets
    if len(leaves) != 2 or not all(isinstance(leaf, ChartLeaflet) for leaf in leaves.values()) or \
            ring_frame_landmarks(model)[0] is None:
        return {}, {}
    if thickness_mm is None:
        thickness_mm = float(np.median(model.surfaces()["medial"].point_data["thickness"]))
    return leaflet_coaptation(model, thickness_mm)


def leaflet_coaptation(model, thickness_mm: float) -> tuple[dict, dict]:
    """The coaptation of each pair of neighbouring chart leaflets of ``model`` (its median
    thickness ``thickness_mm``): the table's rows (`coaptation.coaptation_measurements`,
    with "Coaptation contact tolerance") and {(L1, L2): `coaptation.CoaptationLines`}.
    Found once per model and thickness (the table, the report's figure and the scene ask
    for the same).

    Contact within the model's own error (`coaptation.contact_tolerance`). Where the
    leaflets come within one leaflet thickness of each other their sides may keep a gap the
    model resolves but the image did not resolve as an opening (a segmentation leaves one
    between touching leaflets, the leaflet as imaged being that thick): when over that
    closure the sides keep a median gap above half the model's tolerance (contact within
    the tolerance would keep less) and within the tolerance they only graze (touching over
    less than half a thickness on average), they are taken to touch within one thickness,
    but only along columns that come within the model's own tolerance somewhere: that
    bridges a slit but not a coaptation gap, and leaflets that stand apart everywhere (an
    open or partly open valve) do not touch (the pair's row "... leaflet distance (min)"
    says how far apart they come). The table says which tolerance was used, per pair
    the median gap the sides keep where they touch, and how far the base line and the
    heights may be off for the model's own error (its mean distance from the input,
    "... height uncertainty").
    """
    memo = model.__dict__.setdefault("_coaptation", {})
    key = float(thickness_mm)
    if key not in memo:
        memo[key] = _leaflet_coaptation(model, key)
    coapt, lines = memo[key]
    return dict(coapt), dict(lines)


def _leaflet_coaptation(model, thickness_mm: float) -> tuple[dict, dict]:
    from .coaptation import coaptation_measurements, contact_grid, contact_tolerance

    charts = model.leaflets
    quality = model.quality
    p95 = max((q.get("reconstruction_p95_mm", 0.0) for q in quality.values()), default=0.0)
    # the surfaces on a grid fine along the columns, where the leaflets part
    dense = {n: contact_grid(l, thickness_mm, model.grid_shape(l)[1]) for n, l in charts.items()}
    sides = {n: d[0] for n, d in dense.items()}
    grids = {n: d[1] for n, d in dense.items()}
    tolerances = [contact_tolerance(thickness_mm, p95)]
    if thickness_mm > tolerances[0]:
        tolerances.append(thickness_mm)
    # how far each leaflet's modelled sides may lie from the true ones: the base line's
    # uncertainty follows from it (`coaptation.height_uncertainty`)
    errors = {n: quality.get(n, {}).get("reconstruction_mean_mm") for n in charts}
    errors = errors if all(e is not None for e in errors.values()) else None
    found, cache = [], {}
    for tol in tolerances:
        got_lines = {}
        # Only columns that come within the model's own tolerance somewhere touch: where the
        # leaflets nowhere come that close (a central coaptation gap, an open or partly
        # open valve) the thickness would bridge a real gap
        got = coaptation_measurements(sides, grids, _neighbours(charts), tol, got_lines, cache,
                                      anchor_mm=tolerances[0] if tol > tolerances[0] else None,
                                      side_error_mm=errors, feature_mm=model.settings.chart_feature_mm)
        found.append((tol, got, got_lines))
    gaps = [v for k, v in found[-1][1].items() if k.endswith("leaflet distance (median)")]
    # A slit: within a thickness the sides keep a gap, and within the model's tolerance they
    # only graze (touching over less than half a thickness on average, area / base line),
    # where coapting leaflets press together over millimetres
    own = found[0][1]
    grazes = [own[k] / max(own[k.replace("area (3D)", "base line length")], 1e-9) < 0.5 * thickness_mm
              for k in own if k.endswith("area (3D)")]
    pick = len(found) - 1 if len(found) > 1 and gaps and np.median(gaps) > 0.5 * tolerances[0] and \
        grazes and all(grazes) else 0
    tol, coapt, lines = found[pick]
    if coapt:
        coapt["Coaptation contact tolerance"] = tol
    return coapt, lines


def _neighbours(charts: dict) -> list:
    """Leaflet pairs that share a commissure (the nearest ends of their annulus arcs)."""
    names = list(charts)
    if len(names) == 2:
        return [tuple(names)]
    pairs = set()
    for a in names:
        for end in charts[a].commissures:
            b = min((n for n in names if n != a),
                    key=lambda n: np.linalg.norm(charts[n].commissures - end, axis=1).min())
            pairs.add(tuple(sorted((a, b), key=names.index)))
    return sorted(pairs, key=lambda p: (names.index(p[0]), names.index(p[1])))


def scallop_array(model, mesh, leaflet_name: str | None = None, surfaces: dict | None = None) -> np.ndarray | None:
    """The ``scallop`` point-data array (0-5 A1-P3, -1 none) for a medial mesh of the
    model (all leaflets joined, or leaflet ``leaflet_name``'s); None where scallops do not
    apply. ``surfaces``: the model's surfaces those meshes come from (else
    ``model.surfaces()``)."""
    from .scallops import scallop_labels

    surf = surfaces if surfaces is not None else model.surfaces()
    split = scallop_split(model, surf)
    if split is None:
        return None
    ring, frame, marks = ring_frame_landmarks(model)
    bounds = split[0]
    names = list(model.leaflets)
    if len(names) == 1:
        leaf = model.first_leaflet
        rows, cols = model.grid_shape(leaf)
        if mesh.n_points == rows * cols:
            return scallop_labels(_annulus_feet(mesh, leaf, rows, cols), ring, frame, marks, None, bounds)
        return scallop_labels(mesh.points, ring, frame, marks, None, bounds)
    if leaflet_name is not None:
        leaf = model.leaflets[leaflet_name]
        rows, cols = model.grid_shape(leaf)
        feet = _annulus_feet(mesh, leaf, rows, cols) if mesh.n_points == rows * cols else mesh.points
        return scallop_labels(feet, ring, frame, marks, np.full(mesh.n_points, leaflet_name), bounds)
    # joined leaflets: the leaflets' own meshes, one after another (`mesh.join_meshes`)
    parts = [surf.get(f"{n}/medial") for n in names]
    if any(p is None for p in parts) or sum(p.n_points for p in parts) != mesh.n_points:
        return None
    return np.concatenate([scallop_array(model, p, n, surf) for n, p in zip(names, parts, strict=True)])


def add_scallop_arrays(model, surfaces: dict) -> dict:
    """Put the ``scallop`` point-data array on every medial mesh of ``surfaces`` (what
    `model.ValveModel.surfaces` returns) where scallops apply; returns ``surfaces``."""
    for key, mesh in surfaces.items():
        if key == "medial" or key.endswith("/medial"):
            lab = scallop_array(model, mesh, key.split("/")[0] if "/" in key else None, surfaces)
            if lab is not None:
                mesh.point_data["scallop"] = lab.astype(float)
    return surfaces
