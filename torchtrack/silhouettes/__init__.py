"""Silhouettes from colour videos (``torchtrack masks``): the frames (``frames``), each view's
background and foreground (``background``), the subject chosen by the cameras together through
a coarse visual hull (``hull``), and the two passes from a recording folder to a sequence
(``extract``)."""
