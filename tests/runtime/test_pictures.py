"""The pictures fit and normalize share (fitting/pictures.py)."""
from __future__ import annotations

import numpy as np
import torch
from PIL import Image


def test_the_grid_thins_out_on_small_faces():
    from mmstn_runtime.fitting.pictures import GRID_LINES, grid_lines

    assert grid_lines(60) == 5 and grid_lines(240) == 20  # one line per 12 px of face
    assert grid_lines(10) == GRID_LINES[0] and grid_lines(2000) == GRID_LINES[1]


def test_contact_sheet_cells_carry_their_names():
    from mmstn_runtime.fitting.pictures import face_cell, named_contact_sheet

    photo = Image.new("RGB", (200, 150), (90, 120, 150))
    pts = np.array([[60.0, 40.0], [120.0, 40.0], [90.0, 100.0]])
    tex = torch.full((3, 16, 16), 0.5)
    cells = [face_cell(photo, pts, np.ones(3, bool), tex, "one"),
             face_cell(photo, pts + 20, np.ones(3, bool), tex, "two")]
    assert cells[0]["crop"].size == (84, 84)  # 1.4 x the 60 px extent
    np.testing.assert_allclose(cells[0]["crop_landmarks"][0], [60 - 48, 40 - 28])  # round(90 - 42), round(70 - 42)
    with_names = np.asarray(named_contact_sheet(cells, cell=40).convert("L"))
    assert with_names.shape == (40 + 14, 2 * 2 * 40)
    label_row = with_names[40:]
    assert (label_row < 100).any(axis=0)[:80].sum() > 3  # text under the first cell
    assert (label_row < 100).any(axis=0)[80:].sum() > 3  # and under the second
