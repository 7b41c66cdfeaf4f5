"""Volumes and label maps to leaflet surfaces (SimpleITK for images, VTK for surfaces).

Surfaces come out in physical LPS millimetres: voxel index -> physical point uses the
image's origin, spacing and direction cosines exactly as ITK does.
"""

from __future__ import annotations

import logging
import os
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .mesh import Mesh, clean_mesh, from_vtk

log = logging.getLogger(__name__)


#: Largest stable curvature-flow time step on a unit grid in 3-D (the 2^-n CFL bound).
CFL_TIME_STEP_3D = 2.0 ** -3


#: Largest volume `read_image` reads, in bytes of voxel data (a header asking for more is
#: refused before anything is allocated).
MAX_IMAGE_BYTES = 16 * 1024 ** 3


def read_image(path, spacing=None):
    """Read any volume SimpleITK reads (NRRD, NIfTI, MHA, TIFF, ...; a folder = a DICOM
    series, or a stack of 2-D TIFF/PNG slices in name order).

    Parameters
    ----------
    spacing : (3,) mm, optional
        Voxel spacing to set, for formats that do not store it (TIFF stacks).

    Raises
    ------
    InputError
        Missing, unreadable, corrupt or truncated file; not a 3-D scalar volume; a volume
        larger than `MAX_IMAGE_BYTES`; non-positive or non-finite spacing, origin or
        direction; NaN or infinite voxel values.
    """
    import SimpleITK as sitk

    path = Path(path)
    if not path.exists():
        raise InputError(f"image {str(path)!r} does not exist; check the path.")
    if path.is_file() and path.stat().st_size == 0:
        raise InputError(f"image {str(path)!r} is empty (0 bytes); export it again.")
    try:
        with _quiet_itk():
            slices = sorted(p for p in path.iterdir() if p.suffix.lower() in (".tif", ".tiff", ".png")) \
                if path.is_dir() else []
            if slices:
                image = sitk.ReadImage([str(p) for p in slices])
            elif path.is_dir():
                files = sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(path))
                if not files:
                    raise InputError(f"no DICOM series found in folder {str(path)!r}.")
                reader = sitk.ImageSeriesReader()
                reader.SetFileNames(files)
                image = reader.Execute()
            else:
                _check_image_header(path)
                image = sitk.ReadImage(str(path))
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - ITK's readers raise RuntimeError, and worse on corrupt files
        lines = [ln.strip() for ln in str(exc).strip().splitlines() if ln.strip()]
        raise InputError(f"could not read {str(path)!r} as an image ({lines[-1][:300] if lines else type(exc).__name__}); "
                         "the file is corrupt, truncated or of another format: export it again.") from exc
    _check_image(image, path)
    if spacing is not None:
        try:
            spacing = tuple(float(v) for v in spacing)
        except (TypeError, ValueError):
            spacing = ()
        if len(spacing) != 3 or not np.all(np.isfinite(spacing)) or min(spacing) <= 0:
            raise InputError(f"spacing must be three positive numbers (mm), got {spacing}.")
        image.SetSpacing(spacing)
    return image


class _quiet_itk:
    """ITK's warnings off while reading, and what its file readers print straight to the
    console (MetaImage, NIfTI) kept out of it: the error comes back as an exception."""

    def __enter__(self):
        import sys
        import tempfile

        import SimpleITK as sitk

        self.shown = sitk.ProcessObject.GetGlobalWarningDisplay()
        sitk.ProcessObject.SetGlobalWarningDisplay(False)
        self.saved = []
        self.sink = None
        try:
            for stream in (sys.stdout, sys.stderr):
                stream.flush()
            self.sink = tempfile.TemporaryFile()
            for fd in (1, 2):
                self.saved.append((fd, os.dup(fd)))
                os.dup2(self.sink.fileno(), fd)
        except (OSError, ValueError, AttributeError):  # no real console (e.g. a GUI): nothing to hide
            self._restore()
        return self

    def _restore(self):
        for fd, copy in self.saved:
            os.dup2(copy, fd)
            os.close(copy)
        self.saved = []

    def __exit__(self, *exc):
        import SimpleITK as sitk

        self._restore()
        if getattr(self, "sink", None) is not None:
            self.sink.close()
        sitk.ProcessObject.SetGlobalWarningDisplay(self.shown)
        return False


