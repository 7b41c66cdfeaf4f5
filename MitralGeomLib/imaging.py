"""Volumes and label maps to leaflet surfaces (SimpleITK for images, VTK for surfaces).

Surfaces come out in physical LPS millimetres: voxel index -> physical point uses the
image's origin, spacing and direction cosines exactly as ITK does.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .errors import InputError
from .mesh import Mesh, clean_mesh, from_vtk

log = logging.getLogger(__name__)


def read_image(path):
    """Read any volume SimpleITK reads (NRRD, NIfTI, MHA, ...; a folder = a DICOM series)."""
    import SimpleITK as sitk

    path = Path(path)
    if not path.exists():
        raise InputError(f"image {str(path)!r} does not exist; check the path.")
    try:
        if path.is_dir():
            files = sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(path))
            if not files:
                raise InputError(f"no DICOM series found in folder {str(path)!r}.")
            reader = sitk.ImageSeriesReader()
            reader.SetFileNames(files)
            image = reader.Execute()
        else:
            image = sitk.ReadImage(str(path))
    except RuntimeError as exc:
        raise InputError(f"could not read {str(path)!r} as an image: {str(exc).strip().splitlines()[-1]}") from exc
    if image.GetDimension() != 3:
        raise InputError(f"{str(path)!r} is a {image.GetDimension()}-D image; a 3-D volume is needed.")
    return image


def mask_surface(mask, smoothing_iterations: int = 20, pass_band: float = 0.1,
                 target_triangles: int | None = None) -> Mesh:
    """Closed, outward-oriented surface of a binary mask (SimpleITK image, nonzero = inside).

    Flying edges at the 0.5 level of the mask, windowed-sinc smoothing (``pass_band`` as
    in VTK: smaller is smoother; 0 iterations for none), optional decimation to about
    ``target_triangles``, then cleaning and outward orientation.
    """
    import SimpleITK as sitk
    from vtkmodules.util import numpy_support as ns
    from vtkmodules.vtkCommonDataModel import vtkImageData
    from vtkmodules.vtkFiltersCore import (vtkFlyingEdges3D, vtkQuadricDecimation,
                                           vtkWindowedSincPolyDataFilter)

    if mask.GetDimension() != 3:
        raise InputError(f"the mask is {mask.GetDimension()}-D; a 3-D volume is needed.")
    arr = (sitk.GetArrayViewFromImage(mask) != 0).astype(np.uint8)
    if not arr.any():
        raise InputError("the mask is empty: no voxel is inside; check the label or threshold.")
    # One voxel of background padding so the surface closes at the volume's faces.
    arr = np.pad(arr, 1)
    img = vtkImageData()
    img.SetDimensions(arr.shape[2], arr.shape[1], arr.shape[0])
    img.SetOrigin(-1.0, -1.0, -1.0)  # index coordinates, padding included
    img.SetSpacing(1.0, 1.0, 1.0)
    img.GetPointData().SetScalars(ns.numpy_to_vtk(arr.ravel(), deep=True))
    fe = vtkFlyingEdges3D()
    fe.SetInputData(img)
    fe.SetValue(0, 0.5)
    fe.ComputeNormalsOff()
    fe.ComputeGradientsOff()
    fe.Update()
    poly = fe.GetOutput()
    if smoothing_iterations > 0:
        sm = vtkWindowedSincPolyDataFilter()
        sm.SetInputData(poly)
        sm.SetNumberOfIterations(smoothing_iterations)
        sm.SetPassBand(pass_band)
        sm.BoundarySmoothingOff()
        sm.FeatureEdgeSmoothingOff()
        sm.NonManifoldSmoothingOn()
        sm.NormalizeCoordinatesOn()
        sm.Update()
        poly = sm.GetOutput()
    if target_triangles and poly.GetNumberOfPolys() > target_triangles:
        dec = vtkQuadricDecimation()
        dec.SetInputData(poly)
        dec.SetTargetReduction(1.0 - target_triangles / poly.GetNumberOfPolys())
        dec.Update()
        poly = dec.GetOutput()
    mesh = from_vtk(poly)
    # continuous index -> physical: origin + direction @ (spacing * index)
    spacing = np.array(mask.GetSpacing())
    direction = np.array(mask.GetDirection()).reshape(3, 3)
    origin = np.array(mask.GetOrigin())
    mesh.points = (mesh.points * spacing) @ direction.T + origin
    return clean_mesh(mesh)


def label_surface(label_map, label: int, **kwargs) -> Mesh:
    """Surface of one label of a label map (e.g. 2 = anterior leaflet).

    Raises
    ------
    InputError
        If the label is not present; the message lists the labels that are.
    """
    import SimpleITK as sitk

    arr = sitk.GetArrayViewFromImage(label_map)
    present = np.unique(arr)
    if not np.any(np.isclose(present, label)):
        raise InputError(f"label {label} is not in the label map; labels present: "
                         f"{[int(v) if float(v).is_integer() else float(v) for v in present]}.")
    mask = sitk.GetImageFromArray(np.isclose(arr, label).astype(np.uint8))
    mask.CopyInformation(label_map)
    return mask_surface(mask, **kwargs)
