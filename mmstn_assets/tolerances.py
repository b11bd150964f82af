"""Every numeric tolerance of the asset pipeline, in one place.

Units: mm for 3D distances, unit-square uv for embedding distances.
"""

#: a grid point further than this from every uv triangle counts as not covered (uv units)
UV_COVERAGE = 1e-9
#: a mirror candidate further than this from the reflected vertex is rejected as a seed (mm);
#: relative to the mean edge length
MIRROR_SEED_EDGE_FRACTION = 0.5
#: iterations of the mirror-plane fit
MIRROR_PLANE_ITERATIONS = 10
#: barycentric coordinates below this are snapped to 0 (they come from points on an edge)
BARYCENTRIC_SNAP = 1e-12
#: the linearity check of remesh: |remesh(model(alpha)) - (mean + basis alpha)| (mm)
LINEARITY_MM = 1e-4
#: rounds of "forget the mirror around faces that do not map to faces, propagate again"
MIRROR_REPAIR_ROUNDS = 4