def _check_image_header(path: Path) -> None:
    """Refuse, from the header alone, a volume too large to hold (a corrupt size field)."""
    import SimpleITK as sitk

    info = sitk.ImageFileReader()
    info.SetFileName(str(path))
    info.ReadImageInformation()
    size = [int(v) for v in info.GetSize()]
    n_bytes = float(np.prod(np.array(size, float))) * max(1, info.GetNumberOfComponents()) * \
        np.dtype(_PIXEL_BYTES.get(info.GetPixelID(), np.float64)).itemsize
    if any(v <= 0 for v in size) or n_bytes > MAX_IMAGE_BYTES:
        raise InputError(f"{str(path)!r} declares a volume of {' x '.join(map(str, size))} voxels "
                         f"({n_bytes / 1024 ** 3:.3g} GiB), more than the {MAX_IMAGE_BYTES / 1024 ** 3:g} GiB read at "
                         "most; the header is corrupt, or crop / downsample the volume first.")


def _pixel_bytes():
    import SimpleITK as sitk

    table = {"sitkUInt8": np.uint8, "sitkInt8": np.int8, "sitkUInt16": np.uint16, "sitkInt16": np.int16,
             "sitkUInt32": np.uint32, "sitkInt32": np.int32, "sitkUInt64": np.uint64, "sitkInt64": np.int64,
             "sitkFloat32": np.float32, "sitkFloat64": np.float64}
    return {getattr(sitk, k): v for k, v in table.items() if hasattr(sitk, k)}


class _LazyPixelBytes(dict):
    def get(self, key, default=None):
        if not self:
            self.update(_pixel_bytes())
        return super().get(key, default)


_PIXEL_BYTES = _LazyPixelBytes()


def _check_image(image, path: Path) -> None:
    """A 3-D scalar volume with a usable geometry and finite voxel values."""
    if image.GetDimension() != 3:
        raise InputError(f"{str(path)!r} is a {image.GetDimension()}-D image; a 3-D volume is needed.")
    if image.GetNumberOfComponentsPerPixel() != 1:
        raise InputError(f"{str(path)!r} has {image.GetNumberOfComponentsPerPixel()} components per voxel; "
                         "give a scalar (grey-level or label) volume.")
    spacing = np.array(image.GetSpacing(), float)
    origin = np.array(image.GetOrigin(), float)
    direction = np.array(image.GetDirection(), float).reshape(3, 3)
    if not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
        raise InputError(f"{str(path)!r} has voxel spacing {spacing.tolist()}; spacings must be positive "
                         "(mm): fix the header, or pass the spacing (--spacing x,y,z).")
    if not np.all(np.isfinite(origin)) or not np.all(np.isfinite(direction)) or \
            abs(np.linalg.det(direction)) < 1e-6:
        raise InputError(f"{str(path)!r} has an unusable geometry (origin {origin.tolist()}, direction "
                         f"{direction.round(3).tolist()}); fix the image header.")
    import SimpleITK as sitk

    view = sitk.GetArrayViewFromImage(image)
    if np.issubdtype(view.dtype, np.floating):
        bad = 0
        for z in range(0, view.shape[0], 16):  # slab by slab: no whole-volume temporary
            bad += int(np.count_nonzero(~np.isfinite(view[z:z + 16])))
        if bad:
            raise InputError(f"{str(path)!r} has {bad} NaN or infinite voxel value(s); replace them (e.g. by 0 in "
                             "Slicer's Simple Filters or numpy.nan_to_num) before segmenting.")


@dataclass
class LabelMap:
    """A label image and the names of its labels."""

    image: object  # SimpleITK.Image of integer labels
    labels: dict  # name -> label value


