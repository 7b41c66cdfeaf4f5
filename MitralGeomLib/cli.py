"""Command line: ``mitralgeom <command> ...`` (also ``python -m MitralGeomLib``).

Exit codes: 0 success, 2 bad input (the message says what to change), 1 anything else,
including commands this version does not provide yet.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from ._version import __version__
from .errors import InputError, MitralGeomError

log = logging.getLogger("MitralGeomLib")

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2


class NotAvailable(Exception):
    """A command this version does not provide yet."""


def _progress_bar(desc: str):
    """A ``progress(fraction, message)`` callback drawing a tqdm bar (if tqdm is present)."""
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is optional: fall back to log lines
        return lambda fraction, message="": log.info("%3.0f%% %s", 100 * fraction, message)
    bar = tqdm(total=100, desc=desc, unit="%", leave=False, file=sys.stderr,
               bar_format="{desc}: {percentage:3.0f}%|{bar}| {postfix}")

    def progress(fraction: float, message: str = "") -> None:
        bar.n = round(100 * min(max(fraction, 0.0), 1.0))
        bar.set_postfix_str(message, refresh=False)
        bar.refresh()
        if fraction >= 1.0:
            bar.close()

    return progress


# ------------------------------------------------------------------ commands
def cmd_phantom(args) -> int:
    from .mesh import write_mesh
    from .phantom import make_phantom, resolution_for

    res = resolution_for(args.triangles) if args.triangles else {}
    ph = make_phantom(**res, noise_mm=args.noise, fragments=args.fragments,
                      leaflet=args.leaflet, transform="random" if args.transform else None,
                      seed=args.seed)
    mesh = ph.mesh.copy()
    mesh.cell_data["truth_label"] = ph.labels
    out = write_mesh(mesh, args.out)
    print(f"wrote {out} ({mesh.n_points} points, {mesh.n_faces} triangles)")
    return EXIT_OK


def _run_analysis(meshes, out, settings, overwrite: bool, level=None) -> int:
    from .model import analyze
    from .report import write_report

    if out.exists() and any(out.iterdir()) and not overwrite:
        raise InputError(f"{str(out)!r} already holds files; choose another folder or add --overwrite.")

    progress = _progress_bar("analyze")
    model = analyze(meshes, settings, progress=progress)
    model.save(out, overwrite=overwrite, extra=lambda tmp: write_report(model, tmp))
    meas = model.measurements()
    print(f"wrote the valve model and report to {out}")
    for k in ("Annulus perimeter", "Commissural width", "AP distance", "Annulus height", "Mean thickness"):
        if k in meas:
            print(f"  {k:<20} {meas[k]:8.3f} {model.units(k)}")
    return EXIT_OK


def _settings_from_args(args):
    from .model import Settings

    s = Settings()
    for name in ("pose_mode", "K", "L", "lam", "loss", "edge_mm"):
        v = getattr(args, name, None)
        if v is not None:
            setattr(s, name, v)
    return s


def cmd_analyze(args) -> int:
    from .mesh import clean_mesh, read_mesh

    meshes = {}
    if args.mesh:
        meshes["valve"] = clean_mesh(read_mesh(args.mesh))
    for spec in args.leaflet or []:
        if "=" not in spec:
            raise InputError(f"--leaflet takes NAME=MESH, got {spec!r}.")
        name, path = spec.split("=", 1)
        meshes[name] = clean_mesh(read_mesh(path))
    if not meshes:
        raise InputError("give a leaflet mesh (MESH) or one or more --leaflet NAME=MESH.")
    if "valve" in meshes and len(meshes) > 1:
        raise InputError("give either one MESH or several --leaflet NAME=MESH, not both.")
    return _run_analysis(meshes, Path(args.out), _settings_from_args(args), args.overwrite)


def cmd_demo(args) -> int:
    from .mesh import write_mesh
    from .phantom import make_phantom

    out = Path(args.out)
    ph = make_phantom()
    rc = _run_analysis({"valve": ph.mesh}, out, _settings_from_args(args), overwrite=True)
    mesh = ph.mesh.copy()
    mesh.cell_data["truth_label"] = ph.labels
    write_mesh(mesh, out / "input_phantom.vtp")
    return rc


def cmd_export(args) -> int:
    from .export import export_model
    from .model import ValveModel

    model = ValveModel.load(args.result)
    out = Path(args.out) if args.out else Path(args.result) / f"export_{args.format}"
    files = export_model(model, out, args.format, level=args.level)
    for f in files:
        print(f"wrote {f}")
    return EXIT_OK


def _not_yet(name: str):
    def run(args) -> int:
        raise NotAvailable(f"'mitralgeom {name}' is not available in MitralGeom {__version__} yet.")
    return run


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mitralgeom", description=(
        "Computational anatomy of the mitral valve: superquadric + sparse spectral models, "
        "medial surface and thickness, from a leaflet surface or an image."))
    parser.add_argument("--version", action="version", version=f"MitralGeom {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    def add_model_options(p):
        p.add_argument("--pose-mode", dest="pose_mode", choices=["free", "z-axis", "thesis"],
                       help="superquadric pose: free (default), z-axis, thesis")
        p.add_argument("--loss", choices=["linear", "soft_l1", "huber", "cauchy", "arctan"],
                       help="robust loss for leftover chordae / papillary fragments")
        p.add_argument("-K", type=int, help="highest mode order in u = 2 eta (default 16)")
        p.add_argument("-L", type=int, help="highest mode order in omega (default 32)")
        p.add_argument("--lam", type=float, help="LASSO weight in mm (default 1e-4)")
        p.add_argument("--edge-mm", dest="edge_mm", type=float, help="target edge length of output surfaces")

    p = sub.add_parser("analyze", help="analyse a leaflet surface into a valve model")
    p.add_argument("mesh", nargs="?", help="leaflet surface (.vtk .vtp .stl .ply .obj)")
    p.add_argument("--leaflet", action="append", metavar="NAME=MESH",
                   help="one leaflet of the valve (repeat; all share one superquadric)")
    p.add_argument("--out", required=True, help="result folder")
    p.add_argument("--overwrite", action="store_true", help="replace an existing result")
    add_model_options(p)
    p.set_defaults(run=cmd_analyze)

    p = sub.add_parser("demo", help="run the whole analysis on the built-in phantom valve")
    p.add_argument("--out", required=True, help="result folder (replaced if it exists)")
    add_model_options(p)
    p.set_defaults(run=cmd_demo)

    p = sub.add_parser("phantom", help="write the synthetic phantom valve as a mesh")
    p.add_argument("--out", required=True, help="mesh file (.vtk .vtp .stl .ply .obj)")
    p.add_argument("--triangles", type=int, default=0, help="approximate triangle count")
    p.add_argument("--noise", type=float, default=0.0, help="vertex noise, mm (standard deviation)")
    p.add_argument("--fragments", type=int, default=0, help="chordae fragments to attach")
    p.add_argument("--leaflet", choices=["anterior", "posterior"], help="one leaflet only")
    p.add_argument("--transform", action="store_true", help="apply a random rigid motion")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(run=cmd_phantom)

    p = sub.add_parser("segment", help="volume or label map to leaflet surfaces")
    p.add_argument("image")
    p.add_argument("--out", required=True)
    p.set_defaults(run=_not_yet("segment"))

    p = sub.add_parser("average", help="mean valve and modes of variation of analysed valves")
    p.add_argument("results", nargs="+")
    p.add_argument("--out", required=True)
    p.set_defaults(run=_not_yet("average"))

    p = sub.add_parser("export", help="export an analysed valve for FE solvers or printing")
    p.add_argument("result", help="result folder written by analyze")
    p.add_argument("--format", choices=["abaqus", "febio", "stl", "vtp", "vtk", "ply", "obj"], required=True)
    p.add_argument("--out", help="output folder (default RESULT/export_FORMAT)")
    p.add_argument("--level", type=float, help="level of detail: energy fraction in (0, 1]")
    p.set_defaults(run=cmd_export)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.run(args)
    except MitralGeomError as exc:
        print(f"mitralgeom {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except NotAvailable as exc:
        print(f"mitralgeom {args.command}: {exc}", file=sys.stderr)
        return EXIT_FAILURE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
