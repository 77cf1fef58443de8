"""Searches around the fit: automatic initialization (``init``), the body's dimensions fitted to
several frames (``shapefit``), frame health and recovery (``recovery``), folded limbs and the
end stage's hypotheses (``limbs``), and the coarse E_S scoring of many poses they share
(``scoring``)."""
