"""The masks' 1-bit PNG writer (read back exactly by OpenCV, any width), the frames read
ahead in a thread (items in order, the reader's error raised in the consumer) and the samples
of a video at a reduced size."""
import cv2
import numpy as np
import pytest

from torchtrack.checks import InputError
from torchtrack.silhouettes.background import shrink
from torchtrack.silhouettes.frames import Frames, Prefetch
from torchtrack.silhouettes.png import mask_png


@pytest.mark.parametrize("size", [(1, 1), (5, 9), (61, 83), (480, 640)])
def test_mask_png_reads_back_as_written(tmp_path, size):
    mask = (np.random.default_rng(size[1]).random(size) < 0.4).astype(np.uint8)
    (tmp_path / "m.png").write_bytes(mask_png(mask))
    back = cv2.imread(str(tmp_path / "m.png"), cv2.IMREAD_UNCHANGED)
    assert back.shape == size and back.dtype == np.uint8
    assert np.array_equal(back, mask * 255)


def test_prefetch_keeps_order_and_raises_the_readers_error():
    assert list(Prefetch(iter(range(50)), depth=2)) == list(range(50))

    def failing():
        yield 1
        raise InputError("frame 1: cannot read this image")
    it = Prefetch(failing())
    assert next(it) == 1
    with pytest.raises(InputError, match="frame 1"):
        next(it)
    assert next(it, None) is None
    it.close()


@pytest.mark.parametrize("c", [1, 2])
def test_samples_are_the_frames_spread_over_a_video_at_1_over_c(tmp_path, c):
    """``Frames.sample`` keeps only the reduced images (one decoding buffer reused at c > 1):
    each sample is its own frame's ``shrink``, not the buffer's last content."""
    path = tmp_path / "v.avi"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    rng = np.random.default_rng(3)
    for i in range(12):
        out.write(np.full((48, 64, 3), 20 * i, np.uint8) + rng.integers(0, 20, (48, 64, 3), dtype=np.uint8))
    out.release()
    frames = Frames(path)
    assert frames.size == (48, 64)
    decoded = list(frames)
    samples = frames.sample(4, c)
    assert len(samples) == 4
    for sample, full in zip(samples, decoded[::3]):
        assert sample.shape == (48 // c, 64 // c, 3)
        assert np.array_equal(sample, shrink(full, c))


def test_samples_of_another_size_name_the_source(tmp_path):
    folder = tmp_path / "cam"
    folder.mkdir()
    for i, size in enumerate([(48, 64), (48, 64), (40, 64)]):
        cv2.imwrite(str(folder / f"{i:03d}.png"), np.zeros(size + (3,), np.uint8))
    with pytest.raises(InputError, match="cam: frame 2 is 64x40, not 64x48"):
        Frames(folder).sample(3, 2)
