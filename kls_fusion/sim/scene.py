"""Synthetic residential scene: triangle meshes with per-triangle labels, and exact ray casting.

The scene is a street grid (map ENU metres, float64) around two inner blocks of about
114 m x 166 m and the outer blocks that face them: roads (10 m curb to curb, with a
parking lane), sidewalks (2.5 m) raised by a 10-15 cm curb, front yards, houses with
recessed windows, gable or hip roofs and chimneys, garages, fences and low walls,
street lights, signs, parked cars, and non-planar clutter: tree crowns and hedges made of
many small randomly oriented triangles in a volume (laser beams partly penetrate them).

Every triangle carries a class id (:data:`CLASS_NAMES`), a ``planar`` flag (the triangle
belongs to a surface that is planar at the metre scale: a wall, a roof plane, a curb
face, locally the terrain) and a ``surface_id`` (the planar surface it belongs to, -1 for
clutter).  The terrain is a smooth gentle height field (grade about 1 %, a few decimetres
of undulation over hundreds of metres: planar to < 1 mm over 5 m).

:class:`RayCaster` wraps one ``open3d.t.geometry.RaycastingScene``; hits are refined in
float64 against the plane of the hit triangle, so ranges are exact to ~1e-9 m even though
open3d works in float32.  Everything is deterministic from the seed.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CLASS_NAMES: tuple[str, ...] = (
    "ground",  # 0 yards / unpaved
    "road",  # 1
    "sidewalk",  # 2
    "curb",  # 3
    "facade",  # 4 house, garage and chimney walls
    "window",  # 5 recessed panes, reveals and doors
    "roof",  # 6
    "chimney",  # 7
    "fence",  # 8 fences and low garden walls
    "pole",  # 9 street lights, sign posts
    "car",  # 10 parked cars
    "vegetation",  # 11 tree crowns, hedges, bushes (clutter)
    "trunk",  # 12 tree trunks
    "sign",  # 13 sign plates
)
CLASS_ID = {name: i for i, name in enumerate(CLASS_NAMES)}
#: diffuse reflectance per class (near infrared), used for intensities
CLASS_ALBEDO = np.array(
    [0.45, 0.15, 0.30, 0.40, 0.60, 0.10, 0.25, 0.30, 0.40, 0.35, 0.50, 0.55, 0.30, 0.85]
)


@dataclass(frozen=True)
class Block:
    """A city block: rectangle [x0, x1] x [y0, y1] (map m) raised by ``curb_height`` (m)."""

    x0: float
    x1: float
    y0: float
    y1: float
    curb_height: float
    name: str
    street_sides: tuple[str, ...]  # subset of ("W", "E", "S", "N") that face a street


@dataclass(frozen=True)
class SceneLayout:
    """Street grid, blocks and terrain of the scene (pure geometry, no meshes).

    Street centre lines: ``ns_streets_x`` (north-south streets at x = const) and
    ``ew_streets_y``; roads are ``2 road_half_width`` wide curb to curb; the terrain height
    (road level, map z) is ``terrain_z(x, y)``.
    """

    ns_streets_x: tuple[float, ...] = (0.0, 124.0, 248.0)
    ew_streets_y: tuple[float, ...] = (0.0, 176.0)
    road_half_width: float = 5.0
    sidewalk_width: float = 2.5
    parking_offset: float = 3.9  # parked-car centre line from the street centre line
    extent: tuple[float, float, float, float] = (-35.0, 283.0, -35.0, 211.0)
    blocks: tuple[Block, ...] = ()
    # terrain: z = gx x + gy y + amp sin(2 pi x / lx + phx) sin(2 pi y / ly + phy) - z(0, 0)
    terrain: tuple[float, ...] = (0.01, 0.005, 0.4, 420.0, 380.0, 0.3, 1.1)

    def terrain_z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Road-level terrain height (m) at map (x, y); zero at the map origin."""
        gx, gy, amp, lx, ly, phx, phy = self.terrain
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        wave = amp * np.sin(2 * np.pi * x / lx + phx) * np.sin(2 * np.pi * y / ly + phy)
        return gx * x + gy * y + wave - amp * np.sin(phx) * np.sin(phy)

    def terrain_gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dz/dx, dz/dy) of :meth:`terrain_z`."""
        gx, gy, amp, lx, ly, phx, phy = self.terrain
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        ax, ay = 2 * np.pi * x / lx + phx, 2 * np.pi * y / ly + phy
        dzdx = gx + amp * (2 * np.pi / lx) * np.cos(ax) * np.sin(ay)
        dzdy = gy + amp * (2 * np.pi / ly) * np.sin(ax) * np.cos(ay)
        return dzdx, dzdy

    def surface_z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Walkable surface height: terrain plus the curb height inside blocks (sidewalks, yards)."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        z = self.terrain_z(x, y)
        for b in self.blocks:
            inside = (x > b.x0) & (x < b.x1) & (y > b.y0) & (y < b.y1)
            z = np.where(inside, z + b.curb_height, z)
        return z

    @property
    def intersections(self) -> np.ndarray:
        """(n, 2) street-centre-line crossings."""
        xs, ys = np.meshgrid(self.ns_streets_x, self.ew_streets_y, indexing="ij")
        return np.stack([xs.ravel(), ys.ravel()], axis=1)


@dataclass(frozen=True, eq=False)
class Scene:
    """Triangle mesh of the scene with labels.

    vertices: (n, 3) float64 map ENU m; triangles: (m, 3) int64 vertex indices;
    class_id: (m,) int16 index into :data:`CLASS_NAMES`; planar: (m,) bool;
    surface_id: (m,) int32 planar-surface id (-1 for clutter); layout: the geometry
    description the mesh was built from.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    class_id: np.ndarray
    planar: np.ndarray
    surface_id: np.ndarray
    layout: SceneLayout = field(default_factory=SceneLayout)
    seed: int = 0

    def __len__(self) -> int:
        return int(self.triangles.shape[0])

    def triangle_normals(self) -> np.ndarray:
        """(m, 3) unit normals (orientation arbitrary), float64."""
        v = self.vertices[self.triangles]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    def class_counts(self) -> dict[str, int]:
        """Number of triangles per class name."""
        counts = np.bincount(self.class_id, minlength=len(CLASS_NAMES))
        return {name: int(c) for name, c in zip(CLASS_NAMES, counts)}


