"""Synthetic night UAV flights: a road scene at night seen from a moving drone, with exact ground truth.

No public night UAV sequence with ground truth is redistributable, so tests, the demo and training draw
sequences from here. Everything is deterministic by seed, and every frame is rendered from its own seeded
generator, so any frame can be rendered alone (`NightFlightScene.render`) and training can draw frame pairs
without rendering whole sequences.

The scene: a curving road with sidewalks, buildings and trees under street lamps (sodium or LED pools of
light, some off) and moonlight; a target (a vehicle with head- and tail-lights, or a pedestrian carrying a
torch) moving along the road; look-alike distractors in the same and the oncoming lane; a tree canopy that
hides the target for a few frames. The drone follows the target with lag, drifts, shakes, rotates and
changes altitude (scale change); optionally it looks away once (`out_of_view`): it pans until the target
leaves the view on one side, swings round and pans back, so the target re-enters from the other side. The
camera integrates linear radiance with motion blur, then adds shot and read noise, a colour cast and a tone
curve (`sensor.expose`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from mambatrack_ros.synthetic.draw import add_beam, add_glow, fill_ellipse, fill_polygon, motion_blur
from mambatrack_ros.synthetic.sensor import CameraParams, expose

TARGET_KINDS = ("vehicle", "person")

_LANE = 22.0  # lane width in world pixels (at zoom 1)
_ROAD_HALF = _LANE  # two lanes
_SIDEWALK = 10.0
_PATH_STEP = 2.0  # arc-length sampling of the road centre line
_ILLUM_SCALE = 4  # illumination is smooth: keep it at 1/4 resolution

_VEHICLE_COLOURS = {
    "white": (0.80, 0.80, 0.78), "silver": (0.55, 0.56, 0.58), "black": (0.05, 0.05, 0.06),
    "red": (0.55, 0.06, 0.05), "blue": (0.08, 0.15, 0.50), "yellow": (0.70, 0.55, 0.08),
    "green": (0.10, 0.35, 0.12),
}
_CLOTHING_COLOURS = {
    "dark": (0.07, 0.07, 0.08), "red": (0.50, 0.07, 0.06), "blue": (0.10, 0.16, 0.45),
    "white": (0.75, 0.75, 0.72), "yellow": (0.75, 0.65, 0.10),
}
_SODIUM = (1.0, 0.62, 0.28)
_LED = (0.90, 0.95, 1.0)


@dataclass(frozen=True)
class NightFlightConfig:
    """What kind of night flight to draw; the seed then picks one such flight.

    Ranges are (low, high) and are sampled uniformly per sequence.
    """

    width: int = 640
    height: int = 360
    num_frames: int = 100
    fps: float = 30.0
    target: str = "random"  # "vehicle", "person" or "random"
    num_distractors: int = 2
    occlusion: bool = True
    occlusion_frames: int = 8  # about how many frames the canopy hides the target
    out_of_view: bool = False  # the drone looks away once: the target leaves the view and comes back (the
    # same movers and drone path as without it; the world map grows to cover the look-away, so its texture differs)
    out_of_view_frames: int = 20  # frames the view is fully away (the pans out and back add a few)
    scale_range: float = 2.5  # max / min drone altitude factor over a cycle (target scale change)
    exposure: tuple[float, float] = (0.6, 1.4)
    photons: tuple[float, float] = (80.0, 300.0)  # electrons at digital white: fewer is noisier
    read_noise: tuple[float, float] = (1.0, 3.0)  # electrons
    color_cast: float = 0.25  # largest per-channel white-balance error
    shutter: float = 0.8  # exposure time / frame interval: the motion blur; 0 disables it
    camera_shake: float = 1.0  # scale of the drone's jitter
    rotation_deg: float = 8.0  # largest drone yaw swing

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"NightFlightConfig.{name}={getattr(self, name)!r}: {why}")

        if self.width < 64 or self.height < 64:
            raise bad("width" if self.width < 64 else "height", "must be at least 64 pixels")
        if self.num_frames < 1:
            raise bad("num_frames", "must be at least 1")
        if not self.fps > 0:
            raise bad("fps", "must be positive")
        if self.target not in (*TARGET_KINDS, "random"):
            raise bad("target", f"must be one of {(*TARGET_KINDS, 'random')}")
        if self.num_distractors < 0:
            raise bad("num_distractors", "must be >= 0")
        if self.occlusion_frames < 1:
            raise bad("occlusion_frames", "must be >= 1")
        if self.out_of_view and self.out_of_view_frames + 2 * _pan_frames(self.fps) > 0.6 * self.num_frames:
            raise bad("out_of_view_frames", f"with the pans ({_pan_frames(self.fps)} frames each way) it must fit "
                      f"in 60 % of num_frames={self.num_frames}")
        if self.scale_range < 1.0:
            raise bad("scale_range", "must be >= 1 (1 = constant altitude)")
        for name in ("exposure", "photons", "read_noise"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise bad(name, "must be a range (low, high) with 0 < low <= high")
        if not 0 <= self.color_cast < 1:
            raise bad("color_cast", "must be in [0, 1)")
        if not 0 <= self.shutter <= 1:
            raise bad("shutter", "must be in [0, 1]")
        if self.camera_shake < 0 or self.rotation_deg < 0:
            raise bad("camera_shake" if self.camera_shake < 0 else "rotation_deg", "must be >= 0")


@dataclass(frozen=True)
class SyntheticSequence:
    """A rendered flight. boxes: [N, 4] float64 xywh in frame pixels (clipped to the frame), always the
    true position even while hidden, NaN while out of view (`out_of_view` flights); visibility: [N]
    fraction of the box not covered by the canopy (0 out of view).
    """

    name: str
    frames: np.ndarray  # [N, H, W, 3] uint8 RGB
    boxes: np.ndarray
    visibility: np.ndarray
    prompt: str
    attributes: tuple[str, ...]
    fps: float
    seed: int
    config: NightFlightConfig = field(repr=False)

    def __len__(self) -> int:
        return len(self.frames)

    def stamps_ns(self, start_ns: int = 0) -> np.ndarray:
        """Frame time stamps at the sequence's rate (integer nanoseconds)."""
        return start_ns + np.round(np.arange(len(self)) * (1e9 / self.fps)).astype(np.int64)


