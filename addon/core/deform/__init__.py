"""Deform: how the markers move the mesh. Mesh geometry (meshgeom), the paper's fp-NN clusters and
falloffs (weights), seam-free surface weights (surface_weights) and the linear blend of the
markers' offsets with its shape-key scales (lbs)."""
