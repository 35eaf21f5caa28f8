"""Images of a task's world without OpenGL: NumPy rasterisation of the voxel quads.

    lay = draw.layout("Walker-v0", body)                  # host side, once per body
    img = draw.render_frame(lay, state.sim.snap_pos)      # (H, W, 3) uint8

Every voxel of every object (robot, terrain, packages) is a quad through its four corner
points' current positions (the simulator's visible snapshot, in metres), split into two
triangles and filled with its type's colour, much as evogym's viewer colours them: rigid
near-black, soft grey, horizontal actuators orange, vertical actuators blue, fixed terrain dark
brown-grey, on evogym's cream background. The camera follows the robot's centre of mass.
Only NumPy is used (no matplotlib, no PIL).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from jaxvox.envs import tasks
from sim import constants as C
from sim.build import place

#: RGB colour (uint8) per voxel code: 1 rigid, 2 soft, 3 H actuator, 4 V actuator, 5 fixed.
COLORS = {
    C.RIGID: (38, 38, 38),
    C.SOFT: (191, 191, 191),
    C.H_ACT: (252, 140, 56),
    C.V_ACT: (110, 163, 212),
    C.FIXED: (72, 64, 58),
}
BACKGROUND = (250, 245, 232)
OUTLINE = (20, 20, 20)


@dataclasses.dataclass(frozen=True)
class Layout:
    """Which points bound each voxel of a world with one body placed in it."""
    cell_pts: np.ndarray      # (C, 4) int corner point indices TL, TR, BR, BL in the padded model
    cell_kind: np.ndarray     # (C,) int voxel code (COLORS)
    cell_robot: np.ndarray    # (C,) bool voxel of the robot
    robot_points: int         # number of real robot points (indices [0, robot_points))


def layout(task: str, body, connections=None, robot_pos=None,
           robot_size=C.ROBOT_SIZE) -> Layout:
    """The voxel quads of `task`'s world with `body` placed where the task puts it.

    Point indices follow `sim.build`'s padded layout (robot block first, then the other
    objects in load order), so they index `state.sim.snap_pos` of `jaxvox` envs directly.
    """
    if robot_pos is None:
        robot_pos = tasks.get(task).robot_pos
    pl = place(task, body, robot_pos, connections, tuple(robot_size))
    pts, kinds, robot = [], [], []
    for k, (m, off) in enumerate(zip(pl.meshes, pl.point_offset)):
        for c in m.cells:
            pts.append((c.tl + off, c.tr + off, c.br + off, c.bl + off))
            kinds.append(c.kind)
            robot.append(k == 0)
    # robot last, so that it is drawn on top of the terrain
    order = np.argsort(np.asarray(robot), kind="stable")
    return Layout(cell_pts=np.asarray(pts, np.int64)[order],
                  cell_kind=np.asarray(kinds, np.int64)[order],
                  cell_robot=np.asarray(robot, bool)[order],
                  robot_points=len(pl.meshes[0].points))


def _fill_triangle(img, tri, color):
    """Fill the pixels whose centres lie in the triangle `tri` ((3, 2) pixel x, y)."""
    H, W = img.shape[:2]
    x0 = max(int(np.floor(tri[:, 0].min())), 0)
    x1 = min(int(np.ceil(tri[:, 0].max())), W)
    y0 = max(int(np.floor(tri[:, 1].min())), 0)
    y1 = min(int(np.ceil(tri[:, 1].max())), H)
    if x0 >= x1 or y0 >= y1:
        return
    X, Y = np.meshgrid(np.arange(x0, x1) + 0.5, np.arange(y0, y1) + 0.5)

    def side(a, b):
        return (b[0] - a[0]) * (Y - a[1]) - (b[1] - a[1]) * (X - a[0])
    e0, e1, e2 = side(tri[0], tri[1]), side(tri[1], tri[2]), side(tri[2], tri[0])
    inside = ((e0 >= 0) & (e1 >= 0) & (e2 >= 0)) | ((e0 <= 0) & (e1 <= 0) & (e2 <= 0))
    img[y0:y1, x0:x1][inside] = color


def _draw_line(img, a, b, color):
    n = int(np.ceil(max(abs(b[0] - a[0]), abs(b[1] - a[1])))) + 1
    t = np.linspace(0.0, 1.0, n)
    x = np.floor(a[0] + t * (b[0] - a[0])).astype(int)
    y = np.floor(a[1] + t * (b[1] - a[1])).astype(int)
    ok = (x >= 0) & (x < img.shape[1]) & (y >= 0) & (y < img.shape[0])
    img[y[ok], x[ok]] = color


def render_frame(lay: Layout, pos, width: int = 512, height: int = 256,
                 view_width: float = 3.2, center=None, outline: bool = True) -> np.ndarray:
    """(height, width, 3) uint8 image of the voxels at point positions `pos` ((N, 2) metres).

    The view is `view_width` metres wide (height in proportion), centred on `center` (x, y)
    metres, by default the robot's centre of mass.
    """
    pos = np.asarray(pos, dtype=np.float64)
    if center is None:
        center = pos[:lay.robot_points].mean(axis=0)
    cx, cy = float(center[0]), float(center[1])
    scale = width / float(view_width)                     # pixels per metre
    px = (pos[:, 0] - cx) * scale + width / 2.0
    py = (cy - pos[:, 1]) * scale + height / 2.0          # image rows grow downwards
    quads = np.stack([px[lay.cell_pts], py[lay.cell_pts]], axis=-1)     # (C, 4, 2)
    visible = ((quads[..., 0].max(1) >= 0) & (quads[..., 0].min(1) < width)
               & (quads[..., 1].max(1) >= 0) & (quads[..., 1].min(1) < height))
    img = np.empty((height, width, 3), np.uint8)
    img[:] = BACKGROUND
    for q, kind in zip(quads[visible], lay.cell_kind[visible]):
        color = COLORS.get(int(kind), COLORS[C.RIGID])
        _fill_triangle(img, q[[0, 1, 2]], color)
        _fill_triangle(img, q[[0, 2, 3]], color)
        if outline:
            for i in range(4):
                _draw_line(img, q[i], q[(i + 1) % 4], OUTLINE)
    return img


__all__ = ["Layout", "layout", "render_frame", "COLORS", "BACKGROUND"]
