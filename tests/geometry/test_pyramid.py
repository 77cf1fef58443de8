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
