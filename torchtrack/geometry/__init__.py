"""Cameras and images: projection with distortion and its Jacobian (``camera``), the masks'
scale pyramid (``pyramid``), and the visual hull of several views (``hull``)."""
