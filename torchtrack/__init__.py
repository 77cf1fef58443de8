"""torchtrack: batched multi-hypothesis, multi-view body tracking from silhouettes.

The public API; conventions are stated in ``torchtrack.body.model`` (world, poses) and
``torchtrack.geometry.camera`` (cameras)."""
from torchtrack.body import BodyModel, DofSet, forward_kinematics, point_jacobian
from torchtrack.checks import InputError
from torchtrack.fit.render import render_silhouettes, silhouette_error
from torchtrack.fit.tracker import Tracker, TrackerConfig
from torchtrack.geometry.camera import Cameras
from torchtrack.io.sequence import Sequence
from torchtrack.io.track import Track, read_track, write_track
from torchtrack.metrics import evaluate
from torchtrack.pipeline import track_sequence

__all__ = ["BodyModel", "DofSet", "forward_kinematics", "point_jacobian", "Cameras", "InputError", "Sequence",
           "Track", "read_track", "write_track", "evaluate", "track_sequence", "render_silhouettes",
           "silhouette_error", "Tracker", "TrackerConfig"]
