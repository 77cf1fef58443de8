"""A view's background and its foreground, in OpenCV operations.

The background is given (``silhouettes.extract`` builds it from a plate or the recording and
repairs it where the person is not); while masks are made, ``Background.update`` keeps learning
the pixels that the subject does not cover: slowly where they are background, which follows auto
exposure and drifting light, and fast where they were foreground that no other camera supports
(a ghost of the person left in the background where they stood, a bystander who left).

The foreground of a frame (``Background.foreground`` at a reduced size, ``Background.at`` at full
size along the outline): its global colour balance is matched to the background's (per channel
the median ratio over a sparse grid of pixels: auto exposure and auto white balance), the colour
distance is the Euclidean distance of the BGR values, and the threshold is ``threshold`` or
automatically 0.35 times the median distance of the pixels above the noise floor (4 times the
median distance, at least 18 grey levels), so that an edge pixel less than a third covered by the
person, as optical blur leaves it, stays background. A pixel darker than the background by a
factor in [0.3, 0.92] with the same chromaticity is a shadow (Cucchiara et al.'s rule in
normalized RGB), not foreground.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

AGREE = 30            # grey levels: two pixels within this of each other (max channel) agree
PLATE_WRONG = 0.05    # a plate pixel agreeing with fewer of the samples than this fraction is repaired ...
RARELY = 0.25         # (its soft edges: pixels agreeing with fewer than this fraction)
SAMPLES_STABLE = 0.5  # ... where at least this fraction of the samples agree with their median, ...
CHANGES = 0.1         # a pixel where this fraction of consecutive samples differ moves
RING, MOVING = 0.03, 0.05   # a region with over 5 % of the pixels within 3 % of the image height around it moving
CLEAR = 2.0           # ... is kept unless the plate's edges along its rim are this many times the samples'
EDGE_BAND = 3         # pixels each side of a region's rim where plate and recording are compared for edges
SLOW, FAST = 0.02, 0.25   # update rates of uncovered background, and of rejected foreground
SQUARES = (np.arange(256, dtype=np.float32) ** 2)[None]   # a grey-level difference's square, by table
SPARSE = 8            # the brightness gain and the automatic threshold read every 8th row and column


def temporal_median(frames: list[np.ndarray]) -> np.ndarray:
    """Per-pixel median of a few (H, W, 3) uint8 frames, row block by row block (memory)."""
    stack = np.stack(frames)
    out = np.empty(stack.shape[1:], np.uint8)
    for r in range(0, stack.shape[1], 256):
        out[r:r + 256] = np.median(stack[:, r:r + 256], axis=0)
    return out


def agreement(frames: list[np.ndarray], reference: np.ndarray) -> np.ndarray:
    """Fraction of ``frames`` (H, W, 3) uint8 whose pixel agrees with ``reference``'s -> (H, W) float32."""
    count = np.zeros(reference.shape[:2], np.float32)
    for f in frames:
        d = cv2.absdiff(f, reference)
        count += cv2.max(cv2.max(d[..., 0], d[..., 1]), d[..., 2]) < AGREE
    return count / max(len(frames), 1)


