"""Reading and writing: sequences (``sequence``), calibrations of other tools (``calibration``
with ``easymocap``, ``pose2sim``, ``opencv_xml``, brought to torchtrack's world by ``world``),
every calibration checked by ``camera_checks``, tracks (``track``: track.json and the exports) and the
formats they export to (``bvh``, ``trc``, ``c3d``, EasyMocap keypoints); every file written through
``outputs`` (atomic, refused targets, the output folder's lock). None of them knows about the tracker."""