# ----------------------------------------------------------------------------------- builder


class _MeshBuilder:
    """Accumulates triangles with labels; surface ids are allocated on request."""

    def __init__(self) -> None:
        self._verts: list[np.ndarray] = []
        self._tris: list[np.ndarray] = []
        self._cls: list[np.ndarray] = []
        self._planar: list[np.ndarray] = []
        self._surf: list[np.ndarray] = []
        self._nv = 0
        self._next_surface = 0

    def new_surface(self) -> int:
        self._next_surface += 1
        return self._next_surface - 1

    def add(self, verts: np.ndarray, tris: np.ndarray, cls: str, planar: bool, surface: int | np.ndarray) -> None:
        verts = np.asarray(verts, dtype=float).reshape(-1, 3)
        tris = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
        m = tris.shape[0]
        if m == 0:
            return
        self._verts.append(verts)
        self._tris.append(tris + self._nv)
        self._nv += verts.shape[0]
        self._cls.append(np.full(m, CLASS_ID[cls], dtype=np.int16))
        self._planar.append(np.full(m, planar, dtype=bool))
        self._surf.append(np.broadcast_to(np.asarray(surface, dtype=np.int32), (m,)).copy())

    def quads(self, corners: np.ndarray, cls: str, surface: int | np.ndarray | None = None, planar: bool = True) -> None:
        """Quads (k, 4, 3), corners in order around the quad; one new surface each unless given."""
        corners = np.asarray(corners, dtype=float).reshape(-1, 4, 3)
        k = corners.shape[0]
        if k == 0:
            return
        if surface is None:
            surface = np.array([self.new_surface() for _ in range(k)], dtype=np.int32)
        surf = np.broadcast_to(np.asarray(surface, dtype=np.int32), (k,))
        base = 4 * np.arange(k)[:, None]
        tris = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], axis=1).reshape(-1, 3)
        self.add(corners.reshape(-1, 3), tris, cls, planar, np.repeat(surf, 2))

    def polygon(self, pts: np.ndarray, cls: str, surface: int | None = None, planar: bool = True) -> None:
        """Convex planar polygon (k, 3) as a triangle fan."""
        pts = np.asarray(pts, dtype=float)
        k = pts.shape[0]
        tris = np.stack([np.zeros(k - 2, int), np.arange(1, k - 1), np.arange(2, k)], axis=1)
        self.add(pts, tris, cls, planar, self.new_surface() if surface is None else surface)

    def box(self, center: np.ndarray, size: tuple[float, float, float], yaw: float, cls: str,
            bottom: bool = False, top_cls: str | None = None, planar: bool = True) -> None:
        """Axis box of ``size`` (length along yaw, width, height) with its base centre at ``center``.

        ``planar=False`` for boxes too small to count as planar surfaces (lamp heads)."""
        L, W, H = size
        c, s = np.cos(yaw), np.sin(yaw)
        ex, ey = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
        ez = np.array([0.0, 0.0, 1.0])
        o = np.asarray(center, dtype=float)

        def P(a: float, b: float, h: float) -> np.ndarray:
            return o + a * ex + b * ey + h * ez

        l2, w2 = L / 2, W / 2
        sides = np.array([
            [P(-l2, -w2, 0), P(l2, -w2, 0), P(l2, -w2, H), P(-l2, -w2, H)],
            [P(l2, -w2, 0), P(l2, w2, 0), P(l2, w2, H), P(l2, -w2, H)],
            [P(l2, w2, 0), P(-l2, w2, 0), P(-l2, w2, H), P(l2, w2, H)],
            [P(-l2, w2, 0), P(-l2, -w2, 0), P(-l2, -w2, H), P(-l2, w2, H)],
        ])
        surf = None if planar else -1
        self.quads(sides, cls, surface=surf, planar=planar)
        self.quads(np.array([[P(-l2, -w2, H), P(l2, -w2, H), P(l2, w2, H), P(-l2, w2, H)]]), top_cls or cls,
                   surface=surf, planar=planar)
        if bottom:
            self.quads(np.array([[P(-l2, -w2, 0), P(-l2, w2, 0), P(l2, w2, 0), P(l2, -w2, 0)]]), cls,
                       surface=surf, planar=planar)

    def prism(self, center: np.ndarray, radius: float, height: float, sides: int, cls: str, top: bool = True) -> None:
        """Vertical regular prism (a pole or trunk), non-planar at the metre scale."""
        a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
        ring = np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros(sides)], axis=1) + center
        top_ring = ring + [0.0, 0.0, height]
        j = (np.arange(sides) + 1) % sides
        q = np.stack([ring, ring[j], top_ring[j], top_ring], axis=1)
        self.quads(q, cls, surface=-1, planar=False)
        if top:
            self.polygon(top_ring, cls, surface=-1, planar=False)

    def grid_surface(self, xe: np.ndarray, ye: np.ndarray, zfun, cell_class, surface: int) -> None:
        """Height field over the grid with edges xe, ye; cell_class(xc, yc) -> class names array."""
        X, Y = np.meshgrid(xe, ye, indexing="ij")
        Z = zfun(X, Y)
        verts = np.stack([X, Y, Z], axis=-1).reshape(-1, 3)
        nx, ny = len(xe), len(ye)
        i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
        v00 = (i * ny + j).ravel()
        v10, v01, v11 = v00 + ny, v00 + 1, v00 + ny + 1
        tris = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
        xc = 0.5 * (xe[:-1, None] + xe[1:, None]) + 0 * ye[None, :-1]
        yc = 0.5 * (ye[None, :-1] + ye[None, 1:]) + 0 * xe[:-1, None]
        names = np.asarray(cell_class(xc.ravel(), yc.ravel()))
        names = np.concatenate([names, names])
        for name in np.unique(names):
            sel = names == name
            self.add(verts, tris[sel], str(name), True, surface)

    def soup(self, centers: np.ndarray, sizes: np.ndarray, rng: np.random.Generator, cls: str) -> None:
        """Randomly oriented small triangles (clutter) centred at ``centers`` (k, 3) with circumradius sizes (k,)."""
        k = centers.shape[0]
        if k == 0:
            return
        a = rng.normal(size=(k, 3))
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        b = rng.normal(size=(k, 3))
        b -= np.sum(a * b, axis=1, keepdims=True) * a
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        phase = rng.uniform(0, 2 * np.pi, k)[:, None] + np.array([0.0, 2.1, 4.2]) + rng.uniform(-0.3, 0.3, (k, 3))
        r = sizes[:, None, None] * rng.uniform(0.6, 1.0, (k, 3, 1))
        verts = centers[:, None, :] + r * (np.cos(phase)[..., None] * a[:, None] + np.sin(phase)[..., None] * b[:, None])
        self.add(verts.reshape(-1, 3), np.arange(3 * k).reshape(k, 3), cls, False, -1)

    def build(self, layout: SceneLayout, seed: int) -> Scene:
        return Scene(
            vertices=np.concatenate(self._verts),
            triangles=np.concatenate(self._tris),
            class_id=np.concatenate(self._cls),
            planar=np.concatenate(self._planar),
            surface_id=np.concatenate(self._surf),
            layout=layout,
            seed=seed,
        )


