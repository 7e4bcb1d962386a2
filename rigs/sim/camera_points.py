"""The 3D points the camera projects each frame, in one buffer, and where each outline sits in it.

One frame projects, in one call, the cup's wall (silhouettes, rim, base, a specular streak), the
three boxes of the gripper (palm and jaws), the liquid's free surface and contact line, and the
pump's jet. They are written into a preallocated buffer in that order; the polygons the
renderer draws are picked from the projected points by index arrays built once per trial (or
once per level of the liquid between two wall levels), so a frame builds its geometry in a few
numpy calls. Units: metres in the buffer, the cup geometry's millimetres where a name says mm.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from rigs.sim.config import SimConfig
from rigs.sim.scene import CORNER_PATTERN, COS, N_THETA, SIN
from rigs.sim.world import World

LEVEL_STEP_MM = 7.5
"""Spacing of the wall levels at which the silhouettes are sampled."""
BACK = np.concatenate(([N_THETA // 2], np.nonzero(SIN > 1e-9)[0][::-1], [0]))
"""Ring indices from theta = pi to 0 through the far side (the upper arc in the image)."""
FRONT = np.concatenate(([N_THETA // 2], np.nonzero(SIN < -1e-9)[0], [0]))
"""Ring indices from theta = pi to 2 pi through the near side (the lower arc)."""
PI_IDX = N_THETA // 2
STREAM_POINTS = 12
"""Points of the jet's outline (6 down its left edge, 6 back up its right edge)."""


