"""Landmark schemes: iBUG 68 names and the AFLW-21 points derived from them.

A landmark of a source model is either a vertex index or, for derived points, the mean of the
(u, v) positions of a few iBUG points. ``uv`` positions are computed after flattening
(``remesh.landmark_uv``); here we only say *which* points and how they are derived.

iBUG numbering is 1-based as in the 300-W annotation: 1-17 jaw (1 = subject's right),
18-22 right brow, 23-27 left brow, 28-31 nose bridge, 32-36 nostrils, 37-42 right eye,
43-48 left eye, 49-60 outer lips, 61-68 inner lips. "Right" is the subject's right
(image left in a frontal photo).
"""

from __future__ import annotations

IBUG68_NAMES = (
    [f"jaw{i:02d}" for i in range(1, 18)]
    + [f"right_brow{i}" for i in range(1, 6)]
    + [f"left_brow{i}" for i in range(1, 6)]
    + [f"nose_bridge{i}" for i in range(1, 5)]
    + [f"nostril{i}" for i in range(1, 6)]
    + [f"right_eye{i}" for i in range(1, 7)]
    + [f"left_eye{i}" for i in range(1, 7)]
    + [f"outer_lip{i:02d}" for i in range(1, 13)]
    + [f"inner_lip{i}" for i in range(1, 9)]
)
assert len(IBUG68_NAMES) == 68

#: iBUG inner-lip corners a closed-mouth mesh does not map (the SFM: its outer lip corners 49 and
#: 55 are the lateral vertices of the mouth's rim, where inner and outer lip lines meet):
#: (point, corner, inner-lip points), all 1-based; the point is placed in uv at
#: ``corner + INNER_CORNER_T * (mean(inner-lip points) - corner)``.
IBUG68_INNER_CORNERS = ((61, 49, (62, 68)), (65, 55, (64, 66)))
#: measured on the 2,012 300-W training faces (the median projection of 61 on the line from 49
#: to the mean of 62 and 68, and of 65 on 55 -> 64, 66: 0.209 and 0.209): the 2D distance of
#: the placed point to the annotation is 1.8 % of the outer-eye distance at 0.21, 5.1 % at the
#: corner itself (docs/conventions.md)
INNER_CORNER_T = 0.21

#: AFLW-21 in the database's order (feature_id 1..21). "Left"/"right" in AFLW's names are the
#: image's (viewer's) sides, i.e. AFLW "LeftBrow" is the subject's right brow.
#: Each entry: (AFLW name, iBUG points (1-based) whose uv mean defines it; () = unavailable).
AFLW21_FROM_IBUG = (
    ("LeftBrowLeftCorner", (18,)),
    ("LeftBrowCenter", (20,)),
    ("LeftBrowRightCorner", (22,)),
    ("RightBrowLeftCorner", (23,)),
    ("RightBrowCenter", (25,)),
    ("RightBrowRightCorner", (27,)),
    ("LeftEyeLeftCorner", (37,)),
    ("LeftEyeCenter", (38, 39, 41, 42)),  # pupil: mean of the four lid points
    ("LeftEyeRightCorner", (40,)),
    ("RightEyeLeftCorner", (43,)),
    ("RightEyeCenter", (44, 45, 47, 48)),
    ("RightEyeRightCorner", (46,)),
    ("LeftEar", ()),  # not on the face model surface
    ("NoseLeft", (32,)),
    ("NoseCenter", (31,)),  # nose tip
    ("NoseRight", (36,)),
    ("RightEar", ()),
    ("MouthLeftCorner", (49,)),
    ("MouthCenter", (63, 67)),  # between the inner lip midpoints
    ("MouthRightCorner", (55,)),
    ("ChinCenter", (9,)),
)
assert len(AFLW21_FROM_IBUG) == 21