# ----------------------------------------------------------------------------------- layout


def _edges(a: float, b: float, step: float, extra: tuple[float, ...] = ()) -> np.ndarray:
    """Grid edges from a to b with spacing <= step, including the breakpoints ``extra``."""
    pts = sorted({a, b, *[e for e in extra if a < e < b]})
    out = [np.array([pts[0]])]
    for lo, hi in zip(pts[:-1], pts[1:]):
        n = max(1, int(np.ceil((hi - lo) / step - 1e-9)))
        out.append(np.linspace(lo, hi, n + 1)[1:])
    return np.concatenate(out)


def default_layout(rng: np.random.Generator) -> SceneLayout:
    """The street grid with blocks; curb heights and terrain coefficients drawn from ``rng``."""
    base = SceneLayout()
    hw = base.road_half_width
    xs, ys = base.ns_streets_x, base.ew_streets_y
    x0, x1, y0, y1 = base.extent
    col_edges = [x0] + [v for x in xs for v in (x - hw, x + hw)] + [x1]
    row_edges = [y0] + [v for y in ys for v in (y - hw, y + hw)] + [y1]
    cols = list(zip(col_edges[0::2], col_edges[1::2]))
    rows = list(zip(row_edges[0::2], row_edges[1::2]))
    blocks = []
    for ci, (bx0, bx1) in enumerate(cols):
        for ri, (by0, by1) in enumerate(rows):
            sides = []
            if ci > 0:
                sides.append("W")
            if ci < len(cols) - 1:
                sides.append("E")
            if ri > 0:
                sides.append("S")
            if ri < len(rows) - 1:
                sides.append("N")
            inner = 0 < ci < len(cols) - 1 and 0 < ri < len(rows) - 1
            name = f"{'inner' if inner else 'outer'}_{ci}{ri}"
            blocks.append(Block(bx0, bx1, by0, by1, float(rng.uniform(0.10, 0.15)), name, tuple(sides)))
    terrain = (
        float(rng.uniform(-0.012, 0.012)),
        float(rng.uniform(-0.012, 0.012)),
        float(rng.uniform(0.2, 0.6)),
        float(rng.uniform(350, 500)),
        float(rng.uniform(350, 500)),
        float(rng.uniform(0, 2 * np.pi)),
        float(rng.uniform(0, 2 * np.pi)),
    )
    return SceneLayout(blocks=tuple(blocks), terrain=terrain)


@dataclass
class _Side:
    """A street-facing block side: corner origin, along direction, inward normal, length."""

    origin: np.ndarray
    along: np.ndarray
    inward: np.ndarray
    length: float
    margin0: float
    margin1: float


def _block_sides(b: Block) -> list[_Side]:
    ex, ey = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    sides = []
    inner = b.name.startswith("inner")
    # a side's houses keep clear of the corners when the neighbouring side also faces a street
    for s in b.street_sides:
        if s == "S":
            side = _Side(np.array([b.x0, b.y0]), ex, ey, b.x1 - b.x0, 0, 0)
            nb = ("W", "E")
        elif s == "N":
            side = _Side(np.array([b.x1, b.y1]), -ex, -ey, b.x1 - b.x0, 0, 0)
            nb = ("E", "W")
        elif s == "W":
            side = _Side(np.array([b.x0, b.y1]), -ey, ex, b.y1 - b.y0, 0, 0)
            nb = ("N", "S")
        else:
            side = _Side(np.array([b.x1, b.y0]), ey, -ex, b.y1 - b.y0, 0, 0)
            nb = ("S", "N")
        depth = min(b.x1 - b.x0, b.y1 - b.y0)
        side.margin0 = 23.0 if (nb[0] in b.street_sides and (inner or depth > 40)) else 4.0
        side.margin1 = 23.0 if (nb[1] in b.street_sides and (inner or depth > 40)) else 4.0
        if not inner:
            # outer blocks are one house deep: keep clear of the perpendicular street's houses
            side.margin0 = 6.0 if nb[0] in b.street_sides else side.margin0
            side.margin1 = 6.0 if nb[1] in b.street_sides else side.margin1
        sides.append(side)
    return sides


# ----------------------------------------------------------------------------------- objects


