"""The masks' 1-bit PNG writer (read back exactly by OpenCV, any width) and the frames read
ahead in a thread (items in order, the reader's error raised in the consumer)."""
import cv2
import numpy as np
import pytest

from torchtrack.checks import InputError
from torchtrack.silhouettes.frames import Prefetch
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
