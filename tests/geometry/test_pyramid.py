"""The image side of the pyramid (torchtrack.geometry.pyramid): the finest level chosen by the person's size."""
import torch


def test_the_finest_level_keeps_the_smallest_person_tall_enough():
    """``finest_level``: halved while the fewest rows a silhouette spans (over views and frames
    that see someone) stay ``person_px`` at the lower resolution; blank views say nothing."""
    from torchtrack.geometry.pyramid import LOWEST, finest_level
    masks = torch.zeros(2, 3, 1200, 200, dtype=torch.uint8)                       # (F, V, H, W)
    masks[0, 0, 100:750] = 1                                                      # 650 rows
    masks[1, 1, 0:1101] = 1                                                       # 1101 rows
    assert finest_level(masks, 300) == 0.5                                        # 650 / 4 < 300
    assert finest_level(masks, 325) == 0.5 and finest_level(masks, 326) == 1.0
    assert finest_level(masks[1], 275) == 0.25                                    # 1101 / 4 >= 275
    assert finest_level(masks, 1) == LOWEST
    assert finest_level(torch.zeros(2, 50, 50), 10) == 1.0                       # no one seen


def test_the_binary_levels_are_the_area_averages_thresholded_at_a_half():
    """``binary_level``'s integer block counts give exactly ``mask_pyramid(...) > 0.5``, for odd
    sizes (the last row and column dropped at each halving), every level down to 1/32 (counts past
    uint8), leading dimensions kept, and any nonzero value as foreground."""
    import numpy as np

    from torchtrack.geometry.pyramid import binary_level, mask_pyramid
    g = np.random.default_rng(3)
    for shape in [(2, 3, 97, 131), (1, 64, 64)]:
        masks = torch.from_numpy((g.random(shape) < 0.5).astype(np.uint8))      # half the blocks tie at 0.5
        for factor in (1.0, 0.5, 0.25, 0.125, 1 / 16, 1 / 32):
            small = mask_pyramid(masks.reshape(-1, *shape[-2:]), [factor])[0]
            ref = (small > 0.5).to(torch.uint8).reshape(*shape[:-2], *small.shape[-2:])
            assert torch.equal(binary_level(masks, factor), ref), (shape, factor)
            assert torch.equal(binary_level(masks * 255, factor), ref)
