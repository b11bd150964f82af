"""Numerical tolerances of the runtime, in one place."""

#: below this θ² (rad²) Rodrigues' coefficients use their Taylor series (error < 1e-17)
SMALL_ANGLE_SQ = 1e-3

#: z-buffer cell size as a fraction of the median 3D grid edge length
ZBUFFER_CELL_EDGES = 0.5

#: depth-test slack of the z-buffer visibility, in buffer cells (cell = median grid edge, mm)
ZBUFFER_TOLERANCE_CELLS = 1.0

#: cap on the slope |n_xy| / n_z used to widen the z-buffer slack near silhouettes
ZBUFFER_SLOPE_CAP = 4.0

#: barycentric slack when rasterising triangles into the z-buffer (closes cracks on edges)
ZBUFFER_BARY_SLACK = 1e-6

#: minimum number of usable landmarks for fit_landmarks
MIN_LANDMARKS = 4

#: smallest RMS extent (px) of the usable landmarks along their minor axis for fit_landmarks
#: (below it they are all at one point or on one line: no scale or pose fits them)
MIN_SPREAD_PX = 0.5


#: fit_landmarks with the jaw contour: the starts whose fixed-point cost is within this factor
#: of their image's best go on to the contour rounds (the rest cannot win: on 600 300-W
#: training faces the fits with and without this pruning were equal to 1.4e-15 in cost; a
#: factor 1 (the best start only) lost the optimum on 6 of them)
CONTOUR_START_COST_RATIO = 1.5