def _wall(mb: _MeshBuilder, p0: np.ndarray, p1: np.ndarray, z0: float, z1: float,
          holes: list[tuple[float, float, float, float, float]], cls: str = "facade",
          gable_apex: float | None = None) -> int:
    """Vertical wall from p0 to p1 (map xy, (2,)), heights z0..z1, with recessed openings.

    holes: (a0, a1, h0, h1, depth) along-wall and height (above z0) ranges of the openings;
    the wall's outward normal is to the right of p0 -> p1.  ``gable_apex``: height of a
    triangular gable on top (apex above the wall's middle).  Returns the wall's surface id.
    """
    d = p1 - p0
    L = float(np.hypot(*d))
    u = np.array([d[0] / L, d[1] / L, 0.0])
    n = np.array([u[1], -u[0], 0.0])  # outward
    o = np.array([p0[0], p0[1], z0])
    H = z1 - z0
    surf = mb.new_surface()

    def P(a: np.ndarray, h: np.ndarray) -> np.ndarray:
        return o + np.asarray(a)[..., None] * u + np.asarray(h)[..., None] * np.array([0, 0, 1.0])

    xs = np.unique(np.concatenate([[0.0, L], *[[h[0], h[1]] for h in holes]]))
    zs = np.unique(np.concatenate([[0.0, H], *[[h[2], h[3]] for h in holes]]))
    ac, hc = 0.5 * (xs[:-1] + xs[1:]), 0.5 * (zs[:-1] + zs[1:])
    A, Hh = np.meshgrid(ac, hc, indexing="ij")
    solid = np.ones(A.shape, dtype=bool)
    for a0, a1, h0, h1, _ in holes:
        solid &= ~((A > a0) & (A < a1) & (Hh > h0) & (Hh < h1))
    # merge solid cells along the wall within each height row to save triangles
    quads = []
    for j in range(len(hc)):
        i = 0
        while i < len(ac):
            if not solid[i, j]:
                i += 1
                continue
            k = i
            while k + 1 < len(ac) and solid[k + 1, j]:
                k += 1
            a0, a1, h0, h1 = xs[i], xs[k + 1], zs[j], zs[j + 1]
            quads.append([P(a0, h0), P(a1, h0), P(a1, h1), P(a0, h1)])
            i = k + 1
    mb.quads(np.array(quads), cls, surface=surf)
    for a0, a1, h0, h1, depth in holes:
        back = -depth * n
        pane = np.array([[P(a0, h0) + back, P(a1, h0) + back, P(a1, h1) + back, P(a0, h1) + back]])
        mb.quads(pane, "window")
        c = [P(a0, h0), P(a1, h0), P(a1, h1), P(a0, h1)]
        reveals = np.array([[c[i], c[(i + 1) % 4], c[(i + 1) % 4] + back, c[i] + back] for i in range(4)])
        mb.quads(reveals, "window")
    if gable_apex is not None:
        mb.polygon(np.array([P(0.0, H), P(L, H), P(L / 2, H + gable_apex)]), cls, surface=surf)
    return surf


