"""Sensors of the synthetic ego: a spinning lidar (vectorised ray casting) and a pinhole front camera.

Both see the same world: ground quads at z = 0 (:attr:`roads.Layout.ground`) and solid boxes
[x, y, yaw, length, width, z0, z1] (:class:`roads.Solids`). Heights z are above the road.

The camera renders with OpenCV convex polygons, no anti-aliasing, in painter's order (sky and
terrain, then the ground layers, then boxes from far to near). Every polygon is drawn twice with
the same integer vertices: its colour into the RGB image, its class id into the label image, so
the label is pixel-exact with the render. Polygons are clipped against the near plane before
projection.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from plop_runtime.geometry import world_to_ego

from . import palette as pal
from .roads import Layout, Solids

_SHIFT = 4  # fractional bits of the vertex coordinates given to OpenCV
_SUN = np.array([0.6, 0.8])  # horizontal direction the light comes from, world frame


def to_ego(solids: Solids, pose: np.ndarray) -> Solids:
    """Boxes moved from the world frame into the ego frame at ``pose`` [x, y, yaw]."""
    box = solids.box.copy()
    box[:, 0:2] = world_to_ego(solids.box[:, 0:2], pose)
    box[:, 2] = solids.box[:, 2] - pose[2]
    return Solids(box, solids.colour, solids.cls, solids.intensity)


# ----------------------------------------------------------------------------------------------------------
# Lidar.


@dataclass(frozen=True)
class Lidar:
    """A roof lidar: ``rings`` elevation angles x 1 degree azimuth steps, ranges with clipped Gaussian noise.

    Ground returns are not produced (the sweep is ground-removed: every point has z >= min_z).
    """

    mount_z: float = 1.8  # m above the road, at the ego origin
    rings_deg: tuple[float, ...] = (-14.0, -10.5, -8.0, -6.0, -4.5, -3.2, -2.0, -1.0, 0.3, 1.6, 3.5)
    azimuth_step_deg: float = 1.0
    max_range: float = 70.0  # m
    noise: float = 0.02  # m, range noise sigma, clipped at 3 sigma
    min_z: float = 0.3  # m

    @property
    def noise_bound(self) -> float:
        """Largest distance a point can lie from the surface it hit (m)."""
        return 3.0 * self.noise

    def sweep(self, solids: Solids, rng: np.random.Generator) -> np.ndarray:
        """Points (M, 4) float32 [x, y, z, intensity] in the ego frame; ``solids`` are in the ego frame."""
        box = solids.box
        reach = np.hypot(box[:, 0], box[:, 1]) - 0.5 * np.hypot(box[:, 3], box[:, 4])
        keep = np.flatnonzero(reach < self.max_range)
        box = box[keep]
        n_az = int(round(360.0 / self.azimuth_step_deg))
        az = np.radians(rng.uniform(0, self.azimuth_step_deg) + self.azimuth_step_deg * np.arange(n_az))  # (A,)
        if len(box) == 0:
            return np.zeros((0, 4), np.float32)
        # Candidate (azimuth, box) pairs: the azimuths inside each box's angular extent seen from the sensor.
        c, s = np.cos(box[:, 2]), np.sin(box[:, 2])
        hl, hw = box[:, 3] / 2, box[:, 4] / 2
        sx, sy = np.array([1.0, -1.0, -1.0, 1.0]), np.array([1.0, 1.0, -1.0, -1.0])
        px = box[:, 0:1] + c[:, None] * sx * hl[:, None] - s[:, None] * sy * hw[:, None]  # (B, 4) corners
        py = box[:, 1:2] + s[:, None] * sx * hl[:, None] + c[:, None] * sy * hw[:, None]
        mid = np.arctan2(box[:, 1], box[:, 0])
        rel_c = (np.arctan2(py, px) - mid[:, None] + np.pi) % (2 * np.pi) - np.pi  # (B, 4)
        step = np.radians(self.azimuth_step_deg)
        j0 = np.ceil((mid + rel_c.min(axis=1) - az[0]) / step).astype(np.int64)
        j1 = np.floor((mid + rel_c.max(axis=1) - az[0]) / step).astype(np.int64)
        count = np.maximum(j1 - j0 + 1, 0)
        b_i = np.repeat(np.arange(len(box)), count)  # (K,)
        a_i = (np.repeat(j0, count) + np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)) % n_az
        # Horizontal slab test of each pair in the box's own frame.
        ox = -(c * box[:, 0] + s * box[:, 1])[b_i]  # (K,) sensor position in box coordinates
        oy = -(-s * box[:, 0] + c * box[:, 1])[b_i]
        hl, hw = hl[b_i], hw[b_i]
        rel = az[a_i] - box[b_i, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            ix, iy = 1.0 / np.cos(rel), 1.0 / np.sin(rel)
            tx1, tx2 = (-hl - ox) * ix, (hl - ox) * ix
            ty1, ty2 = (-hw - oy) * iy, (hw - oy) * iy
        t_near = np.fmax(np.fmin(tx1, tx2), np.fmin(ty1, ty2))  # (K,) horizontal distance
        t_far = np.fmin(np.fmax(tx1, tx2), np.fmax(ty1, ty2))
        hit = (t_far >= np.maximum(t_near, 0.0)) & (t_near < self.max_range)
        a_i, b_i, t_near, t_far = a_i[hit], b_i[hit], t_near[hit], t_far[hit]
        if len(a_i) == 0:
            return np.zeros((0, 4), np.float32)
        # Each ring is a cone: height z = mount_z + m * rho. Intersect its rho interval inside [z0, z1].
        m = np.tan(np.radians(np.asarray(self.rings_deg)))[:, None]  # (R, 1)
        z0, z1 = box[b_i, 5][None], box[b_i, 6][None]  # (1, K)
        lo = np.where(m > 0, (z0 - self.mount_z) / m, (z1 - self.mount_z) / m)  # (R, K)
        hi = np.where(m > 0, (z1 - self.mount_z) / m, (z0 - self.mount_z) / m)
        entry = np.maximum(np.maximum(t_near[None], lo), 0.0)
        exit_ = np.minimum(t_far[None], hi)
        rho = np.where(entry <= exit_, entry, np.inf)  # (R, K)
        # Nearest hit per (ring, azimuth).
        n_r = len(self.rings_deg)
        key = (np.arange(n_r)[:, None] * n_az + a_i[None]).ravel()
        rho_f = rho.ravel()
        order = np.lexsort((rho_f, key))
        first = order[np.r_[True, key[order][1:] != key[order][:-1]]]
        first = first[np.isfinite(rho_f[first])]
        ring = first // len(a_i)
        pair = first % len(a_i)
        rho_h = rho_f[first]
        slope = m[ring, 0]
        r3 = rho_h * np.sqrt(1.0 + slope ** 2)
        ok = (r3 <= self.max_range) & (rho_h > 0.3)
        ring, pair, rho_h, slope, r3 = ring[ok], pair[ok], rho_h[ok], slope[ok], r3[ok]
        eps = np.clip(rng.normal(0.0, self.noise, len(r3)), -self.noise_bound, self.noise_bound)
        rho_n = rho_h * (r3 + eps) / r3
        ang = az[a_i[pair]]
        z = self.mount_z + slope * rho_n
        inten = np.clip(solids.intensity[keep][b_i[pair]] + rng.normal(0.0, 0.03, len(r3)), 0.0, 1.0)
        pts = np.stack([rho_n * np.cos(ang), rho_n * np.sin(ang), z, inten], axis=1)
        return pts[z >= self.min_z].astype(np.float32)


def surface_distance(points: np.ndarray, solids: Solids) -> np.ndarray:
    """Distance (M,) from each point (M, >=3) to the surface of the nearest box (ego frame)."""
    box = solids.box
    d = np.full(len(points), np.inf)
    for k in range(0, len(box), 64):
        b = box[k:k + 64]
        dx = points[:, None, 0] - b[None, :, 0]
        dy = points[:, None, 1] - b[None, :, 1]
        c, s = np.cos(b[:, 2]), np.sin(b[:, 2])
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        lz = points[:, None, 2] - (b[:, 5] + b[:, 6]) / 2
        h = np.stack([b[:, 3] / 2, b[:, 4] / 2, (b[:, 6] - b[:, 5]) / 2], axis=-1)  # (b, 3)
        q = np.abs(np.stack([lx, ly, lz], axis=-1)) - h[None]  # (M, b, 3)
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(q.max(axis=-1), 0.0)
        d = np.minimum(d, np.abs(outside + inside).min(axis=1))
    return d


# ----------------------------------------------------------------------------------------------------------
# Camera.


class Camera:
    """Pinhole front camera at the ego origin, ``height_m`` above the road, looking along +x (no pitch, no roll).

    Camera axes: X right (= -y ego), Y down, Z forward (= +x ego). Pixel u = fx X / Z + cx.
    """

    def __init__(self, width: int, height: int, fov_deg: float = 70.0, height_m: float = 1.5, near: float = 0.3,
                 far: float = 250.0) -> None:
        self.width, self.height, self.fov_deg, self.height_m = int(width), int(height), float(fov_deg), float(height_m)
        self.fx = self.fy = self.width / 2.0 / np.tan(np.radians(self.fov_deg) / 2.0)
        self.cx, self.cy = self.width / 2.0, self.height / 2.0
        self.near, self.far = near, far
        self._tan = np.tan(np.radians(self.fov_deg) / 2.0) * 1.05

    @property
    def intrinsics(self) -> dict:
        return {"model": "pinhole", "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width,
                "height": self.height, "fov_deg": self.fov_deg, "height_m": self.height_m,
                "mount": "ego origin, looking along +x, no pitch or roll"}

    def _cam(self, xy_ego: np.ndarray, z: np.ndarray | float) -> np.ndarray:
        """Ego points (..., 2) at heights z into camera coordinates (..., 3)."""
        z = np.broadcast_to(np.asarray(z, np.float64), xy_ego.shape[:-1])
        return np.stack([-xy_ego[..., 1], self.height_m - z, xy_ego[..., 0]], axis=-1)

    def _project(self, p: np.ndarray) -> np.ndarray:
        """Camera points (n, 3) with Z >= near into fixed-point pixel vertices (n, 2) int32."""
        u = self.fx * p[:, 0] / p[:, 2] + self.cx
        v = self.fy * p[:, 1] / p[:, 2] + self.cy
        return np.round(np.stack([u, v], axis=1) * (1 << _SHIFT)).astype(np.int32)

    def _clip(self, poly: np.ndarray) -> np.ndarray:
        """Sutherland-Hodgman clip of a polygon (n, 3) against the plane Z = near."""
        out = []
        n = len(poly)
        for i in range(n):
            a, b = poly[i], poly[(i + 1) % n]
            ina, inb = a[2] >= self.near, b[2] >= self.near
            if ina:
                out.append(a)
            if ina != inb:
                t = (self.near - a[2]) / (b[2] - a[2])
                out.append(a + t * (b - a))
        return np.asarray(out).reshape(-1, 3)

    def render(self, layout: Layout, solids: Solids, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """RGB image (H, W, 3) uint8 and label image (H, W) uint8 of class ids, pixel-exact with each other.

        ``solids`` are world-frame boxes (static and moving, without the ego); ``pose`` the ego pose.
        """
        H, W = self.height, self.width
        img = np.empty((H, W, 3), np.uint8)
        lab = np.full((H, W), pal.VOID, np.uint8)
        horizon = int(np.ceil(self.cy))  # with no pitch the horizon is the row through the principal point
        cv2.rectangle(img, (0, 0), (W - 1, horizon - 1), _RGB[layout.sky], -1)
        cv2.rectangle(img, (0, horizon), (W - 1, H - 1), _RGB[layout.terrain], -1)

        def fill(px: np.ndarray | None, poly_cam: np.ndarray, colour: int) -> None:
            if px is None:
                poly_cam = self._clip(poly_cam)
                if len(poly_cam) < 3:
                    return
                px = self._project(poly_cam)
            cv2.fillConvexPoly(img, px, _RGB[colour], cv2.LINE_8, _SHIFT)
            cv2.fillConvexPoly(lab, px, _CLS[colour], cv2.LINE_8, _SHIFT)

        # Ground: quads at z = 0 in layer order.
        g = world_to_ego(layout.ground.reshape(-1, 2), pose).reshape(-1, 4, 2)  # (Q, 4, 2)
        gz = g[..., 0]  # camera Z
        gx = -g[..., 1]  # camera X
        front = gz.min(axis=1) >= self.near
        vis = (gz.max(axis=1) >= self.near) & (gz.min(axis=1) <= self.far)
        vis &= ~((gx > gz * self._tan + 0.5).all(axis=1) | (gx < -gz * self._tan - 0.5).all(axis=1))
        vis &= ~(front & (self.fy * self.height_m / np.maximum(gz, 1e-6) + self.cy > H + 2).all(axis=1))
        gc = self._cam(g, 0.0)  # (Q, 4, 3)
        gpx = self._project_all(gc, front)  # (Q, 4, 2)
        gcol = layout.ground_colour.tolist()
        for q, in_front in zip(np.flatnonzero(vis).tolist(), front[vis].tolist()):
            fill(gpx[q] if in_front else None, gc[q], gcol[q])
        # Boxes, far to near.
        ego = to_ego(solids, pose)
        b = ego.box
        dist = np.hypot(b[:, 0], b[:, 1])
        radius = 0.5 * np.hypot(b[:, 3], b[:, 4])
        idx = np.flatnonzero((dist - radius < self.far) & (b[:, 0] + radius > self.near))
        idx = idx[np.argsort(-dist[idx], kind="stable")]
        if len(idx) == 0:
            return img, lab
        bb = b[idx]
        c, s = np.cos(bb[:, 2]), np.sin(bb[:, 2])
        sx = np.array([1, -1, -1, 1]) * 0.5
        sy = np.array([1, 1, -1, -1]) * 0.5
        lx, ly = sx[None] * bb[:, 3:4], sy[None] * bb[:, 4:5]  # (n, 4) corners counter-clockwise
        base = np.stack([bb[:, 0:1] + c[:, None] * lx - s[:, None] * ly, bb[:, 1:2] + s[:, None] * lx + c[:, None] * ly],
                        axis=-1)  # (n, 4, 2) ego
        corners = np.concatenate([self._cam(base, bb[:, 5:6]), self._cam(base, bb[:, 6:7])], axis=1)  # (n, 8, 3)
        # Boxes wholly beyond a side plane of the view frustum cannot be seen.
        cx_, cz_ = corners[..., 0], corners[..., 2]
        seen = ~((cx_ > cz_ * self._tan + 0.5).all(axis=1) | (cx_ < -cz_ * self._tan - 0.5).all(axis=1))
        idx, bb, base, corners = idx[seen], bb[seen], base[seen], corners[seen]
        cfront = corners[..., 2] >= self.near  # (n, 8)
        cpx = self._project_all(corners, cfront.all(axis=1))  # (n, 8, 2)
        # Side k joins corners k and k+1; it is drawn when its outward normal faces the camera (at the ego origin).
        e = np.roll(base, -1, axis=1) - base  # (n, 4, 2)
        normal = np.stack([e[..., 1], -e[..., 0]], axis=-1)
        faces_cam = ((0.0 - base) * normal).sum(-1) > 0
        world_yaw = bb[:, 2] + pose[2]
        cw, sw = np.cos(world_yaw)[:, None], np.sin(world_yaw)[:, None]
        nw = np.stack([cw * normal[..., 0] - sw * normal[..., 1], sw * normal[..., 0] + cw * normal[..., 1]], axis=-1)
        lit = (nw @ _SUN) / np.maximum(np.linalg.norm(nw, axis=-1), 1e-9)  # (n, 4)
        shade = np.where(lit > 0.3, 1, np.where(lit > -0.3, 2, 3))
        top_vis = bb[:, 6] < self.height_m
        all_front = cfront.all(axis=1).tolist()
        base_col = ego.colour[idx].tolist()
        faces_l, shade_l, top_l = faces_cam.tolist(), shade.tolist(), top_vis.tolist()
        for i in range(len(idx)):
            col0 = base_col[i]
            px_i = cpx[i] if all_front[i] else None
            for k in range(4):
                if faces_l[i][k]:
                    f = _SIDE[k]
                    fill(None if px_i is None else px_i[f], corners[i, f], col0 + shade_l[i][k])
            if top_l[i]:
                fill(None if px_i is None else px_i[4:], corners[i, 4:], col0)
        return img, lab

    def _project_all(self, p: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """Fixed-point pixels (n, k, 2) of camera points (n, k, 3) for the rows ``ok`` (others are zero)."""
        out = np.zeros(p.shape[:-1] + (2,), np.int32)
        if ok.any():
            q = p[ok]
            out[ok] = self._project(q.reshape(-1, 3)).reshape(q.shape[:-1] + (2,))
        return out


_RGB = [tuple(int(c) for c in rgb) for rgb in pal.COLOURS]
_CLS = [int(k) for k in pal.COLOUR_CLASS]
_SIDE = [np.array([k, (k + 1) % 4, 4 + (k + 1) % 4, 4 + k]) for k in range(4)]  # corner indices of side face k
