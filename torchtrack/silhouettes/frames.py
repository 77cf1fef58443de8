"""The colour frames of a recording folder: ``videos/<view>.<ext>`` or ``images/<view>/``, and
the empty-scene plates in ``background/``."""
from __future__ import annotations

import queue
import threading
from pathlib import Path

import cv2
import numpy as np

from torchtrack.checks import InputError
from torchtrack.silhouettes.background import shrink

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".mpg", ".mpeg", ".m4v", ".wmv", ".webm", ".mts", ".mjpeg")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".pbm")


class Frames:
    """The colour frames of one view: a video file (any container OpenCV reads), an image, or a
    folder of images (sorted by name). ``count`` is the number of frames (-1 if the container
    does not say); iterating yields (H, W, 3) uint8 BGR arrays. ``decoder_threads``: the threads
    a video's decoder may use (0: the backend's choice, one per CPU); where several videos are
    decoded in parallel threads of their own, 1 each avoids oversubscribing the cores (with
    FFmpeg's default, four 1080p videos decoded two at a time on two cores took twice as long)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.decoder_threads = 0
        self._size: tuple[int, int] | None = None
        if self.path.is_dir():
            self.files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self.files:
                raise InputError(f"{self.path}: no images ({', '.join(IMAGE_SUFFIXES)})")
            self.count = len(self.files)
        elif self.path.suffix.lower() in IMAGE_SUFFIXES:
            self.files, self.count = [self.path], 1
        else:
            self.files = None
            cap = self._capture()
            self.count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            self.count = self.count if self.count > 0 else -1
            self.fps = cap.get(cv2.CAP_PROP_FPS)
            cap.release()

    def _capture(self) -> cv2.VideoCapture:
        params = [cv2.CAP_PROP_N_THREADS, self.decoder_threads] if self.decoder_threads else []
        cap = cv2.VideoCapture(str(self.path), cv2.CAP_ANY, params)
        if not cap.isOpened():
            raise InputError(f"{self.path}: OpenCV cannot open this video")
        return cap

    def __iter__(self):
        if self.files is not None:
            for p in self.files:
                img = cv2.imread(str(p), cv2.IMREAD_COLOR)
                if img is None:
                    raise InputError(f"{p}: cannot read this image")
                yield img
            return
        cap = self._capture()
        try:
            while True:
                ok, img = cap.read()
                if not ok:
                    return
                yield img
        finally:
            cap.release()

    @property
    def size(self) -> tuple[int, int]:
        """(H, W) of the frames, read from the first one, decoded once (a container's stated size
        may precede a rotation); InputError if there is none."""
        if self._size is None:
            frames = iter(self)
            first = next(frames, None)
            frames.close()
            if first is None:
                raise InputError(f"{self.path}: no frames")
            self._size = first.shape[:2]
        return self._size

    def sample(self, n: int, c: int = 1) -> list[np.ndarray]:
        """Up to ``n`` frames spread evenly over the source, at 1/c of their size (``shrink``):
        (H // c, W // c, 3) uint8 each. A video's others are grabbed, not converted into images,
        and at c > 1 the full-size images are decoded into one buffer, not kept."""
        step = max(1, self.count // n) if self.count > 0 else 1
        size = self.size

        def small(img: np.ndarray, i: int) -> np.ndarray:
            if img.shape[:2] != size:
                raise InputError(f"{self.path}: frame {i} is {img.shape[1]}x{img.shape[0]}, not {size[1]}x{size[0]}")
            return shrink(img, c)
        if self.files is not None:
            out = [small(img, i) for i, img in enumerate(self) if i % step == 0]
        else:
            out, cap, i, buffer = [], self._capture(), 0, None
            try:
                while cap.grab():
                    if i % step == 0:
                        ok, img = cap.retrieve(buffer)
                        if ok:
                            out.append(small(img, i))
                            buffer = img if c > 1 else None
                    i += 1
            finally:
                cap.release()
        return out[:: max(1, len(out) // n)][:n]


class Prefetch:
    """Iterates ``source`` in a thread of its own, at most ``depth`` items ahead (OpenCV decodes
    without the GIL, so one view's next frames are decoded while the others' are worked on).
    ``next(it, None)`` is None at the end; an exception raised in the thread is raised there,
    in its place. ``close`` stops the thread."""

    _END = object()

    def __init__(self, source, depth: int = 2):
        self.queue: queue.Queue = queue.Queue(depth)
        self.stop = threading.Event()
        self.done = False
        self.thread = threading.Thread(target=self._run, args=(source,), daemon=True)
        self.thread.start()

    def _run(self, source) -> None:
        try:
            for item in source:
                if not self._put((item, None)):
                    return
            self._put((self._END, None))
        except BaseException as e:          # handed to the consumer, raised there
            self._put((self._END, e))

    def _put(self, entry) -> bool:
        while not self.stop.is_set():
            try:
                self.queue.put(entry, timeout=0.1)
                return True
            except queue.Full:
                pass
        return False

    def __iter__(self):
        return self

    def __next__(self):
        if self.done:
            raise StopIteration
        item, error = self.queue.get()
        if item is self._END:
            self.done = True
            if error is not None:
                raise error
            raise StopIteration
        return item

    def close(self) -> None:
        self.stop.set()
        self.thread.join()


def recording_views(src: Path) -> dict[str, Frames]:
    """The views of a recording folder: ``videos/<view>.<ext>`` or ``images/<view>/*``."""
    if (src / "videos").is_dir():
        files = sorted(p for p in (src / "videos").iterdir() if p.suffix.lower() in VIDEO_SUFFIXES)
        views = {p.stem: Frames(p) for p in files}
        where = src / "videos"
    elif (src / "images").is_dir():
        views = {d.name: Frames(d) for d in sorted((src / "images").iterdir()) if d.is_dir()}
        where = src / "images"
    else:
        raise InputError(f"{src}: a recording folder holds videos/<view>.<ext> or images/<view>/ (neither found)")
    if not views:
        raise InputError(f"{where}: no videos ({', '.join(VIDEO_SUFFIXES)}) or image folders")
    return views


def background_frames(src: Path, view: str) -> Frames | None:
    """``background/<view>.<ext>`` (an empty-scene video or image) or ``background/<view>/``."""
    folder = src / "background"
    if not folder.is_dir():
        return None
    if (folder / view).is_dir():
        return Frames(folder / view)
    for p in sorted(folder.iterdir()):
        if p.stem == view and p.suffix.lower() in VIDEO_SUFFIXES + IMAGE_SUFFIXES:
            return Frames(p)
    return None
