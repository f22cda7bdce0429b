"""Calibration targets (chessboard, ChArUco, circle grids, test stands, coded groups): their 3-D points and ids.

Every constructor returns a :class:`raycal.observations.Target` (object frame, metres).

Appearance convention (shared with the renderer :mod:`raycal.sim.render` and the detectors in
:mod:`raycal.detect`):

* ``chessboard`` (extra ``cols``, ``rows``, ``spacing`` = s): ``cols × rows`` inner corners,
  ``(cols+1) × (rows+1)`` squares; corner ``id = r·cols + c`` at ``(c·s, r·s, 0)``; corner 0 at the
  object origin; the square ``x ∈ (−s, 0), y ∈ (−s, 0)`` is black and colours alternate (square
  ``(i, j)``, covering ``x ∈ (i·s, (i+1)·s)``, is black when ``i + j`` is even); a white margin of
  one square surrounds the board.
* ``charuco`` (extra ``squares_x``, ``squares_y``, ``square_length`` = L, ``marker_length``,
  ``dictionary`` such as ``"DICT_4X4_50"``): drawn exactly as ``cv2.aruco.CharucoBoard`` draws it,
  its outer corner at the origin, x along ``squares_x``; inner corner ``id = r·(squares_x − 1) + c``
  at ``((c+1)·L, (r+1)·L, 0)`` — OpenCV's own charuco corner ids; one white square of margin.
* ``circles`` (extra ``cols``, ``rows``, ``spacing``, ``radius``): dark filled circles of
  ``radius`` centred at the points ``id = r·cols + c`` at ``(c·s, r·s, 0)``, on white extending
  ``spacing`` beyond the outer circles. Detected positions are the images of the circle centres
  (not the centroids of the imaged ellipses; :mod:`raycal.detect.circles` corrects the difference).
* ``points`` (any 3-D point field, e.g. a test stand; extra ``radius``): dark dots of ``radius``
  on white. Coded groups (extra ``groups``, :mod:`.coded`) are sets of four dots whose geometry
  identifies them without a pose (001 §2.5.3).
"""
from .boards import charuco, chessboard, circle_grid  # noqa: F401
from .coded import CODES, coded_group_points, stand_target  # noqa: F401
