"""Packaged trajectory data (copied here so that the installed program needs no external file).

``THESIS_POSES_M``: the thesis' harvesting trajectory, a pick-and-place path in 0.5 m steps
(``trajectory_poses_m`` of ../shared/data/thesis_snapshot.json, Sridhar 2015): 25 poses in frame {A},
metres, in order: up from (-3, -4, 1) to z = 2, along the diagonal to (3, 4, 2), down to z = 1.

``SWEEP_POSES_M``: a harvesting sweep over most of the pond (|x| <= 40.45, |y| <= 25): five lanes
along x at y = -22, -11, 0, 11, 22, joined at the ends, at z between 1 and 2 m. It starts and ends in
far corners of the pond (where the cables are longest and sag most) and passes through all four.
"""

THESIS_POSES_M: tuple[tuple[float, float, float], ...] = (
    (-3.0, -4.0, 1.0), (-3.0, -4.0, 1.5), (-3.0, -4.0, 2.0), (-2.7, -3.6, 2.0), (-2.4, -3.2, 2.0),
    (-2.1, -2.8, 2.0), (-1.8, -2.4, 2.0), (-1.5, -2.0, 2.0), (-1.2, -1.6, 2.0), (-0.9, -1.2, 2.0),
    (-0.6, -0.8, 2.0), (-0.3, -0.4, 2.0), (0.0, 0.0, 2.0), (0.3, 0.4, 2.0), (0.6, 0.8, 2.0),
    (0.9, 1.2, 2.0), (1.2, 1.6, 2.0), (1.5, 2.0, 2.0), (1.8, 2.4, 2.0), (2.1, 2.8, 2.0),
    (2.4, 3.2, 2.0), (2.7, 3.6, 2.0), (3.0, 4.0, 2.0), (3.0, 4.0, 1.5), (3.0, 4.0, 1.0),
)

SWEEP_POSES_M: tuple[tuple[float, float, float], ...] = (
    (-36.0, -22.0, 1.0), (36.0, -22.0, 1.0),
    (36.0, -11.0, 1.5), (-36.0, -11.0, 1.5),
    (-36.0, 0.0, 2.0), (36.0, 0.0, 2.0),
    (36.0, 11.0, 1.5), (-36.0, 11.0, 1.5),
    (-36.0, 22.0, 1.0), (36.0, 22.0, 1.0),
)
