"""Exports for finite-element solvers and printing.

* Abaqus ``.inp``: the medial surface as S3 shell elements with ``*NODAL THICKNESS`` and
  node sets ANNULUS and FREE_EDGE (the boundary nodes nearest each leaflet's annulus / free edge);
* FEBio ``.feb`` (format 4.0): the same shells with per-node shell thickness;
* meshes (.vtp .vtk .stl .ply .obj) of every surface and the closed solid (STL for printing).

Every file is written next to its destination and renamed into place.
"""

from __future__ import annotations

import os
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np

from .errors import InputError
from .mesh import Mesh, write_mesh

FORMATS = ("abaqus", "febio", "stl", "vtp", "vtk", "ply", "obj")


def _atomic_write_text(path: Path, text: str) -> Path:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def _rim_node_sets(medial: Mesh, rims=None):
    """Node indices (0-based) of the annulus and free-edge boundary of a medial mesh.

    With ``rims`` = (annulus curves, free-edge curves), the anatomical curves of the
    model's leaflets, each boundary node goes to the kind of curve it is nearer (a
    leaflet's commissural sides are split halfway). This matters for a closed valve's
    leaflets, whose (eta, omega) domain edges are not their annulus and free edge. Without
    curves: a whole valve's two boundary rows by eta, or each boundary loop split at its
    median eta.
    """
    from scipy.spatial import cKDTree

    loops = medial.boundary_loops()
    boundary = np.unique(np.concatenate(loops)) if loops else np.arange(medial.n_points)
    if rims is not None:
        annulus_curves, free_curves = rims
        pts = medial.points[boundary]
        to_annulus = cKDTree(np.vstack(annulus_curves)).query(pts)[0]
        to_free = cKDTree(np.vstack(free_curves)).query(pts)[0]
        near_annulus = to_annulus <= to_free
        return np.sort(boundary[near_annulus]), np.sort(boundary[~near_annulus])
    eta = medial.point_data.get("eta")
    if eta is None:
        raise InputError("the medial mesh has no 'eta' point data and no rim curves were given; "
                         "export the medial surface of a model.")
    if len(loops) == 2 and medial.face_components().max() == 0:  # one piece: a whole valve
        ann, free = sorted(loops, key=lambda l: eta[l].mean(), reverse=True)
        return np.sort(ann), np.sort(free)
    ann, free = [], []
    for loop in loops:
        upper = eta[loop] >= np.median(eta[loop])
        ann.append(loop[upper])
        free.append(loop[~upper])
    return np.sort(np.concatenate(ann)), np.sort(np.concatenate(free))


def shell_thickness(medial: Mesh, min_thickness_mm: float | None = None) -> tuple[np.ndarray, int]:
    """Nodal shell thickness (mm) of a medial mesh and how many nodes were raised to
    ``min_thickness_mm``.

    Shell solvers reject a thickness <= 0. Where the model's two sides cross (at the edges of
    a poorly fitted domain, e.g. a closed valve's leaflets) the thickness is negative; such
    a mesh is refused unless a floor is given.
    """
    if "thickness" not in medial.point_data:
        raise InputError("the medial mesh has no 'thickness' point data; export the medial surface of a model.")
    t = np.asarray(medial.point_data["thickness"], float)
    if not np.isfinite(t).all():
        raise InputError(f"{int((~np.isfinite(t)).sum())} medial node(s) have no finite thickness.")
    if min_thickness_mm is not None:
        if not min_thickness_mm > 0:
            raise InputError(f"the minimum shell thickness must be positive, got {min_thickness_mm!r} mm.")
        low = t < min_thickness_mm
        return np.maximum(t, min_thickness_mm), int(low.sum())
    bad = t <= 0
    if bad.any():
        raise InputError(f"{int(bad.sum())} of {len(t)} medial nodes ({bad.mean():.1%}) have a thickness <= 0 "
                         f"(down to {t.min():.2f} mm), where the model's atrial and ventricular sides cross; a "
                         "shell solver rejects them. Give a floor (min_thickness_mm, --min-thickness on the "
                         "command line) to raise them to it, or check the model near the leaflet edges.")
    return t, 0