def _window_holes(rng: np.random.Generator, L: float, storeys: int, floor_h: float,
                  door: bool) -> list[tuple[float, float, float, float, float]]:
    """Regularly spaced windows (and a door) on a wall of length L."""
    holes = []
    n = int((L - 1.2) // 3.0)
    if n <= 0:
        return holes
    w = float(rng.uniform(1.0, 1.4))
    h = float(rng.uniform(1.2, 1.45))
    depth = float(rng.uniform(0.05, 0.14))
    centers = (np.arange(n) + 0.5) * (L / n)
    door_i = int(rng.integers(n)) if door else -1
    for s in range(storeys):
        for i, c in enumerate(centers):
            if s == 0 and i == door_i:
                holes.append((c - 0.5, c + 0.5, 0.0, 2.15, 0.25))
                continue
            if rng.uniform() < 0.1:
                continue
            sill = s * floor_h + 0.95
            holes.append((c - w / 2, c + w / 2, sill, sill + h, depth))
    return holes


def _house(mb: _MeshBuilder, rng: np.random.Generator, corner: np.ndarray, along: np.ndarray,
           inward: np.ndarray, a0: float, width: float, d0: float, depth: float, zbase: float) -> None:
    """A house; footprint a0..a0+width along the street, d0..d0+depth from the block border."""

    def xy(a: float, d: float) -> np.ndarray:
        return corner + a * along + d * inward

    storeys = int(rng.choice([1, 2, 2, 2]))
    floor_h = float(rng.uniform(2.75, 3.0))
    eave = zbase + 0.3 + storeys * floor_h + float(rng.uniform(0.0, 0.4))
    pitch = np.radians(rng.uniform(28, 48))
    overhang = float(rng.uniform(0.3, 0.55))
    roof_kind = rng.choice(["gable_along", "gable_across", "hip"], p=[0.5, 0.3, 0.2])
    # footprint, counter-clockwise seen from above (outward normal to the right of each edge)
    c = [xy(a0, d0), xy(a0 + width, d0), xy(a0 + width, d0 + depth), xy(a0, d0 + depth)]
    area = 0.0
    for i in range(4):
        area += c[i][0] * c[(i + 1) % 4][1] - c[(i + 1) % 4][0] * c[i][1]
    if area < 0:  # counter-clockwise order: the outward normal is to the right of each edge
        c = c[::-1]
    # which edges are the street facade (between xy(a0,d0) and xy(a0+w,d0))
    z_floor = zbase - 0.3
    edges = [(c[i], c[(i + 1) % 4]) for i in range(4)]
    centre = 0.25 * sum(c)
    ridge_dir = along if roof_kind != "gable_across" else inward
    half_across = (depth if roof_kind != "gable_across" else width) / 2
    half_along = (width if roof_kind != "gable_across" else depth) / 2
    rise = half_across * np.tan(pitch)
    for p0, p1 in edges:
        e = (p1 - p0) / np.linalg.norm(p1 - p0)
        L = float(np.linalg.norm(p1 - p0))
        street = abs(np.dot(e, along)) > 0.9 and np.dot(0.5 * (p0 + p1) - centre, inward) < 0
        holes = _window_holes(rng, L, storeys, floor_h, door=street)
        holes = [(a, b, h0 + 0.3 + zbase - z_floor, h1 + 0.3 + zbase - z_floor, dd) for a, b, h0, h1, dd in holes]
        gable = None
        if roof_kind.startswith("gable") and abs(np.dot(e, ridge_dir)) < 0.1:
            gable = rise
        _wall(mb, p0, p1, z_floor, eave, holes, gable_apex=gable)
    # roof
    q = np.array([-ridge_dir[1], ridge_dir[0]])
    r3 = np.array([ridge_dir[0], ridge_dir[1], 0.0])
    q3 = np.array([q[0], q[1], 0.0])
    c3 = np.array([centre[0], centre[1], 0.0])
    z_low = eave - overhang * np.tan(pitch)
    z_ridge = eave + rise
    ha, hq = half_along + overhang, half_across + overhang

    def E(sa: float, sq: float) -> np.ndarray:
        return c3 + sa * ha * r3 + sq * hq * q3 + [0, 0, z_low]

    if roof_kind.startswith("gable"):
        R0, R1 = c3 - ha * r3 + [0, 0, z_ridge], c3 + ha * r3 + [0, 0, z_ridge]
        mb.quads(np.array([[E(-1, 1), E(1, 1), R1, R0], [E(1, -1), E(-1, -1), R0, R1]]), "roof")
    else:
        hr = max(half_along - half_across, 0.0)
        R0, R1 = c3 - hr * r3 + [0, 0, z_ridge], c3 + hr * r3 + [0, 0, z_ridge]
        mb.quads(np.array([[E(-1, 1), E(1, 1), R1, R0], [E(1, -1), E(-1, -1), R0, R1]]), "roof")
        mb.polygon(np.array([E(1, 1), E(1, -1), R1]), "roof")
        mb.polygon(np.array([E(-1, -1), E(-1, 1), R0]), "roof")
    if rng.uniform() < 0.8:
        s = float(rng.uniform(0.45, 0.7))
        pos = c3 + rng.uniform(-0.5, 0.5) * half_along * r3 + rng.choice([-1, 1]) * rng.uniform(0.8, 0.6 * half_across) * q3
        top = z_ridge + float(rng.uniform(0.5, 1.0))
        mb.box(pos + [0, 0, eave], (s, s, top - eave), float(np.arctan2(ridge_dir[1], ridge_dir[0])), "chimney")


def _crown(mb: _MeshBuilder, rng: np.random.Generator, center: np.ndarray, radii: np.ndarray,
           density: float, size: tuple[float, float]) -> None:
    """Tree crown / bush: random triangles uniformly in an ellipsoid (semi-axes radii)."""
    vol = 4.0 / 3.0 * np.pi * float(np.prod(radii))
    k = int(density * vol)
    d = rng.normal(size=(k, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.uniform(0, 1, k) ** (1 / 3)
    pts = center + d * r[:, None] * radii
    mb.soup(pts, rng.uniform(*size, k), rng, "vegetation")


def _tree(mb: _MeshBuilder, rng: np.random.Generator, layout: SceneLayout, xy: np.ndarray,
          big: bool = True) -> None:
    z0 = float(layout.surface_z(xy[0], xy[1]))
    if big:
        cr = float(rng.uniform(2.3, 3.8))
        ch = float(rng.uniform(2.0, 3.0))
        bottom = float(rng.uniform(3.6, 4.5))
        trunk_r = float(rng.uniform(0.12, 0.25))
    else:
        cr = float(rng.uniform(1.0, 1.8))
        ch = float(rng.uniform(1.0, 1.5))
        bottom = float(rng.uniform(1.2, 1.8))
        trunk_r = float(rng.uniform(0.06, 0.1))
    centre = np.array([xy[0], xy[1], z0 + bottom + ch])
    mb.prism(np.array([xy[0], xy[1], z0 - 0.2]), trunk_r, bottom + ch + 0.2, 8, "trunk", top=False)
    _crown(mb, rng, centre, np.array([cr, cr * rng.uniform(0.85, 1.15), ch]), 55.0, (0.12, 0.2))


def _hedge(mb: _MeshBuilder, rng: np.random.Generator, p0: np.ndarray, p1: np.ndarray, z0: float,
           height: float, thickness: float) -> None:
    d = p1 - p0
    L = float(np.linalg.norm(d))
    u = d / L
    n = np.array([-u[1], u[0]])
    k = int(280.0 * L * height * thickness)
    a = rng.uniform(0, L, k)
    b = rng.uniform(-thickness / 2, thickness / 2, k)
    h = rng.uniform(0.05, height, k)
    pts = np.column_stack([p0[0] + a * u[0] + b * n[0], p0[1] + a * u[1] + b * n[1], z0 + h])
    mb.soup(pts, rng.uniform(0.08, 0.14, k), rng, "vegetation")


def _fence(mb: _MeshBuilder, layout: SceneLayout, p0: np.ndarray, p1: np.ndarray, height: float,
           thickness: float) -> None:
    """Fence panel or low wall as a thin box between p0 and p1 (map xy) on the block surface."""
    d = p1 - p0
    L = float(np.linalg.norm(d))
    mid = 0.5 * (p0 + p1)
    z0 = float(np.min(layout.surface_z(np.array([p0[0], p1[0]]) * 0.999 + 0.001 * mid[0],
                                       np.array([p0[1], p1[1]]) * 0.999 + 0.001 * mid[1]))) - 0.05
    mb.box(np.array([mid[0], mid[1], z0]), (L, thickness, height + 0.05), float(np.arctan2(d[1], d[0])), "fence")


def _parked_car(mb: _MeshBuilder, rng: np.random.Generator, layout: SceneLayout, xy: np.ndarray, yaw: float) -> None:
    z0 = float(layout.terrain_z(xy[0], xy[1]))
    L = float(rng.uniform(4.0, 4.9))
    W = float(rng.uniform(1.72, 1.88))
    body_h = float(rng.uniform(0.65, 0.8))
    clearance = 0.28
    base = np.array([xy[0], xy[1], z0 + clearance])
    mb.box(base, (L, W, body_h), yaw, "car", bottom=True)
    cab_L = L * float(rng.uniform(0.45, 0.6))
    off = float(rng.uniform(-0.35, 0.0))
    cab = base + [off * np.cos(yaw), off * np.sin(yaw), body_h]
    mb.box(cab, (cab_L, W - 0.18, float(rng.uniform(0.4, 0.55))), yaw, "car")


def _street_light(mb: _MeshBuilder, layout: SceneLayout, xy: np.ndarray, toward: np.ndarray) -> None:
    z0 = float(layout.surface_z(xy[0], xy[1]))
    h = 6.5
    mb.prism(np.array([xy[0], xy[1], z0 - 0.1]), 0.075, h + 0.1, 12, "pole")
    arm = 0.7
    c = np.array([xy[0] + 0.5 * arm * toward[0], xy[1] + 0.5 * arm * toward[1], z0 + h - 0.12])
    mb.box(c, (arm + 0.15, 0.12, 0.12), float(np.arctan2(toward[1], toward[0])), "pole", bottom=True, planar=False)
    lamp = np.array([xy[0] + arm * toward[0], xy[1] + arm * toward[1], z0 + h - 0.3])
    mb.box(lamp, (0.5, 0.25, 0.2), float(np.arctan2(toward[1], toward[0])), "pole", bottom=True, planar=False)


def _sign(mb: _MeshBuilder, layout: SceneLayout, xy: np.ndarray, facing: np.ndarray) -> None:
    z0 = float(layout.surface_z(xy[0], xy[1]))
    mb.prism(np.array([xy[0], xy[1], z0 - 0.1]), 0.03, 2.7, 8, "pole")
    yaw = float(np.arctan2(facing[1], facing[0])) + np.pi / 2
    c = np.array([xy[0] + 0.06 * facing[0], xy[1] + 0.06 * facing[1], z0 + 2.0])
    mb.box(c, (0.63, 0.02, 0.63), yaw, "sign", bottom=True)


# ----------------------------------------------------------------------------------- the scene


def _scene_rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), 0x5CE7E]))


