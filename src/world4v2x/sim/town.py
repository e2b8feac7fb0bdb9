"""Towns and traffic for the CARLA-free simulator.

A town is a set of roads (a main road, straight or curved, plus crossing roads that make
intersections), lane-following routes over them (straight through, or turning at an
intersection), buildings set back from the roads, parked vehicles at the kerb and moving
patches of degraded sensing (rain / spray). Traffic moves kinematically at 10 Hz with the
Intelligent Driver Model (following, braking, stop-and-go at signalled intersections).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..geometry import footprint_distance

LANE_W = 3.5
DT = 0.1

# half extents (length, width, height) like CARLA's blueprints, with relative frequency
VEHICLE_TYPES = [
    ("car", (2.25, 0.95, 0.75), 0.55),
    ("sedan", (2.45, 1.06, 0.75), 0.20),
    ("suv", (2.40, 1.08, 0.90), 0.12),
    ("van", (2.65, 1.05, 1.20), 0.08),
    ("truck", (3.80, 1.30, 1.60), 0.05),
]
# the urban preset's mix: more vans and trucks, and buses (12 m x 2.55 m x 3.2 m), still the one
# vehicle class of the datasets; tall, long vehicles are what hides the others in a street
URBAN_VEHICLE_TYPES = [
    ("car", (2.25, 0.95, 0.75), 0.26),
    ("sedan", (2.45, 1.06, 0.75), 0.10),
    ("suv", (2.40, 1.08, 0.90), 0.08),
    ("van", (2.65, 1.05, 1.20), 0.16),
    ("truck", (3.80, 1.30, 1.60), 0.18),
    ("bus", (6.00, 1.27, 1.60), 0.22),
]
TOWN_KINDS = (("straight", 0.15), ("curve", 0.2), ("intersection", 0.4), ("grid", 0.25))


@dataclass(frozen=True)
class Layout:
    """How a town is laid out: the kinds drawn, lanes per direction, and the building blocks
    (setback from the road edge with its jitter, the gaps between blocks, the share of block
    slots built). The defaults are the demo / OPV2V-like towns."""

    kinds: tuple = TOWN_KINDS
    lanes: int = 2
    setback: float = 6.0
    setback_jitter: float = 6.0
    block_width: tuple = (10.0, 30.0)
    block_gap: tuple = (4.0, 20.0)
    block_prob: float = 0.75
    height: tuple = (5.0, 25.0)
    cross_prob: float = 0.6  # the share of block slots built along the crossing roads
    cross_gap: tuple = (5.0, 15.0)
    parked_gap: float | None = None  # metres between parked bumpers; None: 7 m between centres
    corner_clear: float = 8.0  # metres kept free of main-road blocks beyond a crossing road's edge


@dataclass
class Route:
    """A lane-following path: (K, 2) points every ``step`` metres, plus signalled stop lines."""

    pts: np.ndarray
    step: float
    stops: list  # (arc length of the stop line, signal group)

    @property
    def length(self) -> float:
        return self.step * (len(self.pts) - 1)

    def at(self, s: np.ndarray):
        """Arc length -> (x, y, heading)."""
        f = np.clip(np.asarray(s) / self.step, 0, len(self.pts) - 1.001)
        i = f.astype(int)
        w = (f - i)[..., None]
        p = self.pts[i] * (1 - w) + self.pts[i + 1] * w
        d = self.pts[i + 1] - self.pts[i]
        return p[..., 0], p[..., 1], np.arctan2(d[..., 1], d[..., 0])


def _resample(poly: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    q = np.arange(0, s[-1], step)
    return np.stack([np.interp(q, s, poly[:, 0]), np.interp(q, s, poly[:, 1])], axis=1)


@dataclass
class Town:
    kind: str
    half_length: float
    curve_amp: float
    curve_period: float
    cross_x: list
    routes: list = field(default_factory=list)
    buildings: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))  # x, y, z, dx, dy, dz, yaw
    rsu_spots: list = field(default_factory=list)  # (x, y)

    def main_y(self, x):
        return self.curve_amp * np.sin(2 * np.pi * np.asarray(x) / self.curve_period)


GROUND_CLASSES = ("road", "kerb", "building", "off-street")


def ground_class(town: Town, layout: Layout, xy: np.ndarray) -> np.ndarray:
    """(N,) labels (``GROUND_CLASSES``) of world BEV points (N, 2): inside a building's footprint;
    on a road (the main road, or a crossing road within its drawn length); at the kerb (between a
    road's edge and the building line: the parking strip and the pavement); off-street (the gaps
    between blocks and the ground behind them, where no vehicle of the simulator ever drives or
    parks)."""
    p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    road_half = layout.lanes * LANE_W
    building_line = road_half + layout.setback
    dy = np.abs(p[:, 1] - town.main_y(p[:, 0]))
    if town.cross_x:
        dx = np.min(np.abs(p[:, :1] - np.asarray(town.cross_x, dtype=np.float64)[None]), axis=1)
        dx = np.where(np.abs(p[:, 1]) <= town.half_length * 0.6, dx, np.inf)
    else:
        dx = np.full(len(p), np.inf)
    out = np.full(len(p), "off-street", dtype=object)
    out[np.minimum(dy, dx) < building_line] = "kerb"
    out[np.minimum(dy, dx) < road_half] = "road"
    b = town.buildings
    if len(b) and len(p):
        inside = (footprint_distance(p, b[:, :7]) == 0).any(axis=1)
        out[inside] = "building"
    return out


def make_town(rng: np.random.Generator, half_length: float, layout: Layout = Layout()) -> Town:
    """Draws a town: ``straight``, ``curve``, ``intersection`` or ``grid`` (two crossings)."""
    lanes = layout.lanes
    kind = rng.choice([k for k, _ in layout.kinds], p=[p for _, p in layout.kinds])
    amp = float(rng.uniform(6, 14)) if kind == "curve" else 0.0
    period = float(rng.uniform(2.0, 3.0) * half_length)
    if kind == "intersection":
        cross = [float(rng.uniform(-0.25, 0.25) * half_length)]
    elif kind == "grid":
        c = float(rng.uniform(0.3, 0.45) * half_length)
        cross = [-c, c]
    else:
        cross = []
    town = Town(str(kind), half_length, amp, period, cross)
    step = 0.5
    xs = np.arange(-half_length, half_length + step, step)
    offsets = [LANE_W * (k + 0.5) for k in range(lanes)]
    # main road lanes: +x on y < 0 (right-hand traffic in these coordinates), -x on y > 0
    for off in offsets:
        for sign in (1, -1):
            yy = town.main_y(xs) - sign * off
            poly = np.stack([xs, yy], axis=1)[:: sign]
            stops = [(abs(poly[0, 0] - (cx - sign * (lanes * LANE_W + 2.0))), 0) for cx in cross]
            town.routes.append(Route(_resample(poly, step), step, stops))
    # crossing roads and turns
    for cx in cross:
        ys = np.arange(-half_length * 0.6, half_length * 0.6 + step, step)
        for off in offsets:
            for sign in (1, -1):
                poly = np.stack([np.full_like(ys, cx + sign * off), ys], axis=1)[:: sign]
                stop = (abs(poly[0, 1] - (-sign * (lanes * LANE_W + 2.0))), 1)
                town.routes.append(Route(_resample(poly, step), step, [stop]))
        # right turns from the main road onto the crossing road (quarter circles)
        for sign in (1, -1):
            off = offsets[0]
            r = lanes * LANE_W + 1.0
            y_lane = -sign * off
            x_in = cx - sign * (off + r)  # the arc ends on the crossing lane at x = cx - sign * off
            straight = np.stack([np.linspace(-sign * half_length, x_in, 200), np.full(200, y_lane)], axis=1)
            theta = np.linspace(0, np.pi / 2, 30)
            # turn towards -sign*y (the right-hand side for this direction)
            arc = np.stack([x_in + sign * r * np.sin(theta), y_lane - sign * r * (1 - np.cos(theta))], axis=1)
            exit_x = arc[-1, 0]
            tail = np.stack([np.full(120, exit_x), np.linspace(arc[-1, 1], -sign * half_length * 0.6, 120)], axis=1)
            poly = np.concatenate([straight, arc[1:], tail[1:]])
            stop_s = float(np.hypot(*(straight[-1] - straight[0]))) - 2.0
            town.routes.append(Route(_resample(poly, step), step, [(stop_s, 0)]))
        road_half = lanes * LANE_W
        for sx in (-1, 1):
            for sy in (-1, 1):
                town.rsu_spots.append((cx + sx * (road_half + 2.0), sy * (road_half + 2.0)))
    town.buildings = _buildings(rng, town, layout)
    return town


def _buildings(rng, town: Town, layout: Layout) -> np.ndarray:
    """Blocks of buildings beside the main road, leaving the intersections free."""
    out = []
    lanes = layout.lanes
    setback = lanes * LANE_W + layout.setback
    x = -town.half_length
    while x < town.half_length:
        w = float(rng.uniform(*layout.block_width))
        gap = float(rng.uniform(*layout.block_gap))
        cxm = x + w / 2
        if (all(abs(cxm - c) > lanes * LANE_W + w / 2 + layout.corner_clear for c in town.cross_x)
                and rng.random() < layout.block_prob):
            for side in (-1, 1):
                if rng.random() < 0.8:
                    depth = float(rng.uniform(8, 20))
                    h = float(rng.uniform(*layout.height))
                    y0 = town.main_y(cxm) + side * (setback + depth / 2 + rng.uniform(0, layout.setback_jitter))
                    slope = np.arctan(np.gradient(town.main_y(np.array([cxm - 1, cxm, cxm + 1])))[1])
                    out.append([cxm, y0, h / 2, w, depth, h, slope])
        x += w + gap
    for cx in town.cross_x:
        y = lanes * LANE_W + 10
        while y < town.half_length * 0.6:
            d = float(rng.uniform(10, 25))
            for side in (-1, 1):
                if rng.random() < layout.cross_prob:
                    h = float(rng.uniform(layout.height[0], min(20.0, layout.height[1])))
                    for sy in (-1, 1):
                        out.append([cx + side * (lanes * LANE_W + layout.setback + 6), sy * (y + d / 2), h / 2, 10, d, h, 0.0])
            y += d + float(rng.uniform(*layout.cross_gap))
    return np.asarray(out, dtype=np.float64).reshape(-1, 7)


@dataclass
class Traffic:
    """Vehicle state, all arrays of length V."""

    ids: np.ndarray
    route: np.ndarray  # route index, -1 for parked
    s: np.ndarray  # arc length
    v: np.ndarray  # m/s
    v0: np.ndarray  # desired speed
    half: np.ndarray  # (V, 3) half extents
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray  # radians
    parked: np.ndarray  # bool


def spawn_traffic(rng, town: Town, n_moving: int, n_parked: int, lanes: int, types=VEHICLE_TYPES,
                  parked_gap: float | None = None) -> Traffic:
    """Places moving vehicles along routes (spaced) and parked vehicles at the kerb (``types``:
    (name, half extents, frequency) to draw from)."""
    probs = np.array([t[2] for t in types])
    probs /= probs.sum()
    routes, ss = [], []
    occupied: dict = {}
    tries = 0
    while len(routes) < n_moving and tries < n_moving * 50:
        tries += 1
        r = int(rng.integers(len(town.routes)))
        s = float(rng.uniform(0, town.routes[r].length * 0.85))
        if any(abs(s - o) < 14 for o in occupied.get(r, [])):
            continue
        occupied.setdefault(r, []).append(s)
        routes.append(r)
        ss.append(s)
    n = len(routes)
    kinds = rng.choice(len(types), size=n + n_parked, p=probs)
    half = np.array([types[k][1] for k in kinds], dtype=np.float64)
    half *= rng.uniform(0.95, 1.05, size=(len(kinds), 1))
    px, py, pyaw = [], [], []
    tries = 0
    while len(px) < n_parked and tries < (n_moving + n_parked) * 50:
        tries += 1
        x = float(rng.uniform(-town.half_length * 0.9, town.half_length * 0.9))
        side = 1 if rng.random() < 0.5 else -1
        if any(abs(x - c) < lanes * LANE_W + 8 for c in town.cross_x):
            continue
        if parked_gap is None:
            clear = [7.0] * len(px)
        else:
            mine = half[n + len(px), 0]
            clear = [mine + half[n + j, 0] + parked_gap for j in range(len(px))]
        if any(abs(x - ox) < c and np.sign(oy - town.main_y(ox)) == side for ox, oy, c in zip(px, py, clear)):
            continue
        px.append(x)
        py.append(float(town.main_y(x)) + side * (lanes * LANE_W + 1.3))
        pyaw.append(0.0 if side < 0 else np.pi)
    n_parked = len(px)
    half = half[: n + n_parked]
    ids = rng.choice(np.arange(200, 9000), size=n + n_parked, replace=False)
    tr = Traffic(
        ids=ids.astype(np.int64),
        route=np.array(routes + [-1] * n_parked, dtype=np.int64),
        s=np.array(ss + [0.0] * n_parked),
        v=np.concatenate([rng.uniform(3, 10, n), np.zeros(n_parked)]),
        v0=np.concatenate([rng.uniform(8, 15, n), np.zeros(n_parked)]),
        half=half,
        x=np.zeros(n + n_parked),
        y=np.zeros(n + n_parked),
        yaw=np.zeros(n + n_parked),
        parked=np.array([False] * n + [True] * n_parked),
    )
    tr.x[n:], tr.y[n:], tr.yaw[n:] = px, py, pyaw
    _place(tr, town)
    return tr


def _place(tr: Traffic, town: Town) -> None:
    for r in np.unique(tr.route[~tr.parked]):
        m = (tr.route == r) & ~tr.parked
        x, y, h = town.routes[r].at(tr.s[m])
        tr.x[m], tr.y[m], tr.yaw[m] = x, y, h


def signal_green(group: int, t: float, cycle: float = 16.0) -> bool:
    """Two-phase signal: group 0 (main road) green in the first half of the cycle."""
    phase = (t % cycle) < cycle / 2
    return phase if group == 0 else not phase


def step_traffic(tr: Traffic, town: Town, t: float, rng) -> None:
    """One 100 ms step of IDM car following with signals; vehicles leaving a route re-enter it."""
    mv = ~tr.parked
    if not mv.any():
        return
    idx = np.nonzero(mv)[0]
    hx, hy = np.cos(tr.yaw[idx]), np.sin(tr.yaw[idx])
    dx = tr.x[None, :] - tr.x[idx, None]
    dy = tr.y[None, :] - tr.y[idx, None]
    ahead = dx * hx[:, None] + dy * hy[:, None]
    lateral = np.abs(-dx * hy[:, None] + dy * hx[:, None])
    lat_lim = np.maximum(1.6, tr.half[None, :, 1] + 0.8)
    cand = (ahead > 0.5) & (lateral < lat_lim)
    cand[np.arange(len(idx)), idx] = False
    gap_all = np.where(cand, ahead - tr.half[None, :, 0] - tr.half[idx, None, 0], np.inf)
    lead = np.argmin(gap_all, axis=1)
    gap = gap_all[np.arange(len(idx)), lead]
    dv = np.where(np.isfinite(gap), tr.v[idx] - tr.v[lead], 0.0)
    for k, i in enumerate(idx):
        rt = town.routes[tr.route[i]]
        for stop_s, group in rt.stops:
            d = stop_s - tr.s[i] - tr.half[i, 0]
            if 0 < d < 50 and not signal_green(group, t) and d < gap[k]:
                # a vehicle that cannot stop comfortably any more drives on (amber)
                if tr.v[i] ** 2 / (2 * max(d, 0.1)) < 4.0:
                    gap[k], dv[k] = d, tr.v[i]
    a_max, b_comf, s0, th = 1.5, 2.0, 2.0, 1.2
    v = tr.v[idx]
    s_star = s0 + v * th + v * dv / (2 * np.sqrt(a_max * b_comf))
    acc = a_max * (1 - (v / tr.v0[idx]) ** 4 - (np.maximum(s_star, 0) / np.maximum(gap, 0.1)) ** 2)
    acc = np.clip(acc, -8.0, a_max)
    v_new = np.maximum(v + acc * DT, 0.0)
    tr.s[idx] += 0.5 * (v + v_new) * DT
    tr.v[idx] = v_new
    for i in idx:
        rt = town.routes[tr.route[i]]
        if tr.s[i] >= rt.length - 1.0:
            # re-enter at the start of the route (far outside the sensors' view) once it is free
            x0, y0 = rt.pts[0]
            others = np.hypot(tr.x - x0, tr.y - y0)
            others[i] = np.inf
            if others.min() > 15.0:
                tr.s[i] = 0.0
                tr.v[i] = float(rng.uniform(5, 10))
            else:
                tr.s[i], tr.v[i] = rt.length - 1.0, 0.0
    _place(tr, town)


@dataclass
class Patches:
    """Moving discs of degraded sensing (heavy rain, spray): extra dropout and range noise."""

    xy: np.ndarray  # (K, 2)
    vel: np.ndarray  # (K, 2)
    radius: np.ndarray  # (K,)

    def step(self) -> None:
        self.xy = self.xy + self.vel * DT

    def inside(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if len(self.radius) == 0:
            return np.zeros(np.shape(x), dtype=bool)
        d2 = (x[..., None] - self.xy[:, 0]) ** 2 + (y[..., None] - self.xy[:, 1]) ** 2
        return (d2 < self.radius**2).any(axis=-1)


def make_patches(rng, town: Town, n: int) -> Patches:
    xy = np.stack([rng.uniform(-town.half_length * 0.5, town.half_length * 0.5, n), rng.uniform(-20, 20, n)], axis=1)
    ang = rng.uniform(0, 2 * np.pi, n)
    spd = rng.uniform(1.0, 4.0, n)
    return Patches(xy, np.stack([np.cos(ang) * spd, np.sin(ang) * spd], axis=1), rng.uniform(6, 16, n))
