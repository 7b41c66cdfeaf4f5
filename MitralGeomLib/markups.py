"""Annulus curves and landmark points as 3D Slicer / SlicerHeart store them, and plain CSV.

Slicer's markups JSON (``.mrk.json``, schema markups-schema-v1.0.3): ``{"@schema": ...,
"markups": [{"type": "ClosedCurve" | "Curve" | "Fiducial", "coordinateSystem": "LPS" |
"RAS", "coordinateUnits": "mm", "controlPoints": [{"label": ..., "position": [x, y, z]},
...]}]}``; Slicer's control-point table export (CSV with columns ``label, l, p, s`` or
``label, r, a, s``); Slicer's legacy ``.fcsv`` (its "# CoordinateSystem" and "# columns"
lines); or plain CSV rows ``x, y, z`` (mm, taken as LPS), with or without a header.
Everything returned is in LPS mm, the library's coordinates.
"""

from __future__ import annotations

import csv
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from .errors import InputError

#: fewest points of an annulus curve (a ring traced round a valve has tens to hundreds)
MIN_CURVE_POINTS = 8

SCHEMA = "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/markups-schema-v1.0.3.json#"
_RAS_LPS = np.array([-1.0, -1.0, 1.0])


def _read_json(path: Path) -> list[tuple[str, np.ndarray]]:
    text = read_text(path)
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise InputError(f"{str(path)!r} is not a readable markups JSON file ({exc}).") from None
    marks = doc.get("markups") if isinstance(doc, dict) else None
    if not marks:
        raise InputError(f"{str(path)!r} holds no markups (a Slicer .mrk.json has a 'markups' list).")
    m = marks[0]
    system = str(m.get("coordinateSystem", "LPS")).upper()
    if system not in ("LPS", "RAS"):
        raise InputError(f"{str(path)!r}: coordinateSystem {system!r} is neither LPS nor RAS.")
    units = m.get("coordinateUnits", "mm")
    scale = {"mm": 1.0, "um": 1e-3}.get(units if isinstance(units, str) else units[0])
    if scale is None:
        raise InputError(f"{str(path)!r}: coordinateUnits {units!r} is not mm or um.")
    out = []
    for i, cp in enumerate(m.get("controlPoints", [])):
        if cp.get("positionStatus", "defined") != "defined" or "position" not in cp:
            continue
        p = np.asarray(cp["position"], float) * scale
        out.append((str(cp.get("label") or f"{i + 1}"), p * _RAS_LPS if system == "RAS" else p))
    if not out:
        raise InputError(f"{str(path)!r} has no defined control points.")
    return out


def read_text(path: Path) -> str:
    """A text file read as UTF-8, with or without a byte-order mark (spreadsheet programs
    save "CSV UTF-8" with one before the header); an `InputError` saying what to do for a
    file in another encoding or one that cannot be read."""
    try:
        return Path(path).read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"{str(path)!r} is not UTF-8 text ({exc.reason} at byte {exc.start}); save it as "
                         "UTF-8 (\"CSV UTF-8\" in spreadsheet programs).") from None
    except OSError as exc:
        raise InputError(f"cannot read {str(path)!r}: {exc}") from None


