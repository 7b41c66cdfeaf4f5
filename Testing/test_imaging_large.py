"""Large volumes through the image chain: read slab by slab, cropped to the valve, filtered
by bricks; the result must be the whole-volume filters' mask and surface."""

import locale
import os
import threading

import numpy as np
import pytest
import SimpleITK as sitk

import MitralGeomLib as mg
from MitralGeomLib import imaging
from MitralGeomLib.phantom import make_phantom_image

#: Where the phantom lies in the large volume, (z, y, x) voxels.
OFFSET = (20, 310, 401)
SETTINGS = dict(lower=1500, upper=2750, median_radius=1, time_step=0.0625, iterations=5, closing_mm=0.5,
                opening_mm=0.3, smoothing_iterations=10, target_triangles=20_000)


@pytest.fixture(scope="module")
def large_case(tmp_path_factory):
    """A 200 MB uint16 volume (1024 x 1024 x 96 voxels of 0.3 mm, tilted axes): noise
    everywhere, the phantom valve (with marker beads and fog) somewhere in it, as a file."""
    ph = mg.make_phantom(n_omega=120, n_s=20)
    pim = make_phantom_image(ph, spacing=0.3, beads=4, fog_specks=200)
    valve = np.clip(sitk.GetArrayViewFromImage(pim.image) + 1000.0, 0, 65535).astype(np.uint16)
    # background noise drawn as integers (uniform, sd 115): fast, and as far below the window
    arr = np.random.default_rng(1).integers(800, 1200, size=(96, 1024, 1024), dtype=np.uint16)
    arr[tuple(slice(o, o + n) for o, n in zip(OFFSET, valve.shape, strict=False))] = valve
    image = sitk.GetImageFromArray(arr)
    del arr
    c, s = np.cos(0.4), np.sin(0.4)
    image.SetDirection((c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0))
    image.SetSpacing((0.3, 0.3, 0.3))
    image.SetOrigin((-120.0, 35.5, 7.25))
    path = tmp_path_factory.mktemp("large") / "valve.mha"
    sitk.WriteImage(image, str(path))
    image = sitk.ReadImage(str(path))  # its geometry as the file holds it (as text)
    # a point on the valve, in the large volume's mm
    seed_index = np.array(pim.tissue_mask.TransformPhysicalPointToIndex(
        tuple(ph.truth.surface_point("medial", np.array([-0.7]), np.array([0.3]))[0])))
    seed_mm = image.TransformIndexToPhysicalPoint(tuple(int(v) for v in seed_index + np.array(OFFSET[::-1])))
    return image, path, seed_mm, valve.shape