def read_segmentation(path, segments=None) -> LabelMap:
    """Read a Slicer segmentation (.seg.nrrd) into a label map, segments chosen by name.

    Parameters
    ----------
    segments : list of names, optional (all segments by default), labelled 1, 2, ... in
        that order (later ones win where segments overlap)
    """
    import SimpleITK as sitk
    import slicerio

    path = Path(path)
    if not path.is_file():
        raise InputError(f"segmentation {str(path)!r} does not exist; check the path.")
    seg = slicerio.read_segmentation(str(path))
    names = [s_["name"] for s_ in seg["segments"]]
    chosen = names if segments is None else list(segments)
    missing = [n for n in chosen if n not in names]
    if missing:
        raise InputError(f"segment(s) {missing} not in {path.name}; it has {names}.")
    label_arr = None
    labels = {}
    for value, name in enumerate(chosen, start=1):
        mask = slicerio.segment_mask(seg, name)  # i, j, k order
        if label_arr is None:
            label_arr = np.zeros(mask.shape, np.uint16)
        label_arr[mask] = value
        labels[name] = value
    ijk_to_lps = np.asarray(seg["ijkToLPS"], float)
    spacing = np.linalg.norm(ijk_to_lps[:3, :3], axis=0)
    direction = ijk_to_lps[:3, :3] / spacing
    image = sitk.GetImageFromArray(np.ascontiguousarray(label_arr.transpose(2, 1, 0)))
    image.SetSpacing(tuple(spacing))
    image.SetOrigin(tuple(ijk_to_lps[:3, 3]))
    image.SetDirection(tuple(direction.ravel()))
    return LabelMap(image, labels)


