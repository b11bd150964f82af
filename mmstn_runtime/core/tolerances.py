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

#: fit_landmarks with the jaw contour: each round whose jaw choice then changes stops at this
#: relative cost decrease (or the caller's tol, if larger); only once a problem's choice holds does its last round go on to the caller's tol.
#: The choice is re-made after every round anyway, so converging further before it is wasted.
#: On 600 300-W training faces, against converging every round to tol = 1e-6 (the rounds
#: before 2026-12-22; this tolerance then also ended the first fit): 19 instead of 34 LM iterations a face; mean cost -0.15 %, mean error
#: 3.857 against 3.859 px; 30 faces end at a higher cost (at most +3.1 %), 43 at a lower one
#: (up to -16.5 %): the rounds reach another fixed point of the choice, no worse on average.
CONTOUR_ROUND_TOL = 1e-3

#: fit_landmarks with the jaw contour: the first fit (all starts, on the fixed points only)
#: stops at this relative cost decrease (or the caller's tol, if larger): it only has to
#: rank the starts (CONTOUR_START_COST_RATIO, SAME_START_DISTANCE) and place them for the
#: rounds, which converge the kept ones again. On 500 300-W training faces (every 4th), against
#: CONTOUR_ROUND_TOL there (2026-12-22): 5.1 instead of 7.7 iterations of the 4 starts, 24.0
#: instead of 25.3 cost evaluations a face; mean cost -0.02 %; 18 faces changed, none higher
#: by more than 0.4 %, 4 lower by more than 1 % (up to -4.9 %). 3e-2 left one face +5.0 %.
CONTOUR_FIRST_TOL = 1e-2

#: fit_landmarks with the jaw contour: of the starts that go on to the contour rounds, one
#: whose state is within this of a start with a lower cost (max over the rotation matrix's
#: entries, log s, alpha and t in px) is taken for the same fit and dropped (the node choice
#: costs in proportion to the starts). The units are mixed: t's 0.1 px is tighter than the
#: rest (0.1 in R's entries is about 6 degrees), and more so for larger faces in pixels. On
#: those 600 faces: 1.66 instead of 3.92 starts in the rounds; mean cost +0.007 % against
#: keeping them (5 faces higher, at most +2.0 %; none lower).
SAME_START_DISTANCE = 0.1
