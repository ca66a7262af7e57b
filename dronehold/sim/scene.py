"""Scenes for the simulated AR.Drone 2: textured geometry, light, wind, disturbances.

A scene is what the simulated front camera sees (rectangles: a room shell, free
planes such as posters or a chessboard, boxes such as a table), what the bottom
sensors fly over (floor height and texture under the drone), the wind and the
timeline of disturbances (push, camera occlusion, navdata/video dropouts, wind
changes). `Scene.load(path)` reads a TOML scene file (format below) and raises
`ConfigError` naming the file and the key for anything wrong; tests and
benchmarks may also build scenes in code (`Scene()`, `add_plane`, `add_box`,
`add_chessboard`, `add_disturbance`). Used by `sim.render` (surfaces), `sim.core`
(start pose, wind, disturbances) and `sim.sensors` (floor below).

World frame is dronehold.geometry's: x right, y forward, z up; the floor is z = 0.

Scene file::

    [scene]
    name = "room"
    seed = 3                      # textures and gusts
    light = 0.35                  # 0..1 (1 = daylight); low light = high gain, noise, weak optical flow
    background_dn = 0             # grey level of the sky (outdoor scenes)
    [start]
    position_m = [0.0, 0.0]       # x, y; the drone stands on whatever is below
    yaw_deg = 0.0
    [wind]
    mean_m_s = [0.0, 0.0]         # world x, y
    gust_sigma_m_s = 0.0          # gusts: Ornstein-Uhlenbeck noise with this std
    gust_tau_s = 2.0
    [room]                        # optional: a box seen from inside (floor, ceiling, 4 walls)
    size_m = [5.0, 6.0, 2.6]      # x, y, z extent; centred on centre_m
    centre_m = [0.0, 1.0]
    floor = { type = "wood", scale_m = 0.3 }
    ceiling = "plain"
    walls = [{...}, {...}, {...}, {...}]   # -x, +x, -y, +y walls (or one table for all)
    [ground]                      # optional, outdoors: a square ground plane at z = 0
    size_m = 40.0; texture = {...}
    [[plane]]                     # a textured rectangle: origin + u (columns) + v (rows)
    origin_m = [...]; u_m = [...]; v_m = [...]; texture = {...}; two_sided = true
    [[box]]                       # an axis-aligned box turned by yaw_deg about its centre
    centre_m = [x, y]; size_m = [sx, sy, sz]; yaw_deg = 0; texture = {...}; top = {...}
    [[chessboard]]
    cols = 9; rows = 6; square_m = 0.05; centre_m = [x, y, z]; yaw_deg = 0; tilt_deg = 0
    [[disturbance]]
    type = "push"; t_s = 12.0; distance_m = 0.2; direction_deg = 90   # direction: world heading, clockwise from +y
    type = "occlusion" | "navdata_dropout" | "video_dropout"; t_s = ...; until_s = ...
    type = "wind"; t_s = ...; mean_m_s = [...]; gust_sigma_m_s = ...

Texture tables are described in `dronehold.sim.textures`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from dronehold.config import read_toml
from dronehold.errors import ConfigError
from dronehold.sim import textures

DISTURBANCE_KINDS = ("push", "occlusion", "navdata_dropout", "video_dropout", "wind")
MIP_LEVELS = 6


@dataclass
class Surface:
    """One textured rectangle: points origin + s*u + t*v, s, t in [0, 1]. The texture's
    columns run along u and its rows along v. One-sided surfaces are visible only
    from the side of cross(u, v)."""
    name: str
    origin: np.ndarray          # (3,) world, m
    u: np.ndarray               # (3,) world, m (full edge)
    v: np.ndarray               # (3,) world, m
    texture: np.ndarray         # uint8 (rows, cols), albedo with the surface's shading baked in
    layer: str = "object"       # "shell" surfaces (a room seen from inside) are drawn first
    group: int = -1             # surfaces of one box share a group (sorted together)
    two_sided: bool = True
    flow_quality: float = 0.0   # optical-flow lock quality when the drone flies over it
    pyramid: list[np.ndarray] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.origin = np.asarray(self.origin, float)
        self.u = np.asarray(self.u, float)
        self.v = np.asarray(self.v, float)
        if not self.pyramid:
            self.pyramid = [self.texture]
            while len(self.pyramid) < MIP_LEVELS and min(self.pyramid[-1].shape) >= 8:
                self.pyramid.append(cv2.pyrDown(self.pyramid[-1]))

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.u, self.v)
        return n / np.linalg.norm(n)

    @property
    def corners(self) -> np.ndarray:
        o, u, v = self.origin, self.u, self.v
        return np.array([o, o + u, o + u + v, o + v])

    @property
    def centre(self) -> np.ndarray:
        return self.origin + 0.5 * (self.u + self.v)


@dataclass(frozen=True)
class Chessboard:
    """A printed chessboard of cols x rows squares. Board frame (OpenCV's object
    points): origin at the first inner corner, x along a row, y down the rows, z into
    the board. `corners_world` is in cv2.findChessboardCorners order."""
    cols: int
    rows: int
    square_m: float
    T_world_from_board: np.ndarray

    @property
    def pattern_size(self) -> tuple[int, int]:
        """Inner corners per row, per column (what cv2.findChessboardCorners wants)."""
        return (self.cols - 1, self.rows - 1)

    def object_points(self) -> np.ndarray:
        nx, ny = self.pattern_size
        g = np.mgrid[0:nx, 0:ny].T.reshape(-1, 2) * self.square_m
        return np.hstack([g, np.zeros((len(g), 1))])

    def corners_world(self) -> np.ndarray:
        P = self.object_points()
        return P @ self.T_world_from_board[:3, :3].T + self.T_world_from_board[:3, 3]


@dataclass(frozen=True)
class Wind:
    mean_m_s: tuple[float, float] = (0.0, 0.0)    # world x, y
    gust_sigma_m_s: float = 0.0                    # std of the gust process
    gust_tau_s: float = 2.0                        # its correlation time


@dataclass(frozen=True)
class Disturbance:
    kind: str                         # one of DISTURBANCE_KINDS
    t_s: float                        # start (simulated seconds)
    until_s: float = 0.0              # end, for occlusion/dropouts
    distance_m: float = 0.0           # push: how far a level, uncontrolled drone would coast
    direction_deg: float = 0.0        # push: world heading, clockwise from +y (yaw convention)
    wind: Wind | None = None          # wind change


@dataclass
class Scene:
    name: str = "scene"
    seed: int = 0
    light: float = 0.5
    background_dn: float = 0.0        # grey level where no surface is hit (sky outdoors)
    start_xy_m: tuple[float, float] = (0.0, 0.0)
    start_yaw_deg: float = 0.0
    wind: Wind = field(default_factory=Wind)
    surfaces: list[Surface] = field(default_factory=list)
    supports: list[tuple[np.ndarray, float, int]] = field(default_factory=list)  # (footprint corners (4,2), top z, surface index)
    chessboards: list[Chessboard] = field(default_factory=list)
    disturbances: list[Disturbance] = field(default_factory=list)
    source: str = "<code>"
    _next_group: int = 0

    # ------------------------------------------------------------------ building

    def _rng(self, salt: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, salt, len(self.surfaces)])

    def add_plane(self, origin_m, u_m, v_m, texture: dict | str | np.ndarray = "noise", *, name: str = "plane",
                  layer: str = "object", two_sided: bool = True, group: int | None = None,
                  shade: float = 1.0, base_dir: Path | None = None, where: str | None = None) -> Surface:
        """Add a textured rectangle origin + s*u + t*v. `texture` is a texture table,
        a kind name or a uint8 image; `shade` (0..1) darkens it (faces turned from the light)."""
        u, v = np.asarray(u_m, float), np.asarray(v_m, float)
        size = (float(np.linalg.norm(u)), float(np.linalg.norm(v)))
        if min(size) <= 0 or np.linalg.norm(np.cross(u, v)) < 1e-9:
            raise ConfigError(f"{where or self.source}: plane '{name}' has zero area (u_m, v_m)")
        if isinstance(texture, np.ndarray):
            tex = np.asarray(texture, np.uint8)
            px_per_m = tex.shape[1] / size[0]
        else:
            tex, px_per_m = textures.make_texture(texture, size, self._rng(len(name)), base_dir or Path("."),
                                                  where or f"{self.source}: {name}")
        if shade != 1.0:
            tex = np.clip(tex.astype(np.float32) * shade, 0, 255).astype(np.uint8)
        s = Surface(name, np.asarray(origin_m, float), u, v, tex, layer=layer,
                    group=self._new_group() if group is None else group, two_sided=two_sided,
                    flow_quality=textures.flow_quality(tex, px_per_m))
        self.surfaces.append(s)
        return s

    def _new_group(self) -> int:
        self._next_group += 1
        return self._next_group

    def _face(self, centre, u, v, texture, name, layer, group, base_dir, where) -> Surface:
        centre, u, v = (np.asarray(a, float) for a in (centre, u, v))
        n = np.cross(u, v)
        # simple fixed lighting from above: floors/tops brightest, undersides darkest
        shade = 0.8 + 0.2 * float(n[2] / np.linalg.norm(n)) if layer == "object" else 1.0
        return self.add_plane(centre - 0.5 * u - 0.5 * v, u, v, texture, name=name, layer=layer,
                              two_sided=False, group=group, shade=shade, base_dir=base_dir, where=where)

    def _box_faces(self, centre, size, yaw_deg, side, top, bottom, *, inside: bool, name: str,
                   base_dir: Path | None, where: str | None) -> list[Surface]:
        """Faces of a box (outward-facing, or inward for a room). side: 4 textures (-x, +x, -y, +y)."""
        c = np.asarray(centre, float)
        sx, sy, sz = size
        a = math.radians(yaw_deg)
        ex = np.array([math.cos(a), -math.sin(a), 0.0])   # yaw clockwise: local x turns towards -y
        ey = np.array([math.sin(a), math.cos(a), 0.0])
        ez = np.array([0.0, 0.0, 1.0])
        group = self._new_group()
        layer = "shell" if inside else "object"
        sgn = -1.0 if inside else 1.0   # flipping u flips the visible side
        faces = [  # (face centre, u (columns), v (rows, downwards on walls), texture)
            (c - ex * sx / 2, sgn * ey * sy, -ez * sz, side[0], "-x"),
            (c + ex * sx / 2, -sgn * ey * sy, -ez * sz, side[1], "+x"),
            (c - ey * sy / 2, -sgn * ex * sx, -ez * sz, side[2], "-y"),
            (c + ey * sy / 2, sgn * ex * sx, -ez * sz, side[3], "+y"),
            (c + ez * sz / 2, sgn * ex * sx, ey * sy, top, "top"),
            (c - ez * sz / 2, sgn * ex * sx, -ey * sy, bottom, "bottom"),
        ]
        return [self._face(fc, u, v, tex, f"{name}.{fn}", layer, group, base_dir, where)
                for fc, u, v, tex, fn in faces if tex is not None]

    def add_room(self, size_m, centre_xy_m=(0.0, 0.0), *, floor="wood", ceiling="plain", walls="posters",
                 base_dir: Path | None = None, where: str | None = None) -> list[Surface]:
        sx, sy, sz = (float(x) for x in size_m)
        walls4 = list(walls) if isinstance(walls, list) else [walls] * 4
        if len(walls4) != 4:
            raise ConfigError(f"{where or self.source}: key 'room.walls' needs 4 textures (-x, +x, -y, +y) or one")
        centre = (centre_xy_m[0], centre_xy_m[1], sz / 2)
        return self._box_faces(centre, (sx, sy, sz), 0.0, walls4, ceiling, floor, inside=True, name="room",
                               base_dir=base_dir, where=where)

    def add_ground(self, size_m: float = 40.0, texture="noise", *, base_dir: Path | None = None,
                   where: str | None = None) -> Surface:
        """An outdoor ground plane at z = 0, size_m square around the origin."""
        h = size_m / 2
        return self.add_plane((-h, h, 0.0), (size_m, 0, 0), (0, -size_m, 0), texture, name="ground",
                              layer="shell", two_sided=False, base_dir=base_dir, where=where)

    def add_box(self, centre_xy_m, size_m, texture="wood", *, top=None, yaw_deg: float = 0.0, z0_m: float = 0.0,
                name: str = "box", base_dir: Path | None = None, where: str | None = None) -> list[Surface]:
        """A box standing at z0_m (default the floor); the drone can fly over its top
        (ultrasonic floor step) and land on it."""
        sx, sy, sz = (float(x) for x in size_m)
        if min(sx, sy, sz) <= 0:
            raise ConfigError(f"{where or self.source}: box '{name}' key 'size_m' must be positive")
        centre = (float(centre_xy_m[0]), float(centre_xy_m[1]), z0_m + sz / 2)
        faces = self._box_faces(centre, (sx, sy, sz), yaw_deg, [texture] * 4, top if top is not None else texture,
                                None, inside=False, name=name, base_dir=base_dir, where=where)
        top_face = faces[-1]
        foot = top_face.corners[:, :2]
        self.supports.append((foot, z0_m + sz, self.surfaces.index(top_face)))
        return faces

    def add_chessboard(self, cols: int, rows: int, square_m: float, T_world_from_board: np.ndarray,
                       px_per_square: int = 24) -> Chessboard:
        """A chessboard with a one-square white margin; see `Chessboard` for the board frame."""
        if cols < 3 or rows < 3 or square_m <= 0:
            raise ConfigError(f"{self.source}: chessboard needs cols, rows >= 3 and square_m > 0")
        T = np.asarray(T_world_from_board, float)
        m = 1  # margin squares
        nx, ny = cols + 2 * m, rows + 2 * m
        q = px_per_square
        yy, xx = np.mgrid[0:ny * q, 0:nx * q]
        sq_x, sq_y = xx // q - m, yy // q - m
        black = ((sq_x + sq_y) % 2 == 0) & (sq_x >= 0) & (sq_y >= 0) & (sq_x < cols) & (sq_y < rows)
        tex = np.where(black, 30, 225).astype(np.uint8)
        R, t = T[:3, :3], T[:3, 3]
        origin_b = np.array([-(1 + m) * square_m, -(1 + m) * square_m, 0.0])
        self.add_plane(R @ origin_b + t, R @ np.array([nx * square_m, 0, 0]), R @ np.array([0, ny * square_m, 0]),
                       tex, name="chessboard", two_sided=True)
        board = Chessboard(cols, rows, square_m, T)
        self.chessboards.append(board)
        return board

    def add_disturbance(self, d: Disturbance) -> None:
        if d.kind not in DISTURBANCE_KINDS:
            raise ConfigError(f"{self.source}: disturbance type {d.kind!r} is not one of {', '.join(DISTURBANCE_KINDS)}")
        self.disturbances.append(d)
        self.disturbances.sort(key=lambda x: x.t_s)

    # ------------------------------------------------------------------ queries

    def floor_below(self, x_m: float, y_m: float) -> tuple[float, float]:
        """(height of the surface below, its optical-flow quality): a box top or the floor."""
        best_z, best_q = 0.0, self._floor_quality()
        for foot, top_z, idx in self.supports:
            if top_z > best_z and _inside_quad(foot, x_m, y_m):
                best_z, best_q = top_z, self.surfaces[idx].flow_quality
        return best_z, best_q

    def _floor_quality(self) -> float:
        for s in self.surfaces:
            if s.name in ("room.bottom", "ground", "floor"):
                return s.flow_quality
        return 0.0

    # ------------------------------------------------------------------ loading

    @classmethod
    def load(cls, path: str | Path) -> "Scene":
        p = Path(path)
        return cls.from_dict(read_toml(p, "scene file"), str(p), p.parent)

    @classmethod
    def from_dict(cls, raw: dict, where: str = "<dict>", base_dir: Path = Path(".")) -> "Scene":
        r = _Reader(where)
        r.only(raw, "", ("scene", "start", "wind", "room", "ground", "plane", "box", "chessboard", "disturbance"))
        head = r.table(raw, "scene")
        r.only(head, "scene", ("name", "seed", "light", "background_dn", "description"))
        scene = cls(name=r.string(head, "scene.name", p=head.get("name", Path(where).stem)),
                    seed=int(r.number(head, "scene.seed", 0, integer=True)),
                    light=r.number(head, "scene.light", 0.5, lo=0.02, hi=1.0),
                    background_dn=r.number(head, "scene.background_dn", 0.0, lo=0.0, hi=255.0), source=where)
        start = r.table(raw, "start")
        r.only(start, "start", ("position_m", "yaw_deg"))
        scene.start_xy_m = tuple(r.vector(start, "start.position_m", 2, (0.0, 0.0)))
        scene.start_yaw_deg = r.number(start, "start.yaw_deg", 0.0)
        scene.wind = r.wind(r.table(raw, "wind"), "wind")
        if "room" in raw:
            room = r.table(raw, "room")
            r.only(room, "room", ("size_m", "centre_m", "floor", "ceiling", "walls"))
            scene.add_room(r.vector(room, "room.size_m", 3), tuple(r.vector(room, "room.centre_m", 2, (0.0, 0.0))),
                           floor=room.get("floor", "wood"), ceiling=room.get("ceiling", "plain"),
                           walls=room.get("walls", "posters"), base_dir=base_dir, where=f"{where}: [room]")
        if "ground" in raw:
            g = r.table(raw, "ground")
            r.only(g, "ground", ("size_m", "texture"))
            scene.add_ground(r.number(g, "ground.size_m", 40.0, lo=1.0), g.get("texture", "noise"),
                             base_dir=base_dir, where=f"{where}: [ground]")
        for i, pl in enumerate(r.array(raw, "plane")):
            k = f"plane[{i}]"
            r.only(pl, k, ("name", "origin_m", "u_m", "v_m", "texture", "two_sided"))
            scene.add_plane(r.vector(pl, f"{k}.origin_m", 3), r.vector(pl, f"{k}.u_m", 3), r.vector(pl, f"{k}.v_m", 3),
                            pl.get("texture", "noise"), name=str(pl.get("name", k)),
                            two_sided=bool(pl.get("two_sided", True)), base_dir=base_dir, where=f"{where}: {k}")
        for i, bx in enumerate(r.array(raw, "box")):
            k = f"box[{i}]"
            r.only(bx, k, ("name", "centre_m", "size_m", "yaw_deg", "z0_m", "texture", "top"))
            scene.add_box(r.vector(bx, f"{k}.centre_m", 2), r.vector(bx, f"{k}.size_m", 3), bx.get("texture", "wood"),
                          top=bx.get("top"), yaw_deg=r.number(bx, f"{k}.yaw_deg", 0.0),
                          z0_m=r.number(bx, f"{k}.z0_m", 0.0), name=str(bx.get("name", k)),
                          base_dir=base_dir, where=f"{where}: {k}")
        for i, cb in enumerate(r.array(raw, "chessboard")):
            k = f"chessboard[{i}]"
            r.only(cb, k, ("cols", "rows", "square_m", "centre_m", "yaw_deg", "tilt_deg"))
            cols = int(r.number(cb, f"{k}.cols", 9, integer=True, lo=3, hi=40))
            rows = int(r.number(cb, f"{k}.rows", 6, integer=True, lo=3, hi=40))
            sq = r.number(cb, f"{k}.square_m", 0.05, lo=0.005, hi=1.0)
            centre = np.array(r.vector(cb, f"{k}.centre_m", 3))
            scene.add_chessboard(cols, rows, sq, board_pose_facing(centre, r.number(cb, f"{k}.yaw_deg", 0.0),
                                                                    r.number(cb, f"{k}.tilt_deg", 0.0), cols, rows, sq))
        for i, d in enumerate(r.array(raw, "disturbance")):
            scene.add_disturbance(r.disturbance(d, f"disturbance[{i}]"))
        return scene


def board_pose_facing(centre_m, yaw_deg: float, tilt_deg: float, cols: int, rows: int, square_m: float) -> np.ndarray:
    """T_world_from_board for an upright board centred at centre_m whose printed side
    faces a viewer looking along heading yaw_deg (0 = looking along +y), tilted back by tilt_deg."""
    a, b = math.radians(yaw_deg), math.radians(tilt_deg)
    fwd = np.array([math.sin(a), math.cos(a), 0.0])      # viewer's look direction = board z (into the board)
    right = np.array([math.cos(a), -math.sin(a), 0.0])   # board x
    down = np.array([0.0, 0.0, -1.0])
    # tilt about the board's x axis
    z = fwd * math.cos(b) + np.array([0, 0, 1.0]) * math.sin(b)
    y = np.cross(z, right)
    if np.dot(y, down) < 0:
        y = -y
    R = np.stack([right, y, z], axis=1)
    T = np.eye(4)
    T[:3, :3] = R
    half = np.array([(cols - 2) * square_m / 2, (rows - 2) * square_m / 2, 0.0])
    T[:3, 3] = np.asarray(centre_m, float) - R @ half
    return T


def _inside_quad(quad: np.ndarray, x: float, y: float) -> bool:
    """Point in a convex quadrilateral (either winding)."""
    signs = []
    for i in range(4):
        ax, ay = quad[i]
        bx, by = quad[(i + 1) % 4]
        signs.append((bx - ax) * (y - ay) - (by - ay) * (x - ax))
    return all(s >= 0 for s in signs) or all(s <= 0 for s in signs)


class _Reader:
    """Typed access to a parsed scene file with errors naming the file and key."""

    def __init__(self, where: str) -> None:
        self.where = where

    def err(self, msg: str) -> ConfigError:
        return ConfigError(f"{self.where}: {msg}")

    def only(self, d: dict, prefix: str, keys: tuple[str, ...]) -> None:
        unknown = sorted(set(d) - set(keys))
        if unknown:
            name = f"{prefix}.{unknown[0]}" if prefix else unknown[0]
            raise self.err(f"unknown key '{name}' (known: {', '.join(keys)})")

    def table(self, d: dict, key: str) -> dict:
        v = d.get(key, {})
        if not isinstance(v, dict):
            raise self.err(f"'{key}' must be a table [{key}]")
        return v

    def array(self, d: dict, key: str) -> list[dict]:
        v = d.get(key, [])
        if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
            raise self.err(f"'{key}' must be an array of tables [[{key}]]")
        return v

    def string(self, d: dict, key: str, p) -> str:
        if not isinstance(p, str):
            raise self.err(f"key '{key}' must be a string, got {p!r}")
        return p

    def number(self, d: dict, key: str, default: float, *, lo: float | None = None, hi: float | None = None,
               integer: bool = False) -> float:
        name = key.rsplit(".", 1)[-1]
        v = d.get(name, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
            raise self.err(f"key '{key}' must be {'an integer' if integer else 'a number'}, got {v!r}")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise self.err(f"key '{key}' = {v} must be within [{lo}, {hi}]")
        return float(v)

    def vector(self, d: dict, key: str, n: int, default=None) -> list[float]:
        name = key.rsplit(".", 1)[-1]
        if name not in d:
            if default is None:
                raise self.err(f"missing key '{key}' ({n} numbers)")
            return list(default)
        v = d[name]
        if not isinstance(v, list) or len(v) != n or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v):
            raise self.err(f"key '{key}' must be a list of {n} numbers, got {v!r}")
        return [float(x) for x in v]

    def wind(self, d: dict, prefix: str) -> Wind:
        self.only(d, prefix, ("mean_m_s", "gust_sigma_m_s", "gust_tau_s"))
        return Wind(tuple(self.vector(d, f"{prefix}.mean_m_s", 2, (0.0, 0.0))),
                    self.number(d, f"{prefix}.gust_sigma_m_s", 0.0, lo=0.0, hi=20.0),
                    self.number(d, f"{prefix}.gust_tau_s", 2.0, lo=0.05, hi=600.0))

    def disturbance(self, d: dict, k: str) -> Disturbance:
        kind = d.get("type")
        if kind not in DISTURBANCE_KINDS:
            raise self.err(f"key '{k}.type' must be one of {', '.join(DISTURBANCE_KINDS)}, got {kind!r}")
        t = self.number(d, f"{k}.t_s", 0.0, lo=0.0)
        if kind == "push":
            self.only(d, k, ("type", "t_s", "distance_m", "direction_deg"))
            return Disturbance(kind, t, distance_m=self.number(d, f"{k}.distance_m", 0.2, lo=0.0, hi=20.0),
                               direction_deg=self.number(d, f"{k}.direction_deg", 0.0))
        if kind == "wind":
            self.only(d, k, ("type", "t_s", "mean_m_s", "gust_sigma_m_s", "gust_tau_s"))
            return Disturbance(kind, t, wind=self.wind({x: y for x, y in d.items() if x not in ("type", "t_s")}, k))
        self.only(d, k, ("type", "t_s", "until_s"))
        until = self.number(d, f"{k}.until_s", t + 1.0)
        if until <= t:
            raise self.err(f"key '{k}.until_s' ({until}) must be after '{k}.t_s' ({t})")
        return Disturbance(kind, t, until_s=until)