def crop(image, box_mm=None, box_voxels=None):
    """Crop to a box: ((x0, y0, z0), (x1, y1, z1)) in physical mm or in voxel indices."""
    import SimpleITK as sitk

    size = np.array(image.GetSize())
    if box_mm is not None:
        corners = np.array([[box_mm[i][0], box_mm[j][1], box_mm[k][2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float)
        idx = np.array([image.TransformPhysicalPointToContinuousIndex(tuple(c)) for c in corners])
        lo = np.floor(idx.min(axis=0)).astype(int)
        hi = np.ceil(idx.max(axis=0)).astype(int) + 1
    elif box_voxels is not None:
        lo, hi = np.asarray(box_voxels[0], int), np.asarray(box_voxels[1], int) + 1
    else:
        return image
    lo = np.clip(lo, 0, size)
    hi = np.clip(hi, 0, size)
    if np.any(hi <= lo):
        raise InputError(f"the crop box misses the image (voxels {lo.tolist()}..{(hi - 1).tolist()}, image size "
                         f"{size.tolist()}); check the box and its units.")
    return sitk.RegionOfInterest(image, [int(v) for v in hi - lo], [int(v) for v in lo])


def denoise(image, median_radius: int = 1, time_step: float = 0.001, iterations: int = 10,
            threads: int | None = None):
    """Median filter (radius in voxels) then curvature flow, as float32 (thesis B.1, App. B).

    ``time_step`` is on the unit voxel grid, as in the thesis: its default is the thesis'
    0.001, and the explicit scheme is stable up to the CFL bound 2^-3 = 0.125 of a unit
    3-D grid, beyond which it is refused. (ITK's filter takes the step in physical units,
    mm^2; it is given ``time_step * min(spacing)^2``, the same flow on the voxel grid.)
    ``threads``: ITK threads per filter (default: SimpleITK's global setting).
    """
    import SimpleITK as sitk

    _check_denoise(median_radius, time_step, iterations)
    out = image if image.GetPixelID() == sitk.sitkFloat32 else sitk.Cast(image, sitk.sitkFloat32)
    if median_radius > 0:
        out = _filter(sitk.MedianImageFilter, threads, Radius=[int(median_radius)] * 3).Execute(out)
    if iterations > 0:
        physical_step = float(time_step) * min(image.GetSpacing()) ** 2
        out = _filter(sitk.CurvatureFlowImageFilter, threads, TimeStep=physical_step,
                      NumberOfIterations=int(iterations)).Execute(out)
    return sitk.Cast(out, sitk.sitkFloat32)


def _empty_window(lower, upper, lo_seen, hi_seen) -> InputError:
    return InputError(f"the mask is empty after thresholding: the window [{lower:g}, {upper:g}] selects no "
                      f"voxel; the image's intensities range over [{lo_seen:g}, {hi_seen:g}].")


def _check_denoise(median_radius, time_step, iterations):
    if time_step <= 0 or time_step > CFL_TIME_STEP_3D:
        raise InputError(f"curvature-flow time step {time_step} is outside (0, {CFL_TIME_STEP_3D}] (the "
                         "2^-n CFL stability bound in 3-D); use e.g. the thesis' 0.001 or 0.0625.")
    if median_radius < 0 or iterations < 0:
        raise InputError("median radius and curvature-flow iterations must be >= 0.")


#: Edge (voxels) of the bricks that the image chain works in.
BRICK = 64


@dataclass
class BrickReport:
    processed: int
    total: int
    brick: int
    halo: int


def brickwise(image, filter_fn, halo: int, active_fn, brick: int = BRICK, out_dtype=np.uint8,
              progress=None, what: str = "bricks", workers: int = 2):
    """Apply a local filter brick by brick, only where it can give something.

    The volume is cut into ``brick``^3 bricks; ``filter_fn`` (SimpleITK image -> image of
    the same size) runs on each brick grown by ``halo`` voxels on every side, and the
    brick's own part of its result is kept. A chain of neighbourhood filters whose combined
    reach is at most ``halo`` gives bit for bit the whole-volume result this way (the
    bricks keep the image's spacing, origin and direction). Bricks for which
    ``active_fn(grown_brick_as_numpy, lo, hi)`` is false are left zero (``lo``, ``hi``: the
    grown brick's (z, y, x) index range). ``workers`` bricks run at once; ``filter_fn``
    should then run its filters on one thread each (`_filter`). Memory: the output array
    and one grown brick at a time, never a whole-volume float copy.

    Returns
    -------
    (out, BrickReport) with ``out`` a (z, y, x) numpy array.
    """
    import SimpleITK as sitk

    view = sitk.GetArrayViewFromImage(image)
    shape = view.shape
    out = np.zeros(shape, out_dtype)
    todo = []
    for z0 in range(0, shape[0], brick):
        for y0 in range(0, shape[1], brick):
            for x0 in range(0, shape[2], brick):
                start = (z0, y0, x0)
                lo = [max(0, c - halo) for c in start]
                hi = [min(n, c + brick + halo) for c, n in zip(start, shape)]
                if active_fn(view[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]], lo, hi):
                    todo.append((start, lo, hi))
    total = int(np.prod([len(range(0, n, brick)) for n in shape]))

    def run(job):
        start, lo, hi = job
        sub = sitk.RegionOfInterest(image, [hi[2] - lo[2], hi[1] - lo[1], hi[0] - lo[0]], [lo[2], lo[1], lo[0]])
        result_image = filter_fn(sub)  # held: the view below does not keep it alive
        result = sitk.GetArrayViewFromImage(result_image)
        end = [min(c + brick, n) for c, n in zip(start, shape)]
        # bricks do not overlap, so the two workers never write the same voxels
        out[start[0]:end[0], start[1]:end[1], start[2]:end[2]] = result[
            start[0] - lo[0]:end[0] - lo[0], start[1] - lo[1]:end[1] - lo[1], start[2] - lo[2]:end[2] - lo[2]]

    # Two bricks at a time, each filter on one thread: SimpleITK lets go of the GIL, and this
    # beat ITK's own two threads per filter by ~15% (curvature flow scales poorly with them).
    with ThreadPoolExecutor(max(1, int(workers))) as pool:
        futures = [pool.submit(run, job) for job in todo]
        for k, future in enumerate(as_completed(futures)):
            future.result()
            if progress is not None:  # from the calling thread only (GUI progress bars)
                progress((k + 1) / len(todo), f"{what}: {k + 1} of {len(todo)} (of {total})")
    return out, BrickReport(len(todo), total, brick, halo)


def _majority_at_least(view: np.ndarray, level: float, radius: int) -> np.ndarray:
    """Voxels where at least half of the (2 radius + 1)^3 neighbourhood is >= ``level``: the
    only ones whose median can be (edges replicated, as ITK's median does)."""
    above = view >= level
    if radius == 0:
        return above
    width = 2 * radius + 1
    count = np.pad(above, radius, mode="edge").view(np.uint8)
    for axis in range(3):
        n = count.shape[axis] - 2 * radius

        def shifted(k, source=count, axis=axis, n=n):
            index = [slice(None)] * 3
            index[axis] = slice(k, k + n)
            return source[tuple(index)]  # a view

        total = shifted(0).astype(np.uint16 if width ** 3 > 255 else np.uint8)
        for k in range(1, width):
            total += shifted(k)
        count = total
    return count >= (width ** 3 + 1) // 2


def _filter(filter_class, threads: int | None = None, **settings):
    """A SimpleITK filter object with ``Set<Name>(value)`` for each setting, on ``threads``
    ITK threads (None: SimpleITK's global default)."""
    f = filter_class()
    if threads is not None:
        f.SetNumberOfThreads(int(threads))
    for name, value in settings.items():
        getattr(f, "Set" + name)(value)
    return f


def _as_mask_image(array, like):
    import SimpleITK as sitk

    img = sitk.GetImageFromArray(array)
    img.CopyInformation(like)
    return img


def denoised_mask(image, lower=None, upper=None, median_radius: int = 1, time_step: float = 0.001,
                  iterations: int = 10, marker_lower: float | None = None, marker_margin_mm: float | None = None,
                  brick: int = BRICK, progress=None):
    """Denoise (as `denoise`), threshold to [lower, upper] and take out markers (as
    `remove_markers`) in one pass over bricks, where the mask can be non-empty.

    A voxel can end up in the window only if, within the curvature flow's reach (one voxel
    per iteration), some median-filtered voxel is at least ``lower``: curvature flow moves
    level sets but makes no new maxima, and a median reaches a level only where a majority
    of its neighbourhood does (tested exactly, on the input, before any filtering). Bricks
    where no voxel can (with a guard of 5% of the intensity range below ``lower``, for the
    discrete scheme) are skipped; the rest give bit for bit the whole-volume result. On a
    valve's volume most bricks are skipped, and the float32 denoised volume is never held
    whole (measured on a 512^3 phantom: 131 of 512 bricks, the same mask as the direct
    filters, 0.76x their time, +1.5 GB instead of +2.6 GB).

    Returns
    -------
    (mask, ThresholdReport, BrickReport)

    Raises
    ------
    InputError
        As `threshold` when the window selects nothing, and for bad filter settings.
    """
    import SimpleITK as sitk

    _check_denoise(median_radius, time_step, iterations)
    if image.GetDimension() != 3:
        raise InputError(f"the image is {image.GetDimension()}-D; a 3-D volume is needed.")
    if lower is None and upper is None:
        raise InputError("give an intensity window (lower and/or upper) or an automatic method (--auto).")
    view = sitk.GetArrayViewFromImage(image)
    lo_seen, hi_seen = float(view.min()), float(view.max())
    lower = lo_seen if lower is None else float(lower)
    upper = hi_seen if upper is None else float(upper)
    guard = lower - 0.05 * max(lower - lo_seen, 0.0)
    margin_vox = 0
    if marker_lower is not None and hi_seen < marker_lower:
        marker_lower = None  # no voxel, smoothed or not, can be that bright
    if marker_lower is not None:
        margin = _marker_margin_mm(image, marker_margin_mm)
        margin_vox = max(_ball_radius_voxels(image, margin)) if margin > 0 else 0
    halo = int(median_radius) + int(iterations) + margin_vox

    def chain(sub):
        # one ITK thread per filter: `brickwise` runs two bricks at a time
        out = denoise(sub, median_radius, time_step, iterations, threads=1)
        mask = _filter(sitk.BinaryThresholdImageFilter, 1, LowerThreshold=lower, UpperThreshold=upper,
                       InsideValue=1, OutsideValue=0).Execute(out)
        if marker_lower is not None:
            mask = remove_markers(mask, out, marker_lower, marker_margin_mm, threads=1)
        return mask

    # Where the median can reach the guard: where a majority of its neighbourhood does (the
    # raw maximum would not do: with Gaussian noise some voxel of every brick lies 4-5 sigma
    # out). Flagged on a coarse grid of 4-voxel cells, so a brick's test is a lookup.
    reachable = _majority_at_least(view, guard, int(median_radius))
    cell = 4
    padded = [(-n) % cell for n in reachable.shape]
    reachable = np.pad(reachable, [(0, p) for p in padded])
    coarse = reachable.reshape(reachable.shape[0] // cell, cell, reachable.shape[1] // cell, cell,
                               reachable.shape[2] // cell, cell).any(axis=(1, 3, 5))
    del reachable

    def can_reach_window(block, lo, hi):
        return bool(coarse[lo[0] // cell:-(-hi[0] // cell), lo[1] // cell:-(-hi[1] // cell),
                           lo[2] // cell:-(-hi[2] // cell)].any())

    arr, bricks = brickwise(image, chain, halo, can_reach_window, brick, progress=progress, what="denoising")
    if not arr.any():
        raise _empty_window(lower, upper, lo_seen, hi_seen)
    return (_as_mask_image(arr, image), ThresholdReport(lower, upper, "window", (lo_seen, hi_seen)), bricks)


@dataclass
class ThresholdReport:
    lower: float
    upper: float
    method: str  # "window" | "otsu" | "multiotsu"
    intensity_range: tuple  # (min, max) seen in the image


def threshold(image, lower=None, upper=None, auto: str | None = None, classes: int = 3):
    """Binary mask of an intensity window, given or automatic (scikit-image's Otsu/multi-Otsu).

    With ``auto="otsu"`` the window is [otsu, max]; with ``"multiotsu"`` the top class of
    ``classes`` classes. Returns (mask, ThresholdReport).

    Raises
    ------
    InputError
        When the window selects nothing: the message gives the intensity range seen.
    """
    import SimpleITK as sitk

    arr = sitk.GetArrayViewFromImage(image)
    lo_seen, hi_seen = float(arr.min()), float(arr.max())
    if auto is not None:
        from skimage import filters

        sample = arr.ravel()[:: max(1, arr.size // 2_000_000)]
        if auto == "otsu":
            t = float(filters.threshold_otsu(sample))
        elif auto == "multiotsu":
            t = float(filters.threshold_multiotsu(sample, classes=classes)[-1])
        else:
            raise InputError(f"unknown automatic threshold {auto!r}; use 'otsu' or 'multiotsu'.")
        lower = t if lower is None else lower
        upper = hi_seen if upper is None else upper
        method = auto
    else:
        if lower is None and upper is None:
            raise InputError("give an intensity window (lower and/or upper) or an automatic method (--auto).")
        lower = lo_seen if lower is None else float(lower)
        upper = hi_seen if upper is None else float(upper)
        method = "window"
    mask = sitk.BinaryThreshold(image, float(lower), float(upper), 1, 0)
    if not sitk.GetArrayViewFromImage(mask).any():
        raise _empty_window(lower, upper, lo_seen, hi_seen)
    return mask, ThresholdReport(float(lower), float(upper), method, (lo_seen, hi_seen))


def remove_markers(mask, image, marker_lower: float, margin_mm: float | None = None,
                   threads: int | None = None):
    """Take registration markers (voxels brighter than ``marker_lower``, sand/clay beads) and
    a margin around them (default one voxel: their blurred rims) out of a tissue mask."""
    import SimpleITK as sitk

    mask = sitk.Cast(mask > 0, sitk.sitkUInt8)
    markers = _filter(sitk.BinaryThresholdImageFilter, threads, LowerThreshold=float(marker_lower),
                      UpperThreshold=1e30, InsideValue=1, OutsideValue=0).Execute(image)
    if not sitk.GetArrayViewFromImage(markers).any():
        return mask
    margin = _marker_margin_mm(image, margin_mm)
    if margin > 0:
        markers = _filter(sitk.BinaryDilateImageFilter, threads, KernelRadius=_ball_radius_voxels(image, margin),
                          KernelType=sitk.sitkBall).Execute(markers)
    return mask & (markers == 0)


def _marker_margin_mm(image, margin_mm: float | None) -> float:
    return min(image.GetSpacing()) if margin_mm is None else float(margin_mm)


def _ball_radius_voxels(image, radius_mm: float):
    return [max(1, int(round(radius_mm / s))) for s in image.GetSpacing()]


def clean_mask(mask, opening_mm: float = 0.0, closing_mm: float = 0.0, seed_mm=None,
               fill_holes: bool = False, brick: int = BRICK):
    """Morphological opening / closing with a ball (radius in mm), then the component that
    holds the seed point (physical mm), or the largest one; holes filled optionally.

    Raises
    ------
    InputError
        When the seed lies outside the image or outside the foreground.
    """
    import SimpleITK as sitk

    out = sitk.Cast(mask > 0, sitk.sitkUInt8)
    if closing_mm > 0 or opening_mm > 0:
        # Brick by brick where there is foreground (see `brickwise`): the same result, and
        # most of a valve's volume is background.
        close_r = _ball_radius_voxels(out, closing_mm) if closing_mm > 0 else None
        open_r = _ball_radius_voxels(out, opening_mm) if opening_mm > 0 else None
        halo = 2 * (max(close_r) if close_r else 0) + 2 * (max(open_r) if open_r else 0)

        def morphology(sub):
            if close_r:
                sub = _filter(sitk.BinaryMorphologicalClosingImageFilter, 1, KernelRadius=close_r,
                              KernelType=sitk.sitkBall).Execute(sub)
            if open_r:
                sub = _filter(sitk.BinaryMorphologicalOpeningImageFilter, 1, KernelRadius=open_r,
                              KernelType=sitk.sitkBall).Execute(sub)
            return sub

        arr, _ = brickwise(out, morphology, halo, lambda block, lo, hi: bool(block.any()), brick)
        out = _as_mask_image(arr, out)
    if not sitk.GetArrayViewFromImage(out).any():
        raise InputError(f"nothing is left after opening with a {opening_mm} mm ball; use a smaller radius.")
    cc = sitk.ConnectedComponent(out)
    del out
    if seed_mm is not None:
        idx = cc.TransformPhysicalPointToIndex(tuple(float(v) for v in seed_mm))
        if any(i < 0 or i >= n for i, n in zip(idx, cc.GetSize())):
            raise InputError(f"the seed point {tuple(seed_mm)} mm lies outside the image; give a point on the valve.")
        label = cc[idx]
        if label == 0:
            raise InputError(f"the seed point {tuple(seed_mm)} mm (voxel {idx}) is not in the foreground after "
                             "thresholding; move it onto the leaflet or widen the window.")
        out = sitk.Cast(cc == label, sitk.sitkUInt8)
    else:
        relabel = sitk.RelabelComponent(cc, sortByObjectSize=True)
        out = sitk.Cast(relabel == 1, sitk.sitkUInt8)
    if fill_holes:
        out = sitk.BinaryFillhole(out)
    return out


@dataclass
class SegmentResult:
    mesh: Mesh
    mask: object
    threshold: ThresholdReport
    report: dict


def segment(image, lower=None, upper=None, auto=None, median_radius: int = 1, time_step: float = 0.001,
            iterations: int = 10, opening_mm: float = 0.0, closing_mm: float = 0.0, seed_mm=None,
            fill_holes: bool = False, smoothing_iterations: int = 20, pass_band: float = 0.1,
            target_triangles: int | None = None, marker_lower: float | None = None,
            progress=None) -> SegmentResult:
    """The image chain: denoise -> threshold -> clean up -> surface (thesis Ch. 3 B).

    With ``marker_lower`` (default: the window's upper limit, when one is given) voxels
    brighter than it are markers and are taken out with a one-voxel margin before the
    morphology; a closing then fills the dents they leave.
    """
    report = progress or (lambda f, m="": None)
    report(0.0, "denoising")
    if marker_lower is None and upper is not None:
        marker_lower = upper
    bricks = None
    if auto is None:
        # A given window: denoise, threshold and marker removal brick by brick, only where
        # the window can be reached (`denoised_mask`).
        mask, thr, bricks = denoised_mask(image, lower, upper, median_radius, time_step, iterations,
                                          marker_lower, progress=lambda f, m="": report(0.5 * f, m))
    else:
        # An automatic window needs the whole denoised histogram first.
        smooth = denoise(image, median_radius, time_step, iterations)
        report(0.4, "thresholding")
        mask, thr = threshold(smooth, lower, upper, auto)
        if marker_lower is not None:
            mask = remove_markers(mask, smooth, marker_lower)
        del smooth  # the largest intermediate: free it before the morphology
    report(0.5, "morphology and components")
    cleaned = clean_mask(mask, opening_mm, closing_mm, seed_mm, fill_holes)
    report(0.7, "surface")
    mesh = mask_surface(cleaned, smoothing_iterations, pass_band, target_triangles)
    report(1.0, "done")
    summary = {"threshold": thr.__dict__, "voxels": int(__import__("SimpleITK").GetArrayViewFromImage(cleaned).sum()),
               "triangles": mesh.n_faces}
    if bricks is not None:
        summary["denoised_bricks"] = bricks.__dict__
    return SegmentResult(mesh, cleaned, thr, summary)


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
    view = sitk.GetArrayViewFromImage(mask)
    if not view.any():
        raise InputError("the mask is empty: no voxel is inside; check the label or threshold.")
    # One voxel of background padding so the surface closes at the volume's faces (one
    # uint8 copy, which VTK then reads without copying again).
    arr = np.zeros(tuple(n + 2 for n in view.shape), np.uint8)
    arr[1:-1, 1:-1, 1:-1] = view != 0
    del view
    img = vtkImageData()
    img.SetDimensions(arr.shape[2], arr.shape[1], arr.shape[0])
    img.SetOrigin(-1.0, -1.0, -1.0)  # index coordinates, padding included
    img.SetSpacing(1.0, 1.0, 1.0)
    img.GetPointData().SetScalars(ns.numpy_to_vtk(arr.ravel(), deep=False))
    fe = vtkFlyingEdges3D()
    fe.SetInputData(img)
    fe.SetValue(0, 0.5)
    fe.ComputeNormalsOff()
    fe.ComputeGradientsOff()
    fe.ComputeScalarsOff()
    fe.Update()
    poly = fe.GetOutput()
    del img, arr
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


def label_surfaces(label_map, labels: dict | None = None, largest_piece: bool = True, progress=None,
                   **kwargs) -> dict:
    """One surface per label: {name: Mesh} from a label map and a {name: value} table.

    Without a table every nonzero label gets the name "label_<value>". With
    ``largest_piece`` only the largest connected piece of each label is kept (islands of
    a manual segmentation are dropped).
    """
    import SimpleITK as sitk

    if isinstance(label_map, LabelMap):
        labels = labels or label_map.labels
        label_map = label_map.image
    if labels is None:
        values = np.unique(sitk.GetArrayViewFromImage(label_map))
        labels = {f"label_{int(v)}": int(v) for v in values if v != 0}
    out = {}
    for i, (name, value) in enumerate(labels.items()):
        if progress:
            progress(i / len(labels), name)
        mesh = label_surface(label_map, value, **kwargs)
        out[name] = mesh.split_components()[0] if largest_piece else mesh
    if progress:
        progress(1.0, "done")
    return out
