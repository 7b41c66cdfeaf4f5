"""Image chain on an N^3 volume (target at N = 512: under 90 s on 2 cores, peak memory
under 4x the float32 volume, within 1.3x of the same SimpleITK/VTK filters called directly).

    python Testing/Benchmarks/bench_imaging.py [N]      (default 512)
"""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import compare  # noqa: E402

import MitralGeomLib as mg  # noqa: E402
from MitralGeomLib import imaging  # noqa: E402
from MitralGeomLib.phantom import voxelize  # noqa: E402

N = int(sys.argv[1]) if len(sys.argv) > 1 else 512
import SimpleITK as sitk  # noqa: E402

ph = mg.make_phantom(n_omega=480, n_s=80)
extent = np.ptp(ph.mesh.points, axis=0).max() + 4.0
spacing = extent / N
mask = voxelize(ph.mesh, spacing, margin=2.0)
arr = np.zeros((N, N, N), np.float32)
m = sitk.GetArrayViewFromImage(mask)
sz = [min(a, N) for a in m.shape]
arr[: sz[0], : sz[1], : sz[2]] = m[: sz[0], : sz[1], : sz[2]] * 1000.0
arr += np.random.default_rng(0).normal(scale=100.0, size=arr.shape).astype(np.float32)
image = sitk.GetImageFromArray(arr)
image.SetSpacing((spacing,) * 3)
image.SetOrigin(mask.GetOrigin())
del arr
print(f"volume {N}^3 ({N ** 3 * 4 / 2**20:.0f} MB as float32), voxel {spacing:.3f} mm")
target_triangles = 400_000
opening_mm = 0.5 * spacing  # one voxel: keeps the ~1 mm leaflet


def ours():
    return imaging.segment(image, lower=500, upper=1e9, median_radius=1, time_step=0.0625, iterations=10,
                           opening_mm=opening_mm, smoothing_iterations=20, target_triangles=target_triangles,
                           marker_lower=None)


direct_mask = [None]


def direct():
    """The same filters, called directly on the whole volume (the baseline for overhead)."""
    from vtkmodules.util import numpy_support as ns
    from vtkmodules.vtkCommonDataModel import vtkImageData
    from vtkmodules.vtkFiltersCore import vtkFlyingEdges3D, vtkQuadricDecimation, vtkWindowedSincPolyDataFilter

    img = sitk.Median(sitk.Cast(image, sitk.sitkFloat32), [1, 1, 1])
    img = sitk.CurvatureFlow(img, timeStep=0.0625 * spacing ** 2, numberOfIterations=10)
    msk = sitk.BinaryThreshold(img, 500, 1e9, 1, 0)
    msk = sitk.BinaryMorphologicalOpening(msk, [1, 1, 1], sitk.sitkBall)
    msk = sitk.RelabelComponent(sitk.ConnectedComponent(msk), sortByObjectSize=True) == 1
    direct_mask[:] = [msk]
    a = np.pad(sitk.GetArrayViewFromImage(msk).astype(np.uint8), 1)
    vi = vtkImageData()
    vi.SetDimensions(a.shape[2], a.shape[1], a.shape[0])
    vi.GetPointData().SetScalars(ns.numpy_to_vtk(a.ravel(), deep=True))
    fe = vtkFlyingEdges3D()
    fe.SetInputData(vi)
    fe.SetValue(0, 0.5)
    fe.Update()
    smooth = vtkWindowedSincPolyDataFilter()
    smooth.SetInputConnection(fe.GetOutputPort())
    smooth.SetNumberOfIterations(20)
    smooth.SetPassBand(0.1)
    smooth.NormalizeCoordinatesOn()
    smooth.Update()
    dec = vtkQuadricDecimation()
    dec.SetInputConnection(smooth.GetOutputPort())
    dec.SetTargetReduction(1 - target_triangles / smooth.GetOutput().GetNumberOfPolys())
    dec.Update()
    return dec.GetOutput()


a, b = compare(f"image chain, {N}^3", ours, direct, repeat=1)
volume_mb = N ** 3 * 4 / 2**20
print(f"  ours: {a.result.mesh.n_faces} triangles, closed {a.result.mesh.is_closed()}; denoised bricks "
      f"{a.result.report['denoised_bricks']}")
import SimpleITK as sitk  # noqa: E402

same = np.array_equal(sitk.GetArrayViewFromImage(a.result.mask), sitk.GetArrayViewFromImage(direct_mask[0]))
print(f"  final mask identical to the direct filters' mask: {same}")
print(f"  targets: < 90 s (measured {a.median_s:.1f} s), peak < 4x volume = {4 * volume_mb:.0f} MB "
      f"(measured +{a.peak_mb:.0f} MB over the input), overhead < 1.3x (measured {a.median_s / b.median_s:.2f}x)")