class FramePoints:
    """The per-frame point buffer of one trial's camera and its layout.

    Layout (rows of :attr:`buf`): the silhouettes (outer left, outer right, inner left, inner
    right; ``nl`` levels each), the rim, the base and the inner base (``N_THETA`` each), the
    specular streak (``nl``), the palm and the two jaws (8 corners each), then, when there is
    liquid, its free surface and contact line (``N_THETA`` each), then, when the pump flows,
    the jet (:data:`STREAM_POINTS`).
    """

    def __init__(
        self, cfg: SimConfig, world: World, spec_idx: int, jet_rng: np.random.Generator
    ) -> None:
        self.cfg = cfg
        self.jet_rng = jet_rng
        """The jet's wobble (its own stream, so pumping leaves the frame nuisances unchanged)."""
        geo = world.geo
        step = geo.z_grid[1] - geo.z_grid[0]
        self.z_step_mm = float(step)
        idx = np.round(np.arange(0.0, geo.height_mm + 1e-9, LEVEL_STEP_MM) / step).astype(int)
        idx = np.unique(np.append(np.clip(idx, 0, len(geo.z_grid) - 1), len(geo.z_grid) - 1))
        self.levels = idx
        self.z_levels_m = geo.z_grid[idx] * 1e-3
        self._z_levels_mm = (self.z_levels_m * 1e3).tolist()
        """The wall levels in mm, ascending (the liquid's sides end below its surface)."""
        self.spec_idx = spec_idx
        nl = self.nl = len(idx)
        n = N_THETA
        self.n_cup = 5 * nl + 3 * n
        self.n_body = self.n_cup + 24
        """Rows of the cup's wall and the gripper: what the region around the cup must hold."""
        self.buf = np.empty((self.n_body + 2 * n + STREAM_POINTS, 3))
        self._boxes = self.buf[self.n_cup : self.n_body].reshape(3, 8, 3)
        self._lo_hi = np.empty((2, 3, 1, 3))
        self._zs = np.empty(n)
        self._z = np.empty(n)
        self.left = slice(0, nl)
        self.right = slice(nl, 2 * nl)
        o = 4 * nl
        self.rim = slice(o, o + n)
        self.base = slice(o + n, o + 2 * n)
        o += 3 * n
        self.spec = slice(o + 1, o + nl - 1)
        self.boxes = [slice(self.n_cup + 8 * j, self.n_cup + 8 * (j + 1)) for j in range(3)]
        self.surface = slice(self.n_body, self.n_body + n)
        self.stream = (self.n_body + 2 * n, self.n_body + 2 * n + STREAM_POINTS)
        self.stream_alone = (self.n_body, self.n_body + STREAM_POINTS)
        """Where the jet sits when there is no liquid to draw."""
        base0 = o - 3 * n + n
        self.body_idx = np.concatenate(
            [
                np.arange(0, nl),
                4 * nl + BACK,
                np.arange(2 * nl - 1, nl - 1, -1),
                (base0 + FRONT)[::-1],
            ]
        )
        """The cup's outline: the left silhouette up, the rim's far arc, the right silhouette
        down, the base's near arc back."""
        self.base_front_idx = base0 + FRONT
        self.rings = slice(self.n_body, self.n_body + 2 * n)
        """The free surface and the contact line together."""
        self.front_idx = self.n_body + n + FRONT
        """The contact line's near arc (the meniscus seen through the wall)."""
        self._liquid_idx: dict[tuple[int, int], np.ndarray] = {}
        self.liquid_key = (0, 0)
        """Wall levels below the surface on the left and the right, from the last
        :meth:`liquid_idx`."""
        self._cup_rel: np.ndarray | None = None
        self._cup_rel_src: np.ndarray | None = None

    # -- the cup -------------------------------------------------------------------------------

    def _cup_points(self, world: World) -> np.ndarray:
        """The wall's silhouettes, rim, base and specular streak relative to the cup's origin
        (m); recomputed only when the world recomputes the squeezed shape."""
        if self._cup_rel is not None and self._cup_rel_src is world.semi_x:
            return self._cup_rel
        geo = world.geo
        li = self.levels
        nl = self.nl
        ax = (world.semi_x[li] + geo.wall_mm) * 1e-3
        by = (world.semi_y[li] + geo.wall_mm) * 1e-3
        ax_in = world.semi_x[li] * 1e-3
        zl = self.z_levels_m
        k = self.spec_idx
        rel = np.empty((self.n_cup, 3))
        o = 0
        for sign, radius in ((-1.0, ax), (1.0, ax), (-1.0, ax_in), (1.0, ax_in)):  # silhouettes
            rel[o : o + nl, 0] = sign * radius
            rel[o : o + nl, 1] = 0.0
            rel[o : o + nl, 2] = zl
            o += nl
        for ra, rb, z in (
            (ax[-1], by[-1], zl[-1]),
            (ax[0], by[0], zl[0]),
            (ax_in[0], world.semi_y[li[0]] * 1e-3, zl[0]),
        ):
            rel[o : o + N_THETA, 0] = ra * COS  # rim, base, inner base
            rel[o : o + N_THETA, 1] = rb * SIN
            rel[o : o + N_THETA, 2] = z
            o += N_THETA
        rel[o : o + nl, 0] = ax * COS[k]  # a specular streak down the near wall
        rel[o : o + nl, 1] = by * SIN[k]
        rel[o : o + nl, 2] = zl
        self._cup_rel = rel
        self._cup_rel_src = world.semi_x
        return rel

    def fill(self, world: World) -> tuple[int, np.ndarray | None, bool]:
        """Write this frame's points; returns the rows used, the free surface's heights above
        the cup's bottom (mm, per ring angle; None without liquid) and whether the jet is in.

        The same arithmetic as :func:`rigs.sim.scene.box_corners` and the ring formulas,
        element by element, so the points are the same numbers however they are batched."""
        buf = self.buf
        cx, cy, cz = world.cup_x_m, world.cup_y_m, world.cup_z_m
        np.add(self._cup_points(world), (cx, cy, cz), out=buf[: self.n_cup])
        # palm and jaws: box_corners for three boxes at once
        zf = world.pad_z_m
        ax_m = world.arm.x.state(world.t)[0]
        q = world.gripper.q_mm * 1e-3
        gcfg = self.cfg.gripper
        fw = gcfg.finger_width_mm * 1e-3
        ft = gcfg.finger_thickness_mm * 1e-3
        y_front = (world.draws.contact_offset_along_finger_mm - 12.0) * 1e-3
        lo_hi = self._lo_hi
        lo_hi.reshape(18)[:] = (
            ax_m - q / 2 - ft,
            0.055,
            zf - 0.02,
            ax_m - q / 2 - ft,
            y_front,
            zf - fw / 2,
            ax_m + q / 2,
            y_front,
            zf - fw / 2,
            ax_m + q / 2 + ft,
            0.09,
            zf + 0.03,
            ax_m - q / 2,
            0.06,
            zf + fw / 2,
            ax_m + q / 2 + ft,
            0.06,
            zf + fw / 2,
        )
        lo, hi = lo_hi[0], lo_hi[1]
        boxes = self._boxes
        np.subtract(hi, lo, out=hi)
        np.multiply(CORNER_PATTERN, hi, out=boxes)
        np.add(boxes, lo, out=boxes)
        o = self.n_body
        zs = None
        if world.volume_ml > 0.3:
            geo = world.geo
            hl = world.level_mm
            i = min(int(hl / self.z_step_mm), len(geo.z_grid) - 1)
            a_l = float(world.semi_x[i]) * 1e-3
            b_l = float(world.semi_y[i]) * 1e-3
            zs = self._zs
            z = self._z
            np.multiply(COS, world.slope_x * a_l * 1e3, out=zs)
            np.add(zs, hl, out=zs)
            np.multiply(SIN, world.slope_y * b_l * 1e3, out=z)
            np.add(zs, z, out=zs)
            np.maximum(0.0, zs, out=zs)
            np.minimum(zs, geo.height_mm, out=zs)
            ring = buf[o : o + N_THETA]
            np.multiply(COS, a_l, out=ring[:, 0])
            np.add(ring[:, 0], cx, out=ring[:, 0])
            np.multiply(SIN, b_l, out=ring[:, 1])
            np.add(ring[:, 1], cy, out=ring[:, 1])
            np.multiply(zs, 1e-3, out=z)
            np.add(z, cz, out=ring[:, 2])
            line = buf[o + N_THETA : o + 2 * N_THETA]  # the contact line, a meniscus higher
            line[:, :2] = ring[:, :2]
            np.add(zs, world.meniscus_mm, out=z)
            np.multiply(z, 1e-3, out=z)
            np.add(z, cz, out=line[:, 2])
            o += 2 * N_THETA
        flow = world.nozzle_flow_ml_s
        has_stream = flow > 0.05
        if has_stream:
            buf[o : o + STREAM_POINTS] = self._stream_edges(world, flow)
            o += STREAM_POINTS
        return o, zs, has_stream

    def liquid_idx(self, zs: np.ndarray) -> np.ndarray:
        """The liquid's outline: the inner left wall up to the surface, the surface's far arc,
        the inner right wall down, the inner base's near arc back."""
        kl = bisect.bisect_left(self._z_levels_mm, float(zs[PI_IDX]))
        kr = bisect.bisect_left(self._z_levels_mm, float(zs[0]))
        self.liquid_key = (kl, kr)
        idx = self._liquid_idx.get((kl, kr))
        if idx is None:
            nl = self.nl
            idx = np.concatenate(
                [
                    np.arange(2 * nl, 2 * nl + kl),
                    self.n_body + BACK,
                    np.arange(3 * nl + kr - 1, 3 * nl - 1, -1),
                    (4 * nl + 2 * N_THETA + FRONT)[::-1],
                ]
            )
            self._liquid_idx[(kl, kr)] = idx
        return idx

    # -- the jet -------------------------------------------------------------------------------

    def _stream_edges(self, world: World, flow_ml_s: float) -> list[tuple[float, float, float]]:
        """The falling jet's outline (12 points): radius from continuity, v^2 = v0^2 + 2 g dz."""
        pc = self.cfg.pump
        nx, nz = pc.nozzle_offset_mm * 1e-3, pc.nozzle_height_mm * 1e-3
        under = math.hypot(world.cup_x_m - nx, world.cup_y_m) * 1e3 < world.geo.r_top_mm - 3.0
        z_end = world.cup_z_m + (world.level_mm if under else 0.0) * 1e-3
        r_n = pc.nozzle_diameter_mm * 0.5e-3
        q = flow_ml_s * 1e-6
        v0 = q / (math.pi * r_n * r_n)
        wobble = float(self.jet_rng.normal(0.0, 0.0006))
        span = max(nz - z_end, 1e-3)
        left, right = [], []
        for k in range(6):
            z = nz + (z_end - nz) * k / 5
            fall = nz - z
            radius = max(math.sqrt(q / (math.pi * math.sqrt(v0 * v0 + 2 * 9.81 * fall))), 0.0006)
            x = nx + wobble * fall / span
            left.append((x - radius, 0.0, z))
            right.append((x + radius, 0.0, z))
        return left + right[::-1]