def whole_volume_chain(image, box, seed_mm):
    """The whole-volume functions one after the other, on a box of the volume 12 voxels
    larger each side than the chain's (beyond it the volume is background, so the
    filters give there what they give on all of it); the mask put back into a mask of
    the whole volume for the surface."""
    lo = [max(0, a - 12) for a in box[0]]
    hi = [min(n, b + 12) for b, n in zip(box[1], image.GetSize()[::-1], strict=False)]
    part = sitk.RegionOfInterest(image, [b - a for a, b in zip(lo[::-1], hi[::-1], strict=False)], lo[::-1])
    smooth = imaging.denoise(part, 1, 0.0625, 5)
    mask, _ = imaging.threshold(smooth, 1500, 2750)
    mask = imaging.remove_markers(mask, smooth, 2750)
    del smooth
    mask = imaging.clean_mask(mask, opening_mm=0.3, closing_mm=0.5, seed_mm=seed_mm)
    whole = np.zeros(image.GetSize()[::-1], np.uint8)
    whole[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = sitk.GetArrayViewFromImage(mask)
    whole_image = sitk.GetImageFromArray(whole)
    whole_image.CopyInformation(image)
    return whole, imaging.mask_surface(whole_image, smoothing_iterations=10, target_triangles=20_000)


def test_slab_path_gives_the_whole_volume_mask_and_surface(large_case):
    image, path, seed_mm, valve_shape = large_case
    seen = []
    console = [(os.fstat(fd).st_dev, os.fstat(fd).st_ino) for fd in (1, 2)]
    res = imaging.segment(path, seed_mm=seed_mm, progress=lambda f, m="": seen.append((f, m)), **SETTINGS)
    # the readers hide ITK's console output while they read, and give the console back
    assert [(os.fstat(fd).st_dev, os.fstat(fd).st_ino) for fd in (1, 2)] == console
    box = res.report["box_voxels"]
    # cropped to the valve before any filter: the box holds it and is a small part of the volume
    assert all(a <= o and o + n <= b for a, b, o, n in zip(*box, OFFSET, valve_shape, strict=False))
    assert np.prod(np.subtract(box[1], box[0])) < 0.1 * np.prod(image.GetSize())
    whole, surface = whole_volume_chain(image, box, seed_mm)
    ours = np.zeros_like(whole)
    ours[tuple(slice(a, b) for a, b in zip(*box, strict=False))] = sitk.GetArrayViewFromImage(res.mask)
    assert np.array_equal(ours, whole) and res.report["voxels"] == whole.sum() > 0
    assert res.mask.GetOrigin() == image.TransformIndexToPhysicalPoint(tuple(box[0][::-1]))
    # vertex for vertex, triangle for triangle, decimated (in pieces, joined again) alike
    assert np.array_equal(res.mesh.points, surface.points) and np.array_equal(res.mesh.faces, surface.faces)
    assert res.mesh.is_closed() and len(res.mesh.split_components()) == 1
    assert 19_000 < res.mesh.n_faces <= 20_000 and res.report["triangles"] == res.mesh.n_faces
    # progress: rising to 1, with the time left
    fractions = [f for f, _ in seen]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert any("left" in m for _, m in seen)


@pytest.mark.parametrize("dtype", [np.uint16, np.float32, np.float64])
def test_denoising_gives_simpleitks_filters_values(dtype):
    """Median and curvature flow (ours: numpy, whole or by bricks) against SimpleITK's own
    filters, bit for bit, on a noisy step with anisotropic voxels."""
    rng = np.random.default_rng(2)
    arr = rng.normal(1000.0, 100.0, size=(30, 36, 96))
    arr[8:22, 10:30, 12:40] += 1000.0
    image = sitk.GetImageFromArray(arr.astype(dtype))
    image.SetSpacing((0.03, 0.045, 0.06))
    step = 0.0625 * 0.03 ** 2
    direct = sitk.CurvatureFlow(sitk.Median(sitk.Cast(image, sitk.sitkFloat32), [1, 1, 1]), timeStep=step,
                                numberOfIterations=6)
    direct = sitk.GetArrayFromImage(sitk.Cast(direct, sitk.sitkFloat32))
    for threads in (1, 2):
        ours = imaging.denoise(image, 1, 0.0625, 6, threads=threads)
        assert ours.GetPixelID() == sitk.sitkFloat32 and np.array_equal(sitk.GetArrayViewFromImage(ours), direct)
    # by bricks (the flow losing a layer per iteration inside the volume): the same mask
    bricked, _, bricks = imaging.denoised_mask(image, 1500, None, 1, 0.0625, 6, brick=16)
    assert bricks.processed < bricks.total
    assert np.array_equal(sitk.GetArrayViewFromImage(bricked), (direct >= 1500).astype(np.uint8))


def test_file_read_slab_by_slab_as_in_memory(large_case):
    image, path, _, _ = large_case
    volume = imaging.open_volume(path)
    assert volume.shape == (96, 1024, 1024) and volume.dtype == np.uint16  # kept in its type
    assert volume.spacing == image.GetSpacing() and volume.direction == image.GetDirection()
    view = sitk.GetArrayViewFromImage(image)
    assert np.array_equal(volume.slab(70, 93), view[70:93])
    # a box of it: its voxels and its place
    part = imaging.crop(volume, box_voxels=((401, 310, 24), (500, 400, 60)))
    assert part.shape == (37, 91, 100) and np.array_equal(part.slab(3, 9), view[27:33, 310:401, 401:501])
    assert part.origin == image.TransformIndexToPhysicalPoint((401, 310, 24))
    assert np.array_equal(part.slab(30, 40), view[54:61, 310:401, 401:501])  # clipped at its end


def test_slice_stack_and_dicom_series_read_slab_by_slab(tmp_path, request):
    arr = (np.random.default_rng(0).random((9, 20, 30)) * 1000).astype(np.int16)
    (tmp_path / "tif").mkdir()
    for z in range(arr.shape[0]):
        sitk.WriteImage(sitk.GetImageFromArray(arr[z]), str(tmp_path / "tif" / f"s{z:03d}.tif"))
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing((0.3, 0.4, 0.7))
    img.SetOrigin((5.0, -3.0, 12.0))
    c, s = np.cos(0.3), np.sin(0.3)
    img.SetDirection((1, 0, 0, 0, c, -s, 0, s, c))
    (tmp_path / "dcm").mkdir()
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    d = np.array(img.GetDirection()).reshape(3, 3)
    # GDCM's DICOM writer sets the process' locale to "C" (text I/O then defaults to ASCII
    # for every test that follows in this process): put it back when done
    saved_locale = locale.setlocale(locale.LC_ALL)
    request.addfinalizer(lambda: locale.setlocale(locale.LC_ALL, saved_locale))
    for z in range(arr.shape[0]):
        sl = img[:, :, z]
        for tag, value in (("0020|0032", "\\".join(f"{v:.6f}" for v in img.TransformIndexToPhysicalPoint((0, 0, z)))),
                           ("0020|0037", "\\".join(f"{v:.6f}" for v in (*d[:, 0], *d[:, 1]))),
                           ("0020|0013", str(z)), ("0008|0060", "CT"), ("0018|0050", "0.7"),
                           ("0020|000e", "1.2.826.0.1.3680043.2.1125.1.1"),
                           ("0020|000d", "1.2.826.0.1.3680043.2.1125.1.2")):
            sl.SetMetaData(tag, value)
        writer.SetFileName(str(tmp_path / "dcm" / f"{z:03d}.dcm"))
        writer.Execute(sl)
    for folder in ("tif", "dcm"):
        whole = imaging.read_image(tmp_path / folder)
        volume = imaging.open_volume(tmp_path / folder)
        assert volume.shape == arr.shape and volume.dtype == sitk.GetArrayViewFromImage(whole).dtype
        assert np.allclose(volume.spacing, whole.GetSpacing(), rtol=1e-9)
        assert volume.origin == whole.GetOrigin() and np.allclose(volume.direction, whole.GetDirection())
        assert np.array_equal(volume.slab(2, 7), sitk.GetArrayViewFromImage(whole)[2:7])
        assert np.array_equal(volume.slab(0, 9), arr)


def test_automatic_window_without_denoising_the_whole_volume():
    ph = mg.make_phantom(n_omega=120, n_s=20)
    pim = make_phantom_image(ph, spacing=0.3, beads=0, fog_specks=0)
    res = imaging.segment(pim.image, auto="otsu", time_step=0.0625, iterations=3, smoothing_iterations=0)
    assert res.threshold.method == "otsu" and 200 < res.threshold.lower < 900
    truth = sitk.GetArrayFromImage(pim.tissue_mask) > 0
    got = np.zeros_like(truth)
    got[tuple(slice(a, b) for a, b in zip(*res.report["box_voxels"], strict=False))] = sitk.GetArrayViewFromImage(res.mask) > 0
    assert (got & truth).sum() / truth.sum() > 0.9 and (got & ~truth).sum() / truth.sum() < 0.2
    # the automatic window is the given window it chose
    given = imaging.segment(pim.image, lower=res.threshold.lower, time_step=0.0625, iterations=3,
                            smoothing_iterations=0)
    assert np.array_equal(sitk.GetArrayViewFromImage(given.mask), sitk.GetArrayViewFromImage(res.mask))


def test_interrupted_chain_stops_its_bricks():
    ph = mg.make_phantom(n_omega=60, n_s=12)
    pim = make_phantom_image(ph, spacing=0.3, beads=0, fog_specks=0)
    threads = threading.active_count()

    def progress(fraction, message=""):
        if message.startswith("denoising: 2 of"):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        imaging.segment(pim.image, lower=500, time_step=0.0625, iterations=3, brick=16, progress=progress)
    assert threading.active_count() == threads  # no brick left running


def test_bad_large_volume_inputs(tmp_path):
    arr = np.zeros((40, 30, 20), np.float32)
    arr[5, 6, 7] = np.nan
    sitk.WriteImage(sitk.GetImageFromArray(arr), str(tmp_path / "nan.mha"))
    with pytest.raises(mg.InputError, match="1 NaN or infinite"):
        imaging.segment(tmp_path / "nan.mha", lower=1)
    with pytest.raises(mg.InputError, match="give an intensity window"):
        imaging.segment(sitk.GetImageFromArray(np.ones((8, 8, 8), np.float32)))
    truncated = tmp_path / "cut.mha"
    sitk.WriteImage(sitk.GetImageFromArray(np.ones((40, 30, 20), np.uint16)), str(truncated))
    truncated.write_bytes(truncated.read_bytes()[:-5000])
    with pytest.raises(mg.InputError, match="corrupt, truncated"):
        imaging.segment(truncated, lower=1)