@dataclass
class PlateEvidence:
    """What the samples say of a plate: plate (H, W, 3) uint8 (the samples brightness matched to
    it);  wrong (H, W) uint8: pixels that agree with almost none of the samples (``PLATE_WRONG``)
    while the samples agree with each other (``SAMPLES_STABLE``): something there when the plate
    was taken has left -- or a person stands still there in every sample;  moving (H, W) uint8:
    pixels where consecutive samples differ in ``CHANGES`` of the pairs at least;  known (H, W)
    uint8: around the pixels that agree with almost no sample, where ``median`` (H, W, 3) uint8,
    the samples' median, is computed (0 elsewhere);  rarely (H, W) uint8: pixels that agree
    with few samples (``RARELY``), how far a repaired region's soft edges may reach."""
    plate: np.ndarray
    wrong: np.ndarray
    moving: np.ndarray
    known: np.ndarray
    median: np.ndarray
    rarely: np.ndarray

    def repaired(self, where: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The plate with the ``wrong`` pixels of ``where`` (H, W) uint8, and the soft edges
        around them, taken from the samples' median -> ((H, W, 3) uint8, the pixels taken (H, W) uint8)."""
        grown = cv2.dilate(self.wrong & where, np.ones((9, 9), np.uint8)) & self.known & self.rarely
        out = self.plate.copy()
        out[grown > 0] = self.median[grown > 0]
        return out, grown

    def left(self) -> np.ndarray:
        """The ``wrong`` regions that show, in the plate, something that has left: (H, W) uint8.

        Plate and recording differ there in every sample, so one of them shows an object that the
        other does not: a person who stood there when the plate was taken, or a person standing
        still in every sample. An object has an outline where the background around it does not
        continue: the region is taken for something that left where the plate's edges along its
        rim are stronger than the samples' median's (``EDGE_BAND`` pixels each side) -- and where
        nothing moves around it (``MOVING`` of the pixels within ``RING`` of the image height):
        next to a moving person, it may be that person's still part -- unless the plate's edges
        are ``CLEAR`` times the median's (the recording moves beside an outline it does not have)."""
        n, labels, stats, _ = cv2.connectedComponentsWithStats(self.wrong, connectivity=8)
        if n <= 1:
            return np.zeros_like(self.wrong)
        band = cv2.morphologyEx(self.wrong, cv2.MORPH_GRADIENT, np.ones((2 * EDGE_BAND + 1,) * 2, np.uint8))
        band &= self.known                                     # where the median is computed
        owner = cv2.dilate(labels.astype(np.float32), np.ones((2 * EDGE_BAND + 1,) * 2, np.uint8)).astype(np.int64)
        edges = [_edges(image) for image in (self.plate, self.median)]
        at = band > 0
        count = np.bincount(owner[at], minlength=n)
        plate_edges = np.bincount(owner[at], weights=edges[0][at], minlength=n)
        median_edges = np.bincount(owner[at], weights=edges[1][at], minlength=n)
        left = (plate_edges > median_edges) & (count > 0)
        ring = max(9, int(RING * self.wrong.shape[0])) | 1
        # each region's ring: the pixels its dilation reaches (where rings meet, the higher label's)
        grown = cv2.dilate(labels.astype(np.float32), np.ones((ring, ring), np.uint8)).astype(np.int64)
        in_ring = (grown > 0) & (self.wrong == 0)
        area = np.bincount(grown[in_ring], minlength=n)
        moving = np.bincount(grown[in_ring & (self.moving > 0)], minlength=n)
        left &= (moving < MOVING * np.maximum(area, 1)) | (plate_edges > CLEAR * median_edges)
        left[0] = False
        return left.astype(np.uint8)[labels]


def _edges(image: np.ndarray) -> np.ndarray:
    """Gradient magnitude of a colour image (H, W, 3) uint8, the largest over its channels -> (H, W) float32."""
    out = np.zeros(image.shape[:2], np.float32)
    for c in cv2.split(image):
        gx = cv2.Sobel(c, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(c, cv2.CV_32F, 0, 1, ksize=3)
        out = np.maximum(out, cv2.magnitude(gx, gy))
    return out


def plate_evidence(plate: np.ndarray, samples: list[np.ndarray]) -> PlateEvidence:
    """``PlateEvidence`` of a plate (H, W, 3) uint8 from samples spread over the recording."""
    samples = [scaled(s, 1 / np.maximum(colour_gains(s, plate), 1e-3)) for s in samples]
    agree = agreement(samples, plate)
    seldom = (agree < PLATE_WRONG).astype(np.uint8)
    grown = cv2.dilate(seldom, np.ones((9, 9), np.uint8))
    ys, xs = np.nonzero(grown)
    median = np.zeros_like(plate)
    there = np.stack([s[ys, xs] for s in samples])                    # (S, N, 3): the samples there
    middle = np.median(there, axis=0).astype(np.uint8)
    median[ys, xs] = middle
    near = cv2.absdiff(there.reshape(len(samples), -1), np.tile(middle.reshape(1, -1), (len(samples), 1)))
    near = near.reshape(there.shape).max(-1) < AGREE
    wrong = np.zeros(plate.shape[:2], np.uint8)
    wrong[ys, xs] = near.mean(0) >= SAMPLES_STABLE
    wrong &= seldom
    changes = np.zeros(plate.shape[:2], np.float32)
    for a, b in zip(samples[:-1], samples[1:]):
        d = cv2.absdiff(a, b)
        changes += cv2.max(cv2.max(d[..., 0], d[..., 1]), d[..., 2]) >= AGREE
    moving = (changes >= CHANGES * max(len(samples) - 1, 1)).astype(np.uint8)
    return PlateEvidence(plate, wrong, moving, grown, median, (agree < RARELY).astype(np.uint8))


def colour_gains(frame: np.ndarray, reference: np.ndarray, step: int = 2 * SPARSE) -> np.ndarray:
    """The global gains of ``frame`` relative to ``reference`` (both (H, W, 3) BGR), per channel:
    the median ratio over the pixels on every ``step``-th row and column bright enough in every
    channel to measure (the person is a minority of them) -> (3,) float32 (1 where none is)."""
    f, r = frame[::step, ::step], reference[::step, ::step]
    ok = cv2.min(cv2.min(r[..., 0], r[..., 1]), r[..., 2]).reshape(-1) > 12
    if not ok.any():
        return np.ones(3, np.float32)
    ratios = f.reshape(-1, 3)[ok].astype(np.float32) / r.reshape(-1, 3)[ok].astype(np.float32)
    return np.median(np.ascontiguousarray(ratios.T), axis=1).astype(np.float32)


LEVELS = np.arange(256, dtype=np.float64)[:, None]


def scaled(image: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 with each channel multiplied by its gain (3,), rounded and saturated (by
    a table of the 256 levels per channel: ``cv2.multiply``'s values, a quarter of its time)."""
    table = np.clip(np.rint(LEVELS * np.asarray(gains, np.float64)), 0, 255).astype(np.uint8)
    return cv2.LUT(image, table[None])


def shrink(image: np.ndarray, c: int) -> np.ndarray:
    """(H, W, ...) -> (H // c, W // c, ...): the means of c x c blocks (the last H % c rows and
    W % c columns dropped); ``image`` itself for c = 1."""
    if c == 1:
        return image
    H, W = image.shape[:2]
    # halving, bilinear interpolation is the 2 x 2 mean, and faster than OpenCV's INTER_AREA
    return cv2.resize(image[:H - H % c, :W - W % c], (W // c, H // c),
                      interpolation=cv2.INTER_LINEAR if c == 2 else cv2.INTER_AREA)


def expand(mask: np.ndarray, size: tuple[int, int], c: int) -> np.ndarray:
    """A mask (h, w) at 1/c -> (H, W) = ``size``, each pixel a c x c block, 0 past h c and w c."""
    if c == 1 and mask.shape == tuple(size):
        return mask
    h, w = mask.shape
    big = cv2.resize(mask, (w * c, h * c), interpolation=cv2.INTER_NEAREST)
    if big.shape == tuple(size):
        return big
    out = np.zeros(size, mask.dtype)
    out[:h * c, :w * c] = big
    return out


ONES = np.ones(3, np.float32)
CHROMA = 0.035        # a shadow's normalized RGB is within this of its background's


def _shadows(fp: np.ndarray, bp: np.ndarray) -> np.ndarray:
    """Which of N pixels (N, 3) float32 of a frame are shadows on their background's (N, 3)
    float32: darker by a factor in [0.3, 0.92] with the same chromaticity (``CHROMA``) -> (N,) bool."""
    sf, sb = fp @ ONES + 1e-3, bp @ ONES + 1e-3
    ratio = sf / sb
    out = (ratio > 0.3) & (ratio < 0.92)
    dark = np.flatnonzero(out)
    d = np.take(fp, dark, axis=0) / sf[dark, None] - np.take(bp, dark, axis=0) / sb[dark, None]
    out[dark] = np.einsum("ij,ij->i", d, d) < CHROMA ** 2
    return out


class Background:
    """The background of one view, at full size and at 1/``coarse`` (where most of a frame's
    foreground is decided; full size only along its outline, ``at``).

    image (H, W, 3) uint8 BGR (read only until the first ``update``, which copies it and keeps
    a float32 ``model`` of it: a background that never learns costs no full-size copies);  small
    (H // coarse, W // coarse, 3) uint8, its block means (given, or made by ``shrink``);  threshold:
    the colour distance (0-441) above which a pixel is foreground, 0 = automatic;  shadows:
    whether shadow pixels are excluded."""

    def __init__(self, image: np.ndarray, threshold: float = 0.0, shadows: bool = True, coarse: int = 1,
                 small: np.ndarray | None = None):
        self.coarse = coarse
        self.image = image
        self.model: np.ndarray | None = None
        self.small = shrink(self.image, coarse) if small is None else small
        self.sparse = np.ascontiguousarray(self.image[::SPARSE, ::SPARSE])   # where gain and threshold are read
        self.threshold, self.shadows = threshold, shadows

    def foreground(self, frame: np.ndarray, box: tuple[int, int, int, int]) -> tuple[np.ndarray, float, np.ndarray]:
        """Where ``frame`` (H, W, 3) uint8 differs from the background by more than the threshold
        (colour balance matched, shadows excluded) within ``box`` (x, y, w, h, multiples of
        ``coarse``) at 1/``coarse`` -> ((h // coarse, w // coarse) uint8 {0, 1}, the threshold of
        the colour distance, the gains (3,)). Gains and threshold are read on a sparse grid of the
        whole image."""
        c = self.coarse
        fs, bs = np.ascontiguousarray(frame[::SPARSE, ::SPARSE]), self.sparse
        gain = colour_gains(fs, bs, 2)             # every 16th pixel: 8000 of a 2-megapixel image
        x, y, w, h = box
        f = shrink(frame[y:y + h, x:x + w], c)
        b = scaled(self.small[y // c:(y + h) // c, x // c:(x + w) // c], gain)
        sq = cv2.transform(cv2.LUT(cv2.absdiff(f, b), SQUARES), np.ones((1, 3), np.float32))
        threshold = self.threshold
        if not threshold:                          # from the whole image, whatever the box
            d = cv2.absdiff(fs, scaled(bs, gain))
            sparse = np.sqrt(cv2.transform(cv2.LUT(d, SQUARES), np.ones((1, 3), np.float32)))
            floor = max(18.0, 4.0 * float(np.median(sparse)))             # above the sensor noise
            above = sparse[sparse > floor]
            threshold = max(floor, 0.35 * float(np.median(above))) if above.size else floor
        mask = (sq > threshold ** 2).view(np.uint8)
        if self.shadows:                           # tested where the distance makes foreground
            at = np.flatnonzero(mask)
            dark = _shadows(np.take(f.reshape(-1, 3), at, axis=0).astype(np.float32),
                            np.take(b.reshape(-1, 3), at, axis=0).astype(np.float32))
            mask.reshape(-1)[at[dark]] = 0
        return mask, threshold, gain

    def at(self, frame: np.ndarray, index: np.ndarray, gain: np.ndarray, threshold: float) -> np.ndarray:
        """Whether the full-size pixels ``index`` (N,) int (flat, row-major) of ``frame`` (H, W, 3)
        uint8 are foreground (``foreground``'s rule at full size, with its gains (3,) and threshold)
        -> (N,) uint8 {0, 1}."""
        fp = np.take(frame.reshape(-1, 3), index, axis=0).astype(np.float32)     # (take: 2.5x [index])
        table = np.minimum(np.rint(LEVELS.astype(np.float32) * gain.astype(np.float32)), 255).astype(np.uint8)
        bp = cv2.LUT(np.take(self.image.reshape(-1, 3), index, axis=0)[None], table[None])[0].astype(np.float32)
        d = fp - bp
        out = np.einsum("ij,ij->i", d, d) > threshold ** 2
        if self.shadows and out.any():
            out[out] = ~_shadows(fp[out], bp[out])
        return out.astype(np.uint8)

    def update(self, frame: np.ndarray, subject: np.ndarray, rejected: np.ndarray,
               box: tuple[int, int, int, int]) -> None:
        """Learn the pixels of ``box`` (x, y, w, h, multiples of ``coarse``: where foreground
        is searched; elsewhere the gain follows the brightness) that the subject does not cover:
        ``SLOW`` where the frame is background, ``FAST`` where it was foreground that no other
        view supports (``rejected``). frame (H, W, 3) uint8; subject, rejected (h // coarse,
        w // coarse) uint8 {0, 1}, the box's at 1/``coarse``."""
        c = self.coarse
        x, y, w, h = box
        free = cv2.dilate(subject, np.ones((15 // c | 1,) * 2, np.uint8)) == 0
        if self.model is None:
            self.model = self.image.astype(np.float32)
            self.image = self.image.copy()
            if c == 1:
                self.small = self.image                        # ``shrink`` by 1 is the image itself
        model = self.model[y:y + h, x:x + w]                   # a view: learnt in place
        f = frame[y:y + h, x:x + w]
        for m, rate in ((free & (rejected == 0), SLOW), (free & (rejected > 0), FAST)):
            if m.any():                                        # (most frames reject nothing)
                cv2.accumulateWeighted(f, model, rate, mask=expand(m.astype(np.uint8), (h, w), c))
        self.image[y:y + h, x:x + w] = cv2.convertScaleAbs(model)
        self.sparse = np.ascontiguousarray(self.image[::SPARSE, ::SPARSE])
        if c > 1:
            self.small[y // c:(y + h) // c, x // c:(x + w) // c] = shrink(self.image[y:y + h, x:x + w], c)
