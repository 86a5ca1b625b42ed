"""Road geometry: the centreline in Frenet coordinates (s along it, d to the left) and its lanes,
and how its markings are placed (stop lines, crosswalks); ``build`` draws its curvature and the
speed its curves allow."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class RoadGeometry:
    """A centreline sampled every ``ds`` metres from ``s0``, its lanes and the markings across it.

    Lane k's centre is at d = k * lane_width (lane 0 is the rightmost); d grows to the left.
    """

    s0: float
    ds: float
    xy: np.ndarray  # [K, 2]
    heading: np.ndarray  # [K]
    curvature: np.ndarray  # [K]
    num_lanes: int
    lane_width: float
    stop_lines: np.ndarray  # [n] s of each stop line
    crosswalks: np.ndarray  # [n] s where each crosswalk starts

    @property
    def s(self) -> np.ndarray:
        return self.s0 + self.ds * np.arange(len(self.heading))

    @property
    def right_edge(self) -> float:
        return -0.5 * self.lane_width

    @property
    def left_edge(self) -> float:
        return (self.num_lanes - 0.5) * self.lane_width

    def lane_center(self, lane: np.ndarray | int) -> np.ndarray | float:
        return np.asarray(lane) * self.lane_width

    def sample(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centreline (xy [..., 2], heading, curvature) at arc lengths s (linear interpolation)."""
        s = np.asarray(s, dtype=np.float64)
        grid = self.s
        x = np.interp(s, grid, self.xy[:, 0])
        y = np.interp(s, grid, self.xy[:, 1])
        return np.stack([x, y], axis=-1), np.interp(s, grid, self.heading), np.interp(s, grid, self.curvature)

    def to_xy(self, s: np.ndarray | float, d: np.ndarray | float) -> np.ndarray:
        c, th, _ = self.sample(s)
        d = np.asarray(d, dtype=np.float64)
        return c + d[..., None] * np.stack([-np.sin(th), np.cos(th)], axis=-1)

    def _frame_table(self) -> np.ndarray:
        """[K, 4] (x, y, cos heading, sin heading) per sample, built once."""
        table = getattr(self, "_table", None)
        if table is None:
            table = np.concatenate(
                [self.xy, np.cos(self.heading)[:, None], np.sin(self.heading)[:, None]], -1
            )
            self._table = table
        return table

    def _lerp_frame(self, s: np.ndarray) -> np.ndarray:
        """Centreline (x, y, cos, sin) at s [P] -> [P, 4]; a uniform-grid lookup, cheaper than np.interp."""
        table = self._frame_table()
        f = np.clip((s - self.s0) / self.ds, 0.0, len(table) - 1.000001)
        i = f.astype(np.int64)
        w = (f - i)[:, None]
        return table[i] * (1.0 - w) + table[i + 1] * w

    def project(
        self,
        pts: np.ndarray,
        s_centre: float,
        back: float = 40.0,
        ahead: float = 230.0,
        coarse_ds: float = 6.0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """World points [P, 2] -> (s, d) on the road, searched near ``s_centre``.

        A coarse nearest-sample search picks the right branch of the curve, two Newton steps refine
        it (the centreline's curvature radius is far larger than the search spacing).
        """
        grid = np.arange(s_centre - back, s_centre + ahead, coarse_ds)
        centre = pts.mean(0)
        c = self._lerp_frame(grid)[:, :2] - centre  # centred, so float32 keeps its precision
        p = (pts - centre).astype(np.float32)
        # argmin_k |p - c_k|^2 = argmin_k (|c_k|^2 - 2 p.c_k), as two outer products (a BLAS matmul
        # this small only pays thread start-up, and fights other processes for the cores)
        c2 = (-2.0 * c).astype(np.float32)
        score = np.multiply.outer(p[:, 0], c2[:, 0])
        score += np.multiply.outer(p[:, 1], c2[:, 1])
        score += (c * c).sum(-1).astype(np.float32)[None, :]
        s = grid[np.argmin(score, axis=1)]
        for _ in range(2):
            f = self._lerp_frame(s)
            s = s + (pts[:, 0] - f[:, 0]) * f[:, 2] + (pts[:, 1] - f[:, 1]) * f[:, 3]
        f = self._lerp_frame(s)
        d = -(pts[:, 0] - f[:, 0]) * f[:, 3] + (pts[:, 1] - f[:, 1]) * f[:, 2]
        return s, d

    @classmethod
    def from_curvature(
        cls,
        s: np.ndarray,
        kappa: np.ndarray,
        num_lanes: int,
        lane_width: float,
        stop_lines: np.ndarray,
        crosswalks: np.ndarray,
    ) -> RoadGeometry:
        """Integrate a curvature profile on a uniform s grid into heading and position (trapezoidal),
        with the origin and zero heading at s = 0."""
        ds = float(s[1] - s[0])
        i0 = int(np.argmin(np.abs(s)))  # heading and position are zero at s = 0
        heading = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
        heading -= heading[i0]
        step = np.stack([np.cos(heading), np.sin(heading)], -1)
        xy = np.concatenate([[[0.0, 0.0]], np.cumsum(0.5 * (step[1:] + step[:-1]) * ds, axis=0)])
        xy -= xy[i0]
        return cls(
            float(s[0]),
            ds,
            xy,
            heading,
            kappa,
            num_lanes,
            lane_width,
            np.asarray(stop_lines, dtype=np.float64),
            np.asarray(crosswalks, dtype=np.float64),
        )


def positions_along(
    rng: np.random.Generator, lo: float, hi: float, spacing: tuple[float, float]
) -> np.ndarray:
    """Positions in [lo, hi) with gaps drawn uniformly from ``spacing`` (signals, crosswalks, cars)."""
    out, pos = [], lo + rng.uniform(0.0, spacing[1])
    while pos < hi:
        out.append(pos)
        pos += rng.uniform(*spacing)
    return np.array(out, dtype=np.float64)
