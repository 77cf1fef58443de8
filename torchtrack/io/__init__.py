"""Reading and writing: sequences (``sequence``), calibrations of other tools (``calibration``
with ``easymocap``, ``pose2sim``, ``opencv_xml``, brought to torchtrack's world by ``world``),
tracks (``track``: track.json and the exports) and the formats they export to (``bvh``, ``trc``,
``c3d``, EasyMocap keypoints). None of them knows about the tracker."""
