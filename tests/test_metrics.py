"""Metrics (torchtrack.metrics): E_S reused from tracking equals E_S drawn again."""
import torch

from torchtrack.fit.tracker import TrackerConfig
from torchtrack.io.sequence import Sequence
from torchtrack.metrics import evaluate, silhouette_errors
from torchtrack.pipeline import track_sequence
from torchtrack.synth.synthesize import synthesize


def test_tracked_es_equals_es_drawn_again(tmp_path):
    """With ``tracked`` the tracking views' E_S comes from the track just made (nothing drawn
    twice), the other view is drawn: the same numbers as drawing every view from the poses."""
    seq = Sequence.open(synthesize(tmp_path / "s", frames=6, views=["vr03", "vr05", "vr13"], noise=0.5, seed=4))
    track = track_sequence(seq, ["vr03", "vr13"], TrackerConfig(), init="groundtruth")
    drawn = silhouette_errors(seq, track, seq.views)
    reused = silhouette_errors(seq, track, seq.views, tracked=True)
    assert torch.equal(reused[:, [0, 2]], track.es.double())          # vr03, vr13 taken as tracked
    assert torch.equal(reused[:, 1], drawn[:, 1])                     # vr05 drawn
    assert torch.allclose(reused, drawn, atol=2e-4)                   # a pixel or two of float32 rounding
    assert float(drawn.min()) > 0.01                                  # there is something to compare
    a, b = evaluate(seq, track), evaluate(seq, track, tracked=True)
    assert abs(a["es_percent"] - b["es_percent"]) < 0.01 and a["ankle_px_mean"] == b["ankle_px_mean"]