def write_abaqus(medial: Mesh, path, name: str = "MitralValve", rims=None,
                 min_thickness_mm: float | None = None) -> Path:
    """Abaqus input deck: S3 shells of the medial surface with nodal thickness (mm, see
    `shell_thickness`); node sets ANNULUS / FREE_EDGE from ``rims`` (see `_rim_node_sets`)."""
    path = Path(path)
    t, raised = shell_thickness(medial, min_thickness_mm)
    ann, free = _rim_node_sets(medial, rims)
    lines = ["*HEADING", f"{name}: medial surface, S3 shells, nodal thickness in mm (MitralGeom)"]
    if raised:
        lines.append(f"** {raised} node(s) thinner than {min_thickness_mm:g} mm raised to it")
    lines += [f"*PART, NAME={name}", "*NODE"]
    lines += [f"{i + 1}, {x:.9g}, {y:.9g}, {z:.9g}" for i, (x, y, z) in enumerate(medial.points)]
    lines.append("*ELEMENT, TYPE=S3, ELSET=LEAFLETS")
    lines += [f"{i + 1}, {a + 1}, {b + 1}, {c + 1}" for i, (a, b, c) in enumerate(medial.faces)]
    for set_name, nodes in (("ANNULUS", ann), ("FREE_EDGE", free)):
        lines.append(f"*NSET, NSET={set_name}")
        ids = [str(n + 1) for n in nodes]
        lines += [", ".join(ids[k:k + 16]) for k in range(0, len(ids), 16)]
    lines.append("*NODAL THICKNESS")
    lines += [f"{i + 1}, {v:.9g}" for i, v in enumerate(t)]
    lines += ["*SHELL SECTION, ELSET=LEAFLETS, MATERIAL=LEAFLET, NODAL THICKNESS", "1.0, 5",
              "*END PART", "*MATERIAL, NAME=LEAFLET", "*ELASTIC", "1.0, 0.45"]
    return _atomic_write_text(path, "\n".join(lines) + "\n")


def write_febio(medial: Mesh, path, rims=None, min_thickness_mm: float | None = None) -> Path:
    """FEBio 4.0 model: tri3 shells of the medial surface with per-node shell thickness (mm,
    see `shell_thickness`); node sets annulus / free_edge from ``rims`` (see `_rim_node_sets`)."""
    path = Path(path)
    t, raised = shell_thickness(medial, min_thickness_mm)
    root = ET.Element("febio_spec", version="4.0")
    if raised:
        root.append(ET.Comment(f" {raised} node(s) thinner than {min_thickness_mm:g} mm raised to it "))
    ET.SubElement(root, "Module", type="solid")
    mat = ET.SubElement(ET.SubElement(root, "Material"), "material", id="1", name="leaflet", type="neo-Hookean")
    ET.SubElement(mat, "E").text = "1.0"
    ET.SubElement(mat, "v").text = "0.45"
    mesh = ET.SubElement(root, "Mesh")
    nodes = ET.SubElement(mesh, "Nodes", name="valve")
    for i, p in enumerate(medial.points):
        ET.SubElement(nodes, "node", id=str(i + 1)).text = ",".join(f"{v:.9g}" for v in p)
    elems = ET.SubElement(mesh, "Elements", type="tri3", name="leaflets")
    for i, f in enumerate(medial.faces):
        ET.SubElement(elems, "elem", id=str(i + 1)).text = ",".join(str(v + 1) for v in f)
    ann, free = _rim_node_sets(medial, rims)
    for set_name, ids in (("annulus", ann), ("free_edge", free)):
        ET.SubElement(mesh, "NodeSet", name=set_name).text = ",".join(str(v + 1) for v in ids)
    domains = ET.SubElement(root, "MeshDomains")
    ET.SubElement(domains, "ShellDomain", name="leaflets", mat="leaflet")
    mdata = ET.SubElement(root, "MeshData")
    ed = ET.SubElement(mdata, "ElementData", type="shell thickness", elem_set="leaflets")
    for i, f in enumerate(medial.faces):
        ET.SubElement(ed, "e", lid=str(i + 1)).text = ",".join(f"{t[v]:.9g}" for v in f)
    ET.indent(root)
    return _atomic_write_text(path, ET.tostring(root, encoding="unicode", xml_declaration=True))


def export_model(model, directory, fmt: str, level=None, min_thickness_mm: float | None = None) -> list[Path]:
    """Write a model's surfaces in one format into ``directory``; returns the files.
    ``min_thickness_mm`` is the floor for FE shell thickness (`shell_thickness`)."""
    if fmt not in FORMATS:
        raise InputError(f"unknown export format {fmt!r}; use one of {', '.join(FORMATS)}.")
    directory = Path(directory)
    surfaces = model.surfaces(level)
    medial = surfaces["medial"]
    if fmt in ("abaqus", "febio"):
        shell_thickness(medial, min_thickness_mm)  # refused before anything is written
    directory.mkdir(parents=True, exist_ok=True)
    rims = ([leaf.annulus_curve for leaf in model.leaflets.values()],
            [leaf.free_edge_curve for leaf in model.leaflets.values()])
    if fmt == "abaqus":
        return [write_abaqus(medial, directory / "medial_shells.inp", rims=rims, min_thickness_mm=min_thickness_mm)]
    if fmt == "febio":
        return [write_febio(medial, directory / "medial_shells.feb", rims=rims, min_thickness_mm=min_thickness_mm)]
    out = [write_mesh(m, directory / f"{name.replace('/', '_')}.{fmt}") for name, m in surfaces.items()]
    out.append(write_mesh(model.closed_solid(level), directory / f"closed_solid.{fmt}"))
    return out
