"""Synthetic data with ground truth: a parametric gait (``gait``), MoBo-like silhouette
sequences (``synthesize``) and colour videos with background plates (``recording``)."""
