"""torchtrack: batched multi-hypothesis, multi-view body tracking from silhouettes.

The public API; conventions are stated in ``torchtrack.body.model`` (world, poses) and
``torchtrack.camera`` (cameras)."""
from .body import BodyModel, DofSet, forward_kinematics, point_jacobian
from .camera import Cameras
from .checks import InputError
from .data.sequence import Sequence
from .export import Track, read_track, write_track
from .metrics import evaluate
from .pipeline import track_sequence
from .render import render_silhouettes, silhouette_error
from .tracker import Tracker, TrackerConfig

__all__ = ["BodyModel", "DofSet", "forward_kinematics", "point_jacobian", "Cameras", "InputError", "Sequence",
           "Track", "read_track", "write_track", "evaluate", "track_sequence", "render_silhouettes",
           "silhouette_error", "Tracker", "TrackerConfig"]