def scene_layout(seed: int = 1) -> SceneLayout:
    """The layout (streets, blocks, terrain) of the scene of ``seed``, without building meshes."""
    return default_layout(_scene_rng(seed))


def build_scene(seed: int = 1) -> Scene:
    """The residential scene of ``seed`` (deterministic).  About 0.6 M triangles."""
    rng = _scene_rng(seed)
    layout = default_layout(rng)
    mb = _MeshBuilder()
    hw, sw = layout.road_half_width, layout.sidewalk_width
    x0, x1, y0, y1 = layout.extent

    # --- ground: roads (complement of the blocks), block tops with sidewalk bands, curbs
    road_surface = mb.new_surface()
    col_edges = sorted({x0, x1, *[b.x0 for b in layout.blocks], *[b.x1 for b in layout.blocks]})
    row_edges = sorted({y0, y1, *[b.y0 for b in layout.blocks], *[b.y1 for b in layout.blocks]})
    for xa, xb in zip(col_edges[:-1], col_edges[1:]):
        for ya, yb in zip(row_edges[:-1], row_edges[1:]):
            xm, ym = 0.5 * (xa + xb), 0.5 * (ya + yb)
            if any(b.x0 < xm < b.x1 and b.y0 < ym < b.y1 for b in layout.blocks):
                continue
            mb.grid_surface(_edges(xa, xb, 2.0), _edges(ya, yb, 2.0), layout.terrain_z,
                            lambda xc, yc: np.full(xc.shape, "road"), road_surface)
    for b in layout.blocks:
        surf = mb.new_surface()
        xe = _edges(b.x0, b.x1, 2.0, (b.x0 + sw, b.x1 - sw))
        ye = _edges(b.y0, b.y1, 2.0, (b.y0 + sw, b.y1 - sw))

        def cell_class(xc: np.ndarray, yc: np.ndarray, b: Block = b) -> np.ndarray:
            near = np.zeros(xc.shape, dtype=bool)
            if "W" in b.street_sides:
                near |= xc < b.x0 + sw
            if "E" in b.street_sides:
                near |= xc > b.x1 - sw
            if "S" in b.street_sides:
                near |= yc < b.y0 + sw
            if "N" in b.street_sides:
                near |= yc > b.y1 - sw
            return np.where(near, "sidewalk", "ground")

        mb.grid_surface(xe, ye, lambda X, Y, b=b: layout.terrain_z(X, Y) + b.curb_height, cell_class, surf)
        corners = {"S": ((b.x1, b.y0), (b.x0, b.y0)), "E": ((b.x1, b.y1), (b.x1, b.y0)),
                   "N": ((b.x0, b.y1), (b.x1, b.y1)), "W": ((b.x0, b.y0), (b.x0, b.y1))}
        for s in b.street_sides:
            (pa, pb) = corners[s]
            pa, pb = np.array(pa), np.array(pb)
            L = float(np.linalg.norm(pb - pa))
            n = max(1, int(np.ceil(L / 2.0)))
            t = np.linspace(0, 1, n + 1)
            pts = pa + t[:, None] * (pb - pa)
            zb = layout.terrain_z(pts[:, 0], pts[:, 1])
            bot = np.column_stack([pts, zb])
            top = np.column_stack([pts, zb + b.curb_height])
            q = np.stack([bot[:-1], bot[1:], top[1:], top[:-1]], axis=1)
            mb.quads(q, "curb", surface=mb.new_surface())

    # --- houses, garages, fences, hedges, front-yard trees along every street-facing side
    taken: list[np.ndarray] = []  # axis-aligned footprints (xmin, ymin, xmax, ymax) already used

    def free(fp: np.ndarray, clearance: float = 1.5) -> bool:
        box = np.array([fp[:, 0].min() - clearance, fp[:, 1].min() - clearance,
                        fp[:, 0].max() + clearance, fp[:, 1].max() + clearance])
        for t in taken:
            if box[0] < t[2] and t[0] < box[2] and box[1] < t[3] and t[1] < box[3]:
                return False
        taken.append(box + [clearance, clearance, -clearance, -clearance])
        return True

    for b in layout.blocks:
        inner = b.name.startswith("inner")
        for side in _block_sides(b):
            a = side.margin0 + float(rng.uniform(0, 3))
            setback_line = sw
            while True:
                width = float(rng.uniform(9.0, 14.0))
                gap = float(rng.uniform(3.0, 8.0))
                if a + width + side.margin1 > side.length:
                    break
                setback = float(rng.uniform(3.0, 6.0))
                depth = float(rng.uniform(9.0, 12.0))
                maxdepth = (min(b.x1 - b.x0, b.y1 - b.y0) - 1.0) if not inner else 40.0
                depth = min(depth, maxdepth - setback - sw - 1.0)
                if depth < 6.0:
                    break
                d0 = sw + setback

                def xy(al: float, d: float, side: _Side = side) -> np.ndarray:
                    return side.origin + al * side.along + d * side.inward

                fp = np.array([xy(a, d0), xy(a + width, d0), xy(a + width, d0 + depth), xy(a, d0 + depth)])
                if not free(fp):
                    a += width + gap
                    continue
                zbase = float(np.min(layout.surface_z(fp[:, 0], fp[:, 1])))
                _house(mb, rng, side.origin, side.along, side.inward, a, width, d0, depth, zbase)
                # lot frontage: fence / wall / hedge along the sidewalk's back edge
                lot0, lot1 = a - gap / 2, a + width + gap / 2
                kind = rng.choice(["fence", "wall", "hedge", "none"], p=[0.4, 0.2, 0.3, 0.1])
                gate = float(rng.uniform(2.5, 3.5))
                gate_at_end = bool(rng.uniform() < 0.5)
                f0, f1 = (lot0, lot1 - gate) if gate_at_end else (lot0 + gate, lot1)
                p0, p1 = xy(f0, setback_line + 0.15), xy(f1, setback_line + 0.15)
                zf = float(np.min(layout.surface_z(np.array([p0[0], p1[0]]), np.array([p0[1], p1[1]]))))
                if kind == "fence":
                    _fence(mb, layout, p0, p1, float(rng.uniform(0.9, 1.3)), 0.04)
                elif kind == "wall":
                    _fence(mb, layout, p0, p1, float(rng.uniform(0.5, 0.9)), 0.22)
                elif kind == "hedge":
                    _hedge(mb, rng, xy(f0, setback_line + 0.6), xy(f1, setback_line + 0.6), zf,
                           float(rng.uniform(1.0, 1.8)), float(rng.uniform(0.6, 1.0)))
                if gap > 5.5 and rng.uniform() < 0.6:  # garage in the gap, beside the house
                    ga = a + width + gap / 2
                    gd = d0 + float(rng.uniform(0.5, 2.0))
                    gc = xy(ga, gd + 3.0)
                    gw = min(gap - 1.0, 3.2)
                    gfp = np.array([xy(ga - gw / 2, gd), xy(ga + gw / 2, gd + 6.0)])
                    if not free(gfp, clearance=0.3):
                        a += width + gap
                        continue
                    zg = float(np.min(layout.surface_z(np.array([gc[0]]), np.array([gc[1]])))) - 0.1
                    _garage(mb, rng, np.array([gc[0], gc[1], zg]), side.along, gw)
                if rng.uniform() < 0.35:  # small tree or bush in the front yard
                    _tree(mb, rng, layout, xy(a + rng.uniform(0.2, 0.8) * width, sw + 0.5 * setback + 0.3),
                          big=bool(rng.uniform() < 0.4))
                a += width + gap
        # back gardens of inner blocks: trees and bushes
        if inner:
            m = 24.0
            n_trees = int((b.x1 - b.x0 - 2 * m) * (b.y1 - b.y0 - 2 * m) / 600.0)
            for _ in range(n_trees):
                p = np.array([rng.uniform(b.x0 + m, b.x1 - m), rng.uniform(b.y0 + m, b.y1 - m)])
                _tree(mb, rng, layout, p, big=bool(rng.uniform() < 0.6))
            # corner lots: a tree and a hedge each
            for cx, cy, sx, sy in ((b.x0, b.y0, 1, 1), (b.x1, b.y0, -1, 1), (b.x0, b.y1, 1, -1), (b.x1, b.y1, -1, -1)):
                c = np.array([cx + sx * 13.0, cy + sy * 13.0])
                _tree(mb, rng, layout, c, big=True)
                z = float(layout.surface_z(cx + sx * 5, cy + sy * 5))
                _hedge(mb, rng, np.array([cx + sx * (sw + 0.7), cy + sy * 8.0]),
                       np.array([cx + sx * (sw + 0.7), cy + sy * 19.0]), z, 1.4, 0.8)

    # --- street furniture: lights, signs, parked cars and street trees in the parking lanes
    for xs_ in layout.ns_streets_x:
        _street_furniture(mb, rng, layout, np.array([xs_, y0]), np.array([xs_, y1]))
    for ys_ in layout.ew_streets_y:
        _street_furniture(mb, rng, layout, np.array([x0, ys_]), np.array([x1, ys_]))
    for ix, iy in layout.intersections:
        for sx, sy in ((1, 1), (-1, -1)):
            p = np.array([ix + sx * (hw + 0.4), iy + sy * (hw + 0.4)])
            _sign(mb, layout, p, np.array([0.0, -sy]))
    return mb.build(layout, seed)