@dataclass(frozen=True)
class _Mover:
    """A vehicle or pedestrian on the road. s: arc length per frame; lateral: offset from the centre line
    (positive to the left of the road direction); reverse: travels towards decreasing s.
    """

    kind: str
    s: np.ndarray
    lateral: float
    reverse: bool
    length: float
    width: float
    albedo: np.ndarray
    colour: str


class NightFlightScene:
    """Everything about one flight except the pixels; `render(i)` draws frame i on demand.

    Geometry, boxes and visibility are computed up front (cheap); the world map (albedo x illumination +
    emitters) is built once, and each frame warps it by the drone's pose and draws the moving parts.
    """

    def __init__(self, config: NightFlightConfig | None = None, seed: int = 0) -> None:
        config = config or NightFlightConfig()
        if int(seed) < 0:
            raise ValueError(f"seed={seed!r}: must be a non-negative integer")
        self.config = config
        self.seed = int(seed)
        rng = np.random.default_rng([self.seed, 0x6E69676874])  # scene draws; frames use [seed, i]
        n = config.num_frames
        self._t = np.arange(n) / config.fps
        kind = config.target if config.target != "random" else TARGET_KINDS[int(rng.integers(2))]
        self.target = self._make_target(rng, kind)
        extent = self._mover_extent(self.target, config.num_distractors)
        self._path_s, self._path, self._heading = _make_road(rng, extent)
        self.distractors = [self._make_distractor(rng, kind) for _ in range(config.num_distractors)]
        self._camera_pose(rng)
        self._occluder = self._make_occluder(rng) if config.occlusion else None
        self._shift_world()
        self.camera = CameraParams(
            exposure=float(rng.uniform(*config.exposure)), photons=float(rng.uniform(*config.photons)),
            read_noise=float(rng.uniform(*config.read_noise)),
            gains=tuple(float(g) for g in 1.0 + rng.uniform(-config.color_cast, config.color_cast, 3)))
        self._radiance, self._illum = self._build_world(rng)
        self.boxes = np.array([self._box(self.target, i) for i in range(n)], np.float64)
        self.visibility = np.array([self._visible(i) for i in range(n)], np.float64)
        if config.out_of_view:  # absent, as the benchmarks mark it; other flights keep their boxes as they were
            away = (self.boxes[:, 2] < 1) | (self.boxes[:, 3] < 1)
            self.boxes[away], self.visibility[away] = np.nan, 0.0
        self.prompt = _prompt(self.target)
        self.attributes = self._attributes()

    def __len__(self) -> int:
        return self.config.num_frames

    @property
    def name(self) -> str:
        return f"night_flight_{self.target.kind}_{self.seed:06d}"

    def distractor_boxes(self) -> np.ndarray:
        """[D, N, 4] boxes of the look-alikes per frame (clipped like the target's; zero size out of view),
        so an evaluation can tell a jump to a distractor from other failures.
        """
        n = len(self)
        return np.array([[self._box(d, i) for i in range(n)] for d in self.distractors], np.float64).reshape(-1, n, 4)

    # ----------------------------------------------------------------- movers
    def _make_target(self, rng: np.random.Generator, kind: str) -> _Mover:
        return self._mover(rng, kind, s0=0.0, reverse=False, lane=0)

    def _mover(self, rng: np.random.Generator, kind: str, s0: float, reverse: bool, lane: int,
               speed: float | None = None) -> _Mover:
        palette = _VEHICLE_COLOURS if kind == "vehicle" else _CLOTHING_COLOURS
        colour = str(rng.choice(sorted(palette)))
        if kind == "vehicle":
            speed = speed if speed is not None else rng.uniform(70.0, 150.0)
            length, width = rng.uniform(30.0, 42.0), rng.uniform(14.0, 18.0)
            lateral = (-1.0 if not reverse else 1.0) * _LANE / 2
        else:
            speed = speed if speed is not None else rng.uniform(25.0, 50.0)
            length, width = rng.uniform(18.0, 22.0), rng.uniform(8.0, 10.0)
            side = 1.0 if lane % 2 else -1.0
            lateral = side * (_ROAD_HALF + _SIDEWALK / 2)
        wobble = 1.0 + 0.1 * np.sin(2 * np.pi * self._t / rng.uniform(2.0, 5.0) + rng.uniform(0, 2 * np.pi))
        ds = np.concatenate([[0.0], np.cumsum(wobble[1:] * speed / self.config.fps)])
        s = s0 - ds if reverse else s0 + ds
        return _Mover(kind, s, lateral, reverse, float(length), float(width),
                      np.asarray(palette[colour], np.float32), colour)

    def _mover_extent(self, target: _Mover, n_distractors: int) -> tuple[float, float]:
        span = float(target.s[-1] - target.s[0])
        margin = 400.0 + span * (1.0 if n_distractors else 0.0)
        return -margin, float(target.s[-1]) + margin

    def _make_distractor(self, rng: np.random.Generator, target_kind: str) -> _Mover:
        kind = target_kind if rng.uniform() < 0.6 else TARGET_KINDS[1 - TARGET_KINDS.index(target_kind)]
        reverse = bool(rng.uniform() < 0.5)
        tgt = self.target
        if kind == "vehicle" and tgt.kind == "vehicle" and not reverse:
            # Same lane: keep a gap so they do not drive through each other.
            gap = rng.choice([-1.0, 1.0]) * rng.uniform(70.0, 160.0)
            speed = float((tgt.s[-1] - tgt.s[0]) / max(self._t[-1], 1e-9)) * rng.uniform(0.95, 1.05)
            return self._mover(rng, kind, s0=gap, reverse=False, lane=0, speed=speed or None)
        span = float(tgt.s[-1] - tgt.s[0])
        s0 = rng.uniform(0.2, 1.2) * span + 80.0 if reverse else rng.uniform(-0.5, 0.5) * span - 40.0
        return self._mover(rng, kind, s0=s0, reverse=reverse, lane=int(rng.integers(2)))

    def _pose(self, m: _Mover, i: int) -> tuple[np.ndarray, float]:
        """World position and heading (radians, direction of travel) of a mover at frame i."""
        s = m.s[i]
        xy = np.array([np.interp(s, self._path_s, self._path[:, 0]), np.interp(s, self._path_s, self._path[:, 1])])
        h = float(np.interp(s, self._path_s, self._heading))
        normal = np.array([np.sin(h), -np.cos(h)])
        return xy + m.lateral * normal, h + (np.pi if m.reverse else 0.0)

    # ----------------------------------------------------------------- drone
    def _camera_pose(self, rng: np.random.Generator) -> None:
        cfg, t = self.config, self._t
        n = len(t)
        # Sizes are in pixels of a 360-line frame; other resolutions see the same scene.
        z0 = (rng.uniform(0.9, 1.3) if self.target.kind == "vehicle" else rng.uniform(1.4, 2.0)) \
            * min(cfg.width, cfg.height) / 360.0
        amp = np.log(cfg.scale_range) / 2
        self._zoom = z0 * np.exp(amp * np.sin(2 * np.pi * t / rng.uniform(3.0, 8.0) + rng.uniform(0, 2 * np.pi)))
        yaw = np.deg2rad(cfg.rotation_deg) * rng.uniform(0.3, 1.0)
        self._theta = yaw * np.sin(2 * np.pi * t / rng.uniform(4.0, 10.0) + rng.uniform(0, 2 * np.pi))
        target_xy = np.array([self._pose(self.target, i)[0] for i in range(n)])
        alpha = 1.0 - np.exp(-1.0 / (cfg.fps * 0.4))
        follow = np.empty_like(target_xy)
        follow[0] = target_xy[0]
        for i in range(1, n):
            follow[i] = follow[i - 1] + alpha * (target_xy[i] - follow[i - 1])
        drift_amp = 0.15 * min(cfg.width, cfg.height) / self._zoom
        drift = np.stack([drift_amp * np.sin(2 * np.pi * t / rng.uniform(2.0, 6.0) + rng.uniform(0, 2 * np.pi))
                          for _ in range(2)], axis=1)
        shake = rng.normal(0.0, 1.5, (n, 2))
        for _ in range(int(rng.integers(1, 3))):  # gusts: a few frames of strong jitter, hence blur
            a = int(rng.integers(0, n))
            b = min(n, a + int(rng.integers(3, 7)))
            shake[a:b] += rng.normal(0.0, 7.0, (b - a, 2))
        shake *= cfg.camera_shake * min(cfg.width, cfg.height) / 360.0 / self._zoom[:, None]
        self._centre = follow + drift + shake
        if cfg.out_of_view:  # its own generator, so the rest of the flight is the one without the look-away
            self._centre += self._look_away(np.random.default_rng([self.seed, 0x6F6F76]))

    def _look_away(self, rng: np.random.Generator) -> np.ndarray:
        """[N, 2] camera offset: pan out along one direction, swing it half a turn while the target is out of
        view, pan back; far enough that the whole target leaves the frame.
        """
        cfg, n = self.config, self.config.num_frames
        pan, hold = _pan_frames(cfg.fps), cfg.out_of_view_frames
        first = int(rng.integers(int(0.25 * n), max(int(0.25 * n) + 1, n - 2 * pan - hold - int(0.15 * n))))
        k = np.arange(n) - first
        smooth = lambda x: np.clip(x, 0.0, 1.0) ** 2 * (3.0 - 2.0 * np.clip(x, 0.0, 1.0))  # noqa: E731
        out = smooth(k / pan) * (1.0 - smooth((k - pan - hold) / pan))
        angle = rng.uniform(0, 2 * np.pi) + np.pi * smooth((k - pan) / hold)
        reach = 1.3 * (0.5 * np.hypot(cfg.width, cfg.height) / self._zoom + self.target.length)
        return (out * reach)[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1)

    def _affine(self, i: int) -> np.ndarray:
        """2x3 map from world-map pixels to frame pixels at frame i."""
        z, th = self._zoom[i], self._theta[i]
        a = z * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        b = np.array([self.config.width / 2, self.config.height / 2]) - a @ self._centre[i]
        return np.hstack([a, b[:, None]])

    # ----------------------------------------------------------------- world
    def _make_occluder(self, rng: np.random.Generator) -> list[tuple[np.ndarray, float]]:
        """A tree canopy over the target's lane, sized to hide it for about `occlusion_frames`."""
        n = self.config.num_frames
        i = int(rng.integers(int(0.35 * n), max(int(0.65 * n), int(0.35 * n) + 1)))
        i = min(i, n - 1)
        xy, h = self._pose(self.target, i)
        per_frame = abs(float(self.target.s[min(i + 1, n - 1)] - self.target.s[max(i - 1, 0)])) / 2
        t = self.target
        radius = 0.5 * (per_frame * self.config.occlusion_frames + t.length) + 0.25 * t.width
        blobs = [(xy, radius)]
        for _ in range(4):  # a lumpy outline, still inside the radius
            ang = rng.uniform(0, 2 * np.pi)
            blobs.append((xy + 0.4 * radius * np.array([np.cos(ang), np.sin(ang)]),
                          radius * rng.uniform(0.45, 0.6)))
        return blobs

    def _shift_world(self) -> None:
        """Move the world origin so the world map covers every view of the flight and nothing more."""
        cfg = self.config
        half = 0.5 * np.hypot(cfg.width, cfg.height) / self._zoom + 8.0
        lo = (self._centre - half[:, None]).min(axis=0)
        hi = (self._centre + half[:, None]).max(axis=0)
        self._map_size = (int(np.ceil(hi[0] - lo[0])), int(np.ceil(hi[1] - lo[1])))
        self._path = self._path - lo
        self._centre = self._centre - lo
        if self._occluder is not None:
            self._occluder = [(xy - lo, r) for xy, r in self._occluder]

    def _build_world(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Return (radiance map, low-resolution illumination map) of the static world."""
        wm, hm = self._map_size
        albedo = _ground(rng, wm, hm)
        road_pts = self._path[::4]
        far = _ROAD_HALF + _SIDEWALK + 6.0
        for _ in range(int(wm * hm / 9000)):
            c = rng.uniform([0, 0], [wm, hm])
            size = rng.uniform(30.0, 120.0, 2)
            if np.min(np.hypot(*(road_pts - c).T)) < far + 0.5 * np.hypot(*size):
                continue
            if rng.uniform() < 0.35:  # a tree
                fill_ellipse(albedo, c[0], c[1], size[0] / 4, size[0] / 4, 0.0,
                             np.array([0.05, 0.10, 0.04]) * rng.uniform(0.7, 1.3))
                continue
            ang = rng.uniform(0, np.pi)
            corners = c + _rect(size[0], size[1], ang)
            fill_polygon(albedo, corners, np.full(3, rng.uniform(0.12, 0.45)) * rng.uniform(0.85, 1.15, 3))
        _polyline(albedo, self._path, 2 * (_ROAD_HALF + _SIDEWALK), (0.26, 0.26, 0.25))
        _polyline(albedo, self._path, 2 * _ROAD_HALF, (0.06, 0.06, 0.065))
        dash = int(24 / _PATH_STEP)
        for k in range(0, len(self._path) - dash, 2 * dash):
            _polyline(albedo, self._path[k:k + dash // 2 + 1], 1.5, (0.55, 0.50, 0.32))

        ill = np.empty((hm // _ILLUM_SCALE + 1, wm // _ILLUM_SCALE + 1, 3), np.float32)
        ill[:] = np.array([0.8, 0.9, 1.1], np.float32) * rng.uniform(0.004, 0.010)
        emit = np.zeros((hm, wm, 3), np.float32)
        lamp_colour = [_SODIUM, _LED][int(rng.integers(2))]
        spacing = rng.uniform(110.0, 170.0) / _PATH_STEP
        side = 1.0
        for k in np.arange(rng.uniform(0, spacing), len(self._path), spacing).astype(int):
            side = -side if rng.uniform() < 0.7 else side
            h = self._heading[k]
            xy = self._path[k] + side * (_ROAD_HALF + 0.7 * _SIDEWALK) * np.array([np.sin(h), -np.cos(h)])
            colour = np.array(lamp_colour if rng.uniform() < 0.85 else [_SODIUM, _LED][int(rng.integers(2))])
            if rng.uniform() < 0.15:  # a dead lamp: the light varies along the road
                continue
            add_glow(ill, *(xy / _ILLUM_SCALE), rng.uniform(28.0, 45.0) / _ILLUM_SCALE,
                     colour * rng.uniform(0.15, 0.45))
            add_glow(emit, *xy, 1.8, colour * 5.0)
            add_glow(emit, *xy, 6.0, colour * 0.35)
        for _ in range(int(rng.integers(3, 9))):  # shop signs and windows: small coloured lights
            xy = rng.uniform([0, 0], [wm, hm])
            colour = np.array([(1.0, 0.8, 0.5), (0.3, 0.6, 1.0), (1.0, 0.2, 0.4), (0.4, 1.0, 0.5)]
                              [int(rng.integers(4))])
            add_glow(ill, *(xy / _ILLUM_SCALE), 20.0 / _ILLUM_SCALE, colour * 0.12)
            add_glow(emit, *xy, rng.uniform(1.0, 2.5), colour * rng.uniform(1.0, 3.0))
        full = cv2.resize(ill, (wm, hm), interpolation=cv2.INTER_LINEAR)
        return albedo * full + emit, ill

    def _illum_at(self, xy: np.ndarray) -> np.ndarray:
        h, w = self._illum.shape[:2]
        x = int(np.clip(xy[0] / _ILLUM_SCALE, 0, w - 1))
        y = int(np.clip(xy[1] / _ILLUM_SCALE, 0, h - 1))
        return self._illum[y, x]

    # ----------------------------------------------------------------- geometry per frame
    def _image_pose(self, m: _Mover, i: int, aff: np.ndarray) -> tuple[np.ndarray, float, float]:
        xy, h = self._pose(m, i)
        return aff[:, :2] @ xy + aff[:, 2], h + float(self._theta[i]), float(self._zoom[i])

    def _outline(self, m: _Mover, i: int, aff: np.ndarray) -> np.ndarray:
        """Frame-pixel outline points whose bounding box is the mover's box."""
        q, h, z = self._image_pose(m, i, aff)
        if m.kind == "vehicle":
            return q + _rect(m.length * z, m.width * z, h)
        ax, ay = 0.5 * m.width * z, 0.5 * m.length * z  # pedestrians stand upright in the image
        return q + np.array([[-ax, -ay], [ax, -ay], [ax, ay], [-ax, ay]])

    def _box(self, m: _Mover, i: int) -> tuple[float, float, float, float]:
        pts = self._outline(m, i, self._affine(i))
        w, h = self.config.width, self.config.height
        x0, y0 = np.clip(pts.min(axis=0), 0, [w, h])
        x1, y1 = np.clip(pts.max(axis=0), 0, [w, h])
        return float(x0), float(y0), float(x1 - x0), float(y1 - y0)

    def _canopy(self, i: int, aff: np.ndarray) -> list[tuple[np.ndarray, float]]:
        if self._occluder is None:
            return []
        return [(aff[:, :2] @ xy + aff[:, 2], r * float(self._zoom[i])) for xy, r in self._occluder]

    def _visible(self, i: int) -> float:
        x, y, w, h = self.boxes[i]
        if w < 1 or h < 1:
            return 0.0
        blobs = self._canopy(i, self._affine(i))
        if not blobs:
            return 1.0
        mask = np.zeros((int(np.ceil(h)) + 1, int(np.ceil(w)) + 1), np.uint8)
        for c, r in blobs:
            cv2.circle(mask, (int(round(c[0] - x)), int(round(c[1] - y))), int(round(r)), 1, -1)
        return float(1.0 - mask[:-1, :-1].mean())

    # ----------------------------------------------------------------- pixels
    def render(self, index: int) -> np.ndarray:
        """Frame `index` as RGB uint8 (H, W, 3); the same pixels whenever and in whatever order called."""
        if not 0 <= index < len(self):
            raise IndexError(f"frame index {index} out of range for a {len(self)}-frame flight")
        cfg = self.config
        aff = self._affine(index)
        rad = cv2.warpAffine(self._radiance, aff, (cfg.width, cfg.height), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REFLECT101)
        for m in (*self.distractors, self.target):
            self._draw_mover(rad, m, index, aff)
        for c, r in self._canopy(index, aff):
            leaf = np.array([0.06, 0.10, 0.04], np.float32) * (self._illum_at(
                np.linalg.solve(aff[:, :2], c - aff[:, 2])) + 0.004)
            fill_ellipse(rad, c[0], c[1], r, r, 0.0, leaf)
        rad = cv2.GaussianBlur(rad, (3, 3), 0.6)
        if cfg.shutter > 0:
            prev = self._affine(index - 1 if index > 0 else min(index + 1, len(self) - 1))
            centre = np.linalg.solve(aff[:, :2], np.array([cfg.width / 2, cfg.height / 2]) - aff[:, 2])
            d = (aff[:, :2] @ centre + aff[:, 2]) - (prev[:, :2] @ centre + prev[:, 2])
            if index == 0:
                d = -d
            rad = motion_blur(rad, cfg.shutter * d[0], cfg.shutter * d[1])
        return expose(rad, np.random.default_rng([self.seed, index]), self.camera)

    def _draw_mover(self, rad: np.ndarray, m: _Mover, i: int, aff: np.ndarray) -> None:
        q, h, z = self._image_pose(m, i, aff)
        lit = self._illum_at(self._pose(m, i)[0]) + 0.01
        fwd = np.array([np.cos(h), np.sin(h)])
        side = np.array([-np.sin(h), np.cos(h)])
        if m.kind == "vehicle":
            front = q + fwd * 0.5 * m.length * z
            add_beam(rad, *front, h, 2.2 * m.length * z, 0.3 * m.width * z, np.array([0.30, 0.29, 0.25]))
            fill_polygon(rad, q + _rect(m.length * z, m.width * z, h), m.albedo * lit)
            glass = q + fwd * 0.18 * m.length * z
            fill_polygon(rad, glass + _rect(0.16 * m.length * z, 0.85 * m.width * z, h), m.albedo * lit * 0.25)
            for s in (-1.0, 1.0):
                corner = side * s * 0.35 * m.width * z
                add_glow(rad, *(front - fwd * z + corner), max(1.1 * z, 0.6), np.array([6.0, 5.8, 5.0]))
                add_glow(rad, *(q - fwd * (0.5 * m.length - 1.0) * z + corner), max(0.9 * z, 0.5),
                         np.array([2.5, 0.12, 0.06]))
        else:
            ax, ay = 0.5 * m.width * z, 0.5 * m.length * z
            add_beam(rad, *(q + np.array([0.0, 0.3 * ay])), h, 1.6 * m.length * z, 0.4 * m.width * z,
                     np.array([0.18, 0.18, 0.16]))
            fill_ellipse(rad, q[0], q[1] + 0.15 * ay, ax, 0.85 * ay, 0.0, m.albedo * lit)
            fill_ellipse(rad, q[0], q[1] - 0.75 * ay, 0.55 * ax, 0.25 * ay, 0.0,
                         np.array([0.35, 0.25, 0.2], np.float32) * lit)
            add_glow(rad, q[0] + 0.6 * ax * np.sign(fwd[0] or 1.0), q[1] - 0.1 * ay, max(1.0 * z, 0.6),
                     np.array([4.0, 4.0, 3.6]))

    # ----------------------------------------------------------------- description
    def _attributes(self) -> tuple[str, ...]:
        """UAV123/UAVDark-style attribute names, measured on this flight's ground truth."""
        visible = ~np.isnan(self.boxes[:, 0])  # out of view: NaN
        b, seen = self.boxes[visible], self.visibility[visible]
        attrs = ["low_illumination", "camera_motion"]
        area = np.maximum(b[:, 2] * b[:, 3], 1e-6)
        ratio = np.sqrt(area / area[0])
        if ratio.max() > 2.0 or ratio.min() < 0.5:
            attrs.append("scale_variation")
        aspect = np.maximum(b[:, 2], 1e-6) / np.maximum(b[:, 3], 1e-6)
        ar = aspect / aspect[0]
        if ar.max() > 2.0 or ar.min() < 0.5:
            attrs.append("aspect_ratio_change")
        if seen.min() < 0.05:
            attrs.append("full_occlusion")
        elif seen.min() < 0.95:
            attrs.append("partial_occlusion")
        if not visible.all():
            attrs.append("out_of_view")
        if any(d.kind == self.target.kind for d in self.distractors):
            attrs.append("similar_object")
        centres = self.boxes[:, :2] + self.boxes[:, 2:] / 2
        steps = np.hypot(*np.diff(centres, axis=0).T)  # NaN next to out-of-view frames
        if np.any(steps[np.isfinite(steps)] > 20.0):
            attrs.append("fast_motion")
        blur = np.array([np.hypot(*(self._affine(i)[:, 2] - self._affine(i - 1)[:, 2]))
                         for i in range(1, len(self))]) * self.config.shutter
        if blur.size and blur.max() > 4.0:
            attrs.append("motion_blur")
        light = np.array([self._illum_at(self._pose(self.target, i)[0]).mean() for i in range(len(self))])
        if light.max() > 3.0 * light.min():
            attrs.append("illumination_variation")
        return tuple(attrs)


def generate_sequence(config: NightFlightConfig | None = None, seed: int = 0) -> SyntheticSequence:
    """Render a whole synthetic night flight (deterministic by seed)."""
    scene = NightFlightScene(config, seed)
    frames = np.stack([scene.render(i) for i in range(len(scene))])
    return SyntheticSequence(scene.name, frames, scene.boxes.copy(), scene.visibility.copy(), scene.prompt,
                             scene.attributes, scene.config.fps, scene.seed, scene.config)


def generate_pair(config: NightFlightConfig | None = None, seed: int = 0, max_gap: int = 30,
                  min_visibility: float = 0.5) -> tuple[np.ndarray, tuple, np.ndarray, tuple, str]:
    """A (template frame, box, search frame, box, prompt) training pair from one flight, rendering only
    the two frames. Both frames are chosen where the target is at least `min_visibility` visible.
    """
    scene = NightFlightScene(config, seed)
    rng = np.random.default_rng([scene.seed, 0x70616972])
    ok = np.flatnonzero((scene.visibility >= min_visibility) & (scene.boxes[:, 2] >= 2) & (scene.boxes[:, 3] >= 2))
    if ok.size == 0:
        raise ValueError(f"seed={seed}: no frame with visibility >= {min_visibility}")
    a = int(rng.choice(ok))
    near = ok[np.abs(ok - a) <= max_gap]
    b = int(rng.choice(near))
    return (scene.render(a), tuple(scene.boxes[a]), scene.render(b), tuple(scene.boxes[b]), scene.prompt)


# --------------------------------------------------------------------- helpers
def _pan_frames(fps: float) -> int:
    """Frames of one look-away pan (0.6 s): quick, as a drone operator swings the camera."""
    return max(2, round(0.6 * fps))


def _make_road(rng: np.random.Generator, extent: tuple[float, float]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A gently curving road centre line sampled every _PATH_STEP px of arc length over `extent`:
    (arc length s, points xy, heading).
    """
    s = np.arange(extent[0], extent[1] + _PATH_STEP, _PATH_STEP)
    curvature = rng.uniform(1 / 900, 1 / 350) * np.sin(2 * np.pi * s / rng.uniform(500, 1500)
                                                      + rng.uniform(0, 2 * np.pi))
    heading = np.cumsum(curvature) * _PATH_STEP
    heading += rng.uniform(-np.pi, np.pi) - heading[np.searchsorted(s, 0.0)]
    xy = np.cumsum(np.stack([np.cos(heading), np.sin(heading)], axis=1) * _PATH_STEP, axis=0)
    xy -= xy[np.searchsorted(s, 0.0)]
    return s, xy, heading


def _ground(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """Grass or bare ground with blotches at two scales (upsampled noise is far cheaper than per-pixel)."""
    base = np.array([(0.12, 0.15, 0.08), (0.20, 0.19, 0.17), (0.16, 0.14, 0.11)][int(rng.integers(3))],
                    np.float32)
    coarse = cv2.resize(rng.uniform(0.6, 1.4, (h // 64 + 2, w // 64 + 2)).astype(np.float32), (w, h),
                        interpolation=cv2.INTER_CUBIC)
    fine = cv2.resize(rng.uniform(0.8, 1.2, (h // 4 + 2, w // 4 + 2)).astype(np.float32), (w, h),
                      interpolation=cv2.INTER_LINEAR)
    return (coarse * fine)[:, :, None] * base


def _rect(length: float, width: float, heading: float) -> np.ndarray:
    """Corners of a length x width rectangle centred at 0, long side along `heading`."""
    c, s = np.cos(heading), np.sin(heading)
    half = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], np.float64) * [length / 2, width / 2]
    return half @ np.array([[c, s], [-s, c]])


def _polyline(img: np.ndarray, pts: np.ndarray, thickness: float, rgb: tuple) -> None:
    shift = 2
    p = np.round(pts * (1 << shift)).astype(np.int32)
    cv2.polylines(img, [p], False, tuple(float(c) for c in rgb), thickness=max(int(round(thickness)), 1),
                  lineType=cv2.LINE_8, shift=shift)


def _prompt(m: _Mover) -> str:
    if m.kind == "vehicle":
        noun = "van" if m.length > 38 else "car"
        return f"the {m.colour} {noun} driving along the road with its headlights on"
    return f"the person in {m.colour} clothes walking on the sidewalk with a torch"