def _read_csv(path: Path) -> list[tuple[str, np.ndarray]]:
    lines = read_text(path).splitlines()
    rows = [r for r in csv.reader(lines) if r and not r[0].startswith("#")]
    if not rows:
        raise InputError(f"{str(path)!r} is empty.")
    # Slicer's legacy .fcsv: "# CoordinateSystem = RAS | LPS | 0 | 1" and "# columns = id,x,y,z,..."
    # comment lines above headerless rows
    meta = {k.strip().lower(): v.strip() for k, _, v in (ln.lstrip("# ").partition("=") for ln in lines
                                                          if ln.startswith("#") and "=" in ln)}
    if "columns" in meta:
        rows.insert(0, [c.strip() for c in meta["columns"].split(",")])
        if meta.get("coordinatesystem", "0").upper() in ("0", "RAS"):
            rows[0] = ["r" if c == "x" else "a" if c == "y" else "s" if c == "z" else c for c in rows[0]]
    head = [h.strip().lower() for h in rows[0]]
    found = next(((cols, flip) for cols, flip in ((("l", "p", "s"), False), (("r", "a", "s"), True),
                                                   (("x", "y", "z"), False)) if set(cols) <= set(head)), None)
    if found is not None:
        idx = [head.index(c) for c in found[0]]
        flip = found[1]
        lab = head.index("label") if "label" in head else None
        body = rows[1:]
    else:
        try:
            [float(v) for v in rows[0][:3]]
        except ValueError:
            raise InputError(f"{str(path)!r}: no x,y,z / l,p,s / r,a,s columns in its header {rows[0]}.") from None
        idx, lab, flip, body = [0, 1, 2], None, False, rows
    out = []
    for i, r in enumerate(body):
        try:
            p = np.array([float(r[k]) for k in idx])
        except (ValueError, IndexError):
            raise InputError(f"{str(path)!r}, data row {i + 1}: {r} is not three numbers.") from None
        out.append((r[lab].strip() if lab is not None and r[lab].strip() else f"{i + 1}", p * _RAS_LPS if flip else p))
    if not out:
        raise InputError(f"{str(path)!r} has a header but no points.")
    return out


def _read(path) -> list[tuple[str, np.ndarray]]:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"no file {str(path)!r}.")
    name = path.name.lower()
    if name.endswith(".json"):
        return _read_json(path)
    if name.endswith((".csv", ".txt", ".fcsv", ".tsv")):
        return _read_csv(path)
    raise InputError(f"{str(path)!r}: give a Slicer markups file (.mrk.json) or a CSV (.csv).")


def read_curve(path) -> np.ndarray:
    """An annulus curve (closed or open markups curve, or CSV rows): (n, 3) float, LPS mm.

    Raises
    ------
    InputError
        Unreadable file, no points, fewer than 4, or non-finite coordinates.
    """
    pts = np.array([p for _, p in _read(path)], float)
    if len(pts) < MIN_CURVE_POINTS or not np.isfinite(pts).all():
        raise InputError(f"{str(path)!r}: an annulus curve needs at least {MIN_CURVE_POINTS} finite points, "
                         f"got {len(pts)}.")
    if np.linalg.norm(pts[0] - pts[-1]) < 1e-9:  # a closed curve written with its first point repeated
        pts = pts[:-1]
    return pts


def read_points(path) -> dict:
    """Labelled points (markups point list, or CSV): {label: (3,) LPS mm}. Unlabelled rows
    are numbered "1", "2", ...; a label given twice keeps both as "<label>", "<label> (2)"."""
    out = {}
    for label, p in _read(path):
        key, k = label, 2
        while key in out:
            key, k = f"{label} ({k})", k + 1
        out[key] = p
    return out


def _write_json(path, doc: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, indent=2)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _markup(kind: str, name: str, labelled) -> dict:
    return {"type": kind, "name": name, "coordinateSystem": "LPS", "coordinateUnits": "mm",
            "controlPoints": [{"id": str(i + 1), "label": label, "position": [float(v) for v in p],
                               "positionStatus": "defined"} for i, (label, p) in enumerate(labelled)]}


def write_curve(path, points, name: str = "Annulus", closed: bool = True) -> Path:
    """Write a curve as a Slicer markups ``.mrk.json`` (LPS mm), atomically."""
    pts = np.asarray(points, float)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
        raise InputError(f"a curve is an (n, 3) array of finite mm coordinates, got shape {pts.shape}.")
    labelled = [(f"{name}-{i + 1}", p) for i, p in enumerate(pts)]
    return _write_json(path, {"@schema": SCHEMA, "markups": [_markup("ClosedCurve" if closed else "Curve", name, labelled)]})


def write_points(path, points: dict, name: str = "Points") -> Path:
    """Write labelled points {label: (3,)} as a Slicer markups point list (LPS mm), atomically."""
    labelled = [(str(k), np.asarray(v, float).reshape(3)) for k, v in points.items()]
    return _write_json(path, {"@schema": SCHEMA, "markups": [_markup("Fiducial", name, labelled)]})