def _garage(mb: _MeshBuilder, rng: np.random.Generator, base: np.ndarray, along: np.ndarray, width: float) -> None:
    yaw = float(np.arctan2(along[1], along[0]))
    h = float(rng.uniform(2.4, 2.9))
    mb.box(base, (width, 6.0, h), yaw, "facade", top_cls="roof")


def _street_furniture(mb: _MeshBuilder, rng: np.random.Generator, layout: SceneLayout,
                      p_start: np.ndarray, p_end: np.ndarray) -> None:
    """Street lights, parked cars and trees along one street centre line."""
    d = p_end - p_start
    L = float(np.linalg.norm(d))
    u = d / L
    left = np.array([-u[1], u[0]])
    hw = layout.road_half_width
    inter = layout.intersections

    def near_intersection(p: np.ndarray, r: float) -> bool:
        return bool(np.any(np.max(np.abs(inter - p), axis=1) < r))

    # street lights alternating sides every ~35 m, 0.5 m behind the curb
    s = float(rng.uniform(8, 20))
    side = 1
    while s < L:
        p = p_start + s * u + side * (hw + 0.5) * left
        if not near_intersection(p_start + s * u, 9.0):
            _street_light(mb, layout, p, -side * left)
        side = -side
        s += float(rng.uniform(30, 40))
    # parking lanes: trees and cars
    for side in (1, -1):
        s = float(rng.uniform(2, 8))
        while s < L - 3:
            c = p_start + s * u
            if near_intersection(c, hw + 8.0):
                s += 2.0
                continue
            p = c + side * layout.parking_offset * left
            r = rng.uniform()
            if r < 0.13:
                _tree(mb, rng, layout, p + side * 0.3 * left, big=True)
                s += 9.0
            elif r < 0.55:
                yaw = float(np.arctan2(u[1], u[0])) + (0.0 if side > 0 else np.pi) + rng.normal(0, 0.02)
                _parked_car(mb, rng, layout, p + side * rng.uniform(-0.1, 0.1) * left, yaw)
                s += float(rng.uniform(5.5, 7.0))
            else:
                s += float(rng.uniform(5.0, 12.0))


