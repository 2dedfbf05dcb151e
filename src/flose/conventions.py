"""The conventions of Flose, written once. Every module follows them; none restates them.

Frames and poses
    A pose ``(R, t)`` maps model coordinates to camera coordinates: ``x_cam = R @ x_model + t``.
    ``R`` is a 3x3 rotation; flattened (BOP JSON/CSV) it is row-major. ``t`` is in millimetres.
    The camera frame is OpenCV's: x right, y down, z forward (into the scene).

Units
    Millimetres for every length at every public boundary: model vertices, translations, depth,
    diameters, MSSD. Depth PNGs store ``uint16`` values; ``depth_mm = png * depth_scale``.
    Metres appear only inside a library that insists on them, converted at that call.

Images
    Pixel ``(u, v)`` = (column, row). Integer pixel coordinates are pixel *centres* (OpenCV):
    the ray of pixel ``(u, v)`` is ``K^-1 @ [u, v, 1]``. ``K`` is 3x3 (row-major when flattened).
    Images are ``(H, W)`` or ``(H, W, 3)`` numpy arrays, RGB order, ``uint8``.

Flow time
    Data at ``t = 0``, Gaussian noise at ``t = 1`` (Rectified Point Flow convention).
    ``X(t) = (1 - t) X(0) + t X(1)``; target velocity ``v = X(1) - X(0)``; sampling integrates
    from ``t = 1`` down to ``t = 0``: ``X <- X - dt * v_hat``.

Normalisation
    Point clouds fed to the networks are centred and divided by the object diameter; the inverse
    is applied in exactly one place (``flose.samples``).
"""

from __future__ import annotations

#: BOP 2019 evaluation constants (bop_toolkit ``scripts/eval_bop19_pose.py``).
VSD_DELTA_MM = 15.0
#: ``np.arange(0.05, 0.51, 0.05)`` exactly, as the toolkit computes them (float64 values).
BOP_THRESHOLDS = [0.05, 0.1, 0.15000000000000002, 0.2, 0.25, 0.3, 0.35000000000000003, 0.4, 0.45, 0.5]
VSD_TAUS = BOP_THRESHOLDS
VSD_CORRECT_TH = BOP_THRESHOLDS
MSSD_CORRECT_TH = BOP_THRESHOLDS
MSPD_CORRECT_TH = [5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0, 45.0, 50.0]
MAX_SYM_DISC_STEP = 0.01
#: MSPD thresholds are in pixels of a 640-px-wide image; errors are scaled by 640 / width.
MSPD_REFERENCE_WIDTH = 640