# ----------------------------------------------------------------------------------- ray casting


@dataclass(frozen=True, eq=False)
class Hits:
    """Ray-cast result: range (n,) m (inf = miss), triangle (n,) int64 (-1 = miss), unit normal (n, 3)."""

    range: np.ndarray
    triangle: np.ndarray
    normal: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.triangle >= 0


class RayCaster:
    """Exact ray casting against a :class:`Scene` (open3d BVH + float64 plane refinement).

    open3d works in float32 about ``centre``; the hit triangle's plane is then intersected
    with the float64 ray, so ranges are exact to ~1e-9 m relative to the float64 mesh.
    ``RayCaster.for_scene(scene)`` reuses one caster per scene object.
    """

    @classmethod
    def for_scene(cls, scene: Scene) -> RayCaster:
        caster = scene.__dict__.get("_caster")
        if caster is None:
            caster = cls(scene)
            object.__setattr__(scene, "_caster", caster)  # a cycle the GC collects with the scene
        return caster

    def __init__(self, scene: Scene, *, batch: int = 1_000_000) -> None:
        import open3d as o3d

        self.scene = scene
        self.centre = 0.5 * (scene.vertices.min(axis=0) + scene.vertices.max(axis=0))
        self._batch = batch
        self._o3d = o3d
        self._rc = o3d.t.geometry.RaycastingScene()
        v = (scene.vertices - self.centre).astype(np.float32)
        self._rc.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(scene.triangles.astype(np.uint32)))
        tv = scene.vertices[scene.triangles]
        n = np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0])
        self._normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        self._offsets = np.einsum("ij,ij->i", self._normals, tv[:, 0])

    def cast(self, origins: np.ndarray, directions: np.ndarray, max_range: float = np.inf) -> Hits:
        """First hits of rays origins (n, 3) + t directions (n, 3, unit) in map metres."""
        origins = np.asarray(origins, dtype=float)
        directions = np.asarray(directions, dtype=float)
        n = origins.shape[0]
        rng_out = np.full(n, np.inf)
        tri_out = np.full(n, -1, dtype=np.int64)
        for lo in range(0, n, self._batch):
            hi = min(n, lo + self._batch)
            rays = np.empty((hi - lo, 6), dtype=np.float32)
            rays[:, :3] = origins[lo:hi] - self.centre
            rays[:, 3:] = directions[lo:hi]
            res = self._rc.cast_rays(self._o3d.core.Tensor(rays))
            t = res["t_hit"].numpy().astype(float)
            prim = res["primitive_ids"].numpy().astype(np.int64)
            ok = np.isfinite(t) & (prim != 0xFFFFFFFF)
            idx = np.flatnonzero(ok)
            pi = prim[idx]
            nrm = self._normals[pi]
            o, d = origins[lo:hi][idx], directions[lo:hi][idx]
            den = np.einsum("ij,ij->i", nrm, d)
            with np.errstate(divide="ignore", invalid="ignore"):
                t_exact = (self._offsets[pi] - np.einsum("ij,ij->i", nrm, o)) / den
            good = np.abs(t_exact - t[idx]) < 1e-3 + 1e-5 * t[idx]
            t_ref = np.where(good, t_exact, t[idx])
            inr = t_ref <= max_range
            rng_out[lo + idx[inr]] = t_ref[inr]
            tri_out[lo + idx[inr]] = pi[inr]
        normals = np.zeros((n, 3))
        hit = tri_out >= 0
        normals[hit] = self._normals[tri_out[hit]]
        return Hits(range=rng_out, triangle=tri_out, normal=normals)


def point_plane_distance(scene: Scene, points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Signed distance (n,) m of points (n, 3) from the planes of the given triangles (n,) (indices)."""
    tv = scene.vertices[scene.triangles[triangles]]
    n = np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return np.einsum("ij,ij->i", points - tv[:, 0], n)


def write_scene(scene: Scene, ply_path: str | Path, labels_path: str | Path,
                origin_lla: tuple[float, float, float] | None = None) -> None:
    """scene.ply and scene_labels.npz.

    The PLY is binary little endian with float64 vertices (map ENU m) and per-face
    properties ``class_id`` (uchar), ``planar`` (uchar 0/1) and ``surface_id`` (int), so
    :func:`kls_fusion.io.clouds.read_mesh` returns the planar mask; ``origin_lla`` goes into
    a ``comment kls_crs origin_lla`` header line.  The npz holds class_id, planar,
    surface_id, class_names, class_albedo and the seed.
    """
    nv, nt = scene.vertices.shape[0], scene.triangles.shape[0]
    lines = ["ply", "format binary_little_endian 1.0", "comment kls_fusion simulated scene"]
    if origin_lla is not None:
        lines.append("comment kls_crs origin_lla {!r} {!r} {!r}".format(*map(float, origin_lla)))
    lines += [
        f"element vertex {nv}", "property double x", "property double y", "property double z",
        f"element face {nt}", "property list uchar int vertex_indices", "property uchar class_id",
        "property uchar planar", "property int surface_id", "end_header",
    ]
    vdt = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
    v = np.empty(nv, dtype=vdt)
    v["x"], v["y"], v["z"] = scene.vertices[:, 0], scene.vertices[:, 1], scene.vertices[:, 2]
    fdt = np.dtype([("n", "u1"), ("idx", "<i4", (3,)), ("class_id", "u1"), ("planar", "u1"), ("surface_id", "<i4")])
    f = np.empty(nt, dtype=fdt)
    f["n"] = 3
    f["idx"] = scene.triangles
    f["class_id"] = scene.class_id
    f["planar"] = scene.planar
    f["surface_id"] = scene.surface_id
    with open(ply_path, "wb") as fh:
        fh.write(("\n".join(lines) + "\n").encode("ascii"))
        fh.write(v.tobytes())
        fh.write(f.tobytes())
    np.savez_compressed(
        labels_path,
        class_id=scene.class_id,
        planar=scene.planar,
        surface_id=scene.surface_id,
        class_names=np.array(CLASS_NAMES),
        class_albedo=CLASS_ALBEDO,
        seed=scene.seed,
    )
