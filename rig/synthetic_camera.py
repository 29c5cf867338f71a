"""A synthetic scene camera: what the webcam sees of the pick-and-place-over-an-obstacle task, drawn
with OpenCV, so the whole vision pipeline (task image -> frozen VGG16 -> task code) runs in simulation.

The scene: a table, an obstacle block in the middle, two platforms that differ (platform A: a wide
green cylinder on the left; platform B: a narrow, taller orange box on the right), the ball on the
platform the episode starts from (direction +1: on A, -1: on B), and optionally the arm (a Dobot
Magician seen from the front) holding it. Each episode draws a new *appearance* (lighting,
viewpoint, colours, small placement offsets); each frame adds fresh sensor noise. Both come from
seeded generators, so a run is reproducible and a detector cannot memorise pixels.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import asdict, dataclass, replace
from typing import Any

import cv2
import numpy as np

Bgr = tuple[float, float, float]

# Base colours (BGR) before the per-episode jitter. The platforms differ in colour, shape and size,
# as on the real rig, so the first frame tells the direction.
_WALL_BGR: Bgr = (200.0, 205.0, 210.0)
_TABLE_BGR: Bgr = (70.0, 120.0, 170.0)
_OBSTACLE_BGR: Bgr = (150.0, 110.0, 60.0)
_PLATFORM_A_BGR: Bgr = (70.0, 160.0, 60.0)
_PLATFORM_B_BGR: Bgr = (40.0, 130.0, 235.0)
_BALL_BGR: Bgr = (40.0, 40.0, 200.0)
_ARM_BGR: Bgr = (45.0, 45.0, 50.0)


@dataclass(frozen=True)
class CameraJitter:
    """Amplitudes of the per-episode and per-frame variation. Each draw is uniform in [-a, +a]
    unless said otherwise; `CameraJitter.none()` gives a clean, fixed picture."""

    brightness: float = 25.0
    """Additive brightness offset, in 8-bit grey levels."""
    contrast: float = 0.2
    """Relative contrast change (0.2: factor in [0.8, 1.2])."""
    colour_temperature: float = 0.12
    """Warm/cool cast: red gain 1+t, blue gain 1-t."""
    illumination_gradient: float = 0.15
    """Relative brightness change across the image along a random direction (uneven lighting)."""
    hue_deg: float = 12.0
    """Hue shift of wall, table, obstacle, ball and arm, each drawn on its own, in degrees."""
    platform_hue_deg: float = 5.0
    """Hue shift of the platforms (kept small: their colours are what tells them apart)."""
    saturation: float = 0.12
    """Relative saturation and value change of each object colour."""
    rotation_deg: float = 3.0
    """Camera roll, in degrees."""
    scale: float = 0.05
    """Relative zoom (0.05: factor in [0.95, 1.05])."""
    translation: float = 0.03
    """Image shift, as a fraction of the image width and height."""
    perspective: float = 0.02
    """Corner displacement of the keystone (tilt) warp, as a fraction of the image width."""
    placement: float = 0.012
    """Offset of each object on the table, as a fraction of the image width (the lab's set-up is
    never put back exactly)."""
    noise_std: tuple[float, float] = (2.0, 5.0)
    """Range of the per-episode sensor noise standard deviation, in grey levels (per frame fresh)."""
    blur_sigma_px: float = 0.8
    """Largest Gaussian blur (focus) sigma, in pixels at the rendered resolution."""

    @staticmethod
    def none() -> CameraJitter:
        """No variation at all: every frame of a scene is identical."""
        zeros: dict[str, Any] = {name: 0.0 for name in _SCALABLE} | {"noise_std": (0.0, 0.0)}
        return CameraJitter(**zeros)

    def scaled(self, factor: float) -> CameraJitter:
        """Every amplitude times `factor` (0: none, 1: these values, 2: twice as hard)."""
        if not (math.isfinite(factor) and factor >= 0):
            raise ValueError(f"jitter factor must be a finite number >= 0, got {factor!r}")
        changes: dict[str, Any] = {name: getattr(self, name) * factor for name in _SCALABLE}
        changes["noise_std"] = (self.noise_std[0] * factor, self.noise_std[1] * factor)
        return replace(self, **changes)


_SCALABLE = (
    "brightness",
    "contrast",
    "colour_temperature",
    "illumination_gradient",
    "hue_deg",
    "platform_hue_deg",
    "saturation",
    "rotation_deg",
    "scale",
    "translation",
    "perspective",
    "placement",
    "blur_sigma_px",
)


@dataclass(frozen=True)
class SceneAppearance:
    """One episode's drawn appearance: everything about the picture except the direction, the
    ball's progress and the per-frame noise. Store `as_dict()` with the episode to reproduce it."""

    wall_bgr: Bgr
    table_bgr: Bgr
    obstacle_bgr: Bgr
    platform_a_bgr: Bgr
    platform_b_bgr: Bgr
    ball_bgr: Bgr
    arm_bgr: Bgr
    offsets: tuple[tuple[float, float], ...]
    """(dx, dy) placement offsets, fractions of the width, for obstacle, platform A, platform B."""
    homography: tuple[tuple[float, ...], ...]
    """3x3 viewpoint warp applied to the rendered scene."""
    brightness: float
    contrast: float
    colour_gains_bgr: Bgr
    gradient_angle_rad: float
    gradient_amplitude: float
    blur_sigma_px: float
    noise_std: float
    table_grain_phase: float

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def draw_appearance(rng: np.random.Generator, jitter: CameraJitter, width: int, height: int) -> SceneAppearance:
    """Draw one episode's appearance from `rng` (pure: same generator state, same appearance)."""

    def u(a: float) -> float:
        return float(rng.uniform(-a, a)) if a > 0 else 0.0

    def colour(base: Bgr, hue_deg: float) -> Bgr:
        return _shift_colour(base, u(hue_deg), 1.0 + u(jitter.saturation), 1.0 + u(jitter.saturation))

    wall = colour(_WALL_BGR, jitter.hue_deg)
    table = colour(_TABLE_BGR, jitter.hue_deg)
    obstacle = colour(_OBSTACLE_BGR, jitter.hue_deg)
    platform_a = colour(_PLATFORM_A_BGR, jitter.platform_hue_deg)
    platform_b = colour(_PLATFORM_B_BGR, jitter.platform_hue_deg)
    ball = colour(_BALL_BGR, jitter.hue_deg)
    arm = colour(_ARM_BGR, jitter.hue_deg)
    offsets = tuple((u(jitter.placement), u(jitter.placement)) for _ in range(3))

    homography = _viewpoint_homography(
        width,
        height,
        rotation_deg=u(jitter.rotation_deg),
        scale=1.0 + u(jitter.scale),
        shift_px=(u(jitter.translation) * width, u(jitter.translation) * height),
        corner_px=[(u(jitter.perspective) * width, u(jitter.perspective) * width) for _ in range(4)],
    )
    t = u(jitter.colour_temperature)
    lo, hi = jitter.noise_std
    return SceneAppearance(
        wall_bgr=wall,
        table_bgr=table,
        obstacle_bgr=obstacle,
        platform_a_bgr=platform_a,
        platform_b_bgr=platform_b,
        ball_bgr=ball,
        arm_bgr=arm,
        offsets=offsets,
        homography=tuple(tuple(float(v) for v in row) for row in homography),
        brightness=u(jitter.brightness),
        contrast=1.0 + u(jitter.contrast),
        colour_gains_bgr=(1.0 - t, 1.0, 1.0 + t),
        gradient_angle_rad=u(math.pi) if jitter.illumination_gradient > 0 else 0.0,
        gradient_amplitude=abs(u(jitter.illumination_gradient)),
        blur_sigma_px=abs(u(jitter.blur_sigma_px)),
        noise_std=float(rng.uniform(lo, hi)) if hi > lo else float(lo),
        table_grain_phase=u(math.pi) if jitter.placement > 0 else 0.0,  # where the table's grain lies
    )


def clean_appearance(width: int, height: int) -> SceneAppearance:
    """The appearance with no jitter at all (the base colours, the nominal viewpoint)."""
    return draw_appearance(np.random.default_rng(0), CameraJitter.none(), width, height)


@dataclass(frozen=True)
class _Layout:
    """Where things are, in pixels, for one appearance (nominal positions plus placement offsets)."""

    obstacle: tuple[float, float]
    platform_a: tuple[float, float]
    platform_b: tuple[float, float]


def _layout(appearance: SceneAppearance, width: int, height: int) -> _Layout:
    (ox, oy), (ax, ay), (bx, by) = appearance.offsets
    w, h = width, height
    return _Layout(
        obstacle=((0.50 + ox) * w, 0.66 * h + oy * w),
        platform_a=((0.23 + ax) * w, 0.74 * h + ay * w),
        platform_b=((0.77 + bx) * w, 0.74 * h + by * w),
    )


def render_scene(
    direction: int,
    progress: float,
    appearance: SceneAppearance,
    width: int,
    height: int,
    *,
    arm: bool = True,
) -> np.ndarray:
    """The noise-free picture of the scene: HxWx3 uint8 BGR.

    direction: +1 (the ball starts on platform A and goes to B) or -1 (starts on B, goes to A).
    progress: 0 = ball resting on the start platform, 1 = resting on the goal platform; in between
    the ball (and the arm's gripper) follow an arc over the obstacle.
    """
    if direction not in (1, -1):
        raise ValueError(f"direction must be +1 or -1, got {direction!r}")
    if not (math.isfinite(progress) and 0.0 <= progress <= 1.0):
        raise ValueError(f"progress must be in [0, 1], got {progress!r}")
    w, h = width, height
    img: np.ndarray = np.empty((h, w, 3), np.uint8)
    lay = _layout(appearance, w, h)

    # Wall and table (a trapezoid: the camera looks at the table from the front, slightly down).
    img[:] = np.array(appearance.wall_bgr, np.uint8)
    table_far_y = 0.34 * h
    table = np.array([[0.06 * w, table_far_y], [0.94 * w, table_far_y], [1.15 * w, h], [-0.15 * w, h]])
    _draw_table(img, table, appearance)
    _line(
        img,
        (0.06 * w, table_far_y),
        (0.94 * w, table_far_y),
        _scale_colour(appearance.table_bgr, 0.6),
        max(1, w // 320),
    )

    # Where the ball is: on the start platform at progress 0, on an arc over the obstacle, on the
    # goal platform at progress 1.
    ox, oy = lay.obstacle
    half_w, block_h, depth = 0.06 * w, 0.22 * h, 0.05 * h
    a_base, b_base = lay.platform_a, lay.platform_b
    a_radius, a_height = 0.075 * w, 0.07 * h
    b_half_width, b_height = 0.045 * w, 0.13 * h
    a_top = (a_base[0], a_base[1] - a_height)
    b_top = (b_base[0], b_base[1] - b_height - 0.5 * _BOX_DEPTH * b_half_width)
    ball_r = 0.026 * w
    start, goal = (a_top, b_top) if direction == 1 else (b_top, a_top)
    x = start[0] + (goal[0] - start[0]) * progress
    rest_y = start[1] + (goal[1] - start[1]) * progress - ball_r
    clearance = (min(start[1], goal[1]) - (oy - block_h - depth)) + 2.5 * ball_r
    y = rest_y - clearance * math.sin(math.pi * progress)

    if arm:
        _draw_arm_base(img, (x, y), ball_r, appearance.arm_bgr, w, h)

    # Obstacle: a block (front face, lit top).
    _shadow(img, (ox, oy + 0.01 * h), (1.3 * half_w, 0.025 * h))
    _fill(img, _quad(ox, oy, half_w, half_w, block_h), appearance.obstacle_bgr)
    lit_top = _scale_colour(appearance.obstacle_bgr, 1.35)
    _fill(img, _quad(ox, oy - block_h, half_w, 0.8 * half_w, depth), lit_top)

    # Platform A: wide, low cylinder. Platform B: narrow, taller box.
    _draw_cylinder(img, a_base, radius=a_radius, height=a_height, bgr=appearance.platform_a_bgr)
    _draw_box(img, b_base, half_width=b_half_width, height=b_height, bgr=appearance.platform_b_bgr)

    if progress > 0.0:
        floor_y = start[1] + (goal[1] - start[1]) * progress
        lift = math.sin(math.pi * progress)
        _shadow(img, (x, floor_y), (ball_r * 0.9, ball_r * 0.3), strength=0.25 * (1 - lift))
    if arm:
        _draw_arm_links(img, (x, y), ball_r, appearance.arm_bgr, w, h)
    _draw_ball(img, (x, y), ball_r, appearance.ball_bgr)
    if arm:
        _draw_gripper(img, (x, y), ball_r, appearance.arm_bgr)

    # Viewpoint, optics and lighting.
    H = np.array(appearance.homography, np.float64)
    img = cv2.warpPerspective(img, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    if appearance.blur_sigma_px > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), appearance.blur_sigma_px)
    return _light(img, appearance)


def add_sensor_noise(image: np.ndarray, std: float, rng: np.random.Generator) -> np.ndarray:
    """Gaussian sensor noise of `std` grey levels (fresh for every frame), clipped to uint8."""
    if std <= 0:
        return image.copy()
    noise = rng.standard_normal(image.shape, dtype=np.float32) * np.float32(std)
    return np.clip(image.astype(np.float32) + noise, 0, 255).astype(np.uint8)


class SyntheticCamera:
    """The `Camera` of the simulated rig: renders the task scene instead of reading a webcam.

    seed: seeds the per-episode appearance and the per-frame noise (two independent streams, so an
        episode's appearance depends only on the seed and the episode's index, never on how many
        frames were taken before).
    width, height: frame size in pixels (the webcam's 640x480 by default).
    jitter: a `CameraJitter`, or a factor applied to the default amplitudes (0: no jitter).
    arm: draw the arm holding the ball.

    Usage: `set_scene(direction, 0.0, new_episode=True)` at the start of an episode,
    `set_scene(direction, progress)` as the ball moves, `frame()` whenever a picture is wanted.
    """

    def __init__(
        self,
        seed: int,
        width: int = 640,
        height: int = 480,
        jitter: CameraJitter | float = 1.0,
        *,
        arm: bool = True,
    ) -> None:
        if width < 32 or height < 32:
            raise ValueError(f"frame size must be at least 32x32 px, got {width}x{height}")
        self.width = int(width)
        self.height = int(height)
        self.jitter = jitter if isinstance(jitter, CameraJitter) else CameraJitter().scaled(float(jitter))
        self.arm = arm
        appearance_seq, noise_seq = np.random.SeedSequence(seed).spawn(2)
        self._appearance_rng = np.random.default_rng(appearance_seq)
        self._noise_rng = np.random.default_rng(noise_seq)
        self._direction = 1
        self._progress = 0.0
        self._appearance = draw_appearance(self._appearance_rng, self.jitter, self.width, self.height)
        self._episodes = 1
        self._clean: np.ndarray | None = None

    @property
    def direction(self) -> int:
        return self._direction

    @property
    def progress(self) -> float:
        return self._progress

    @property
    def appearance(self) -> SceneAppearance:
        """The current episode's appearance (store `appearance.as_dict()` with the episode)."""
        return self._appearance

    @property
    def episodes(self) -> int:
        """How many appearances have been drawn (one per episode)."""
        return self._episodes

    def set_scene(self, direction: int, progress: float = 0.0, *, new_episode: bool = False) -> None:
        """Place the ball: `direction` as in `EpisodeSetup.direction`, `progress` 0..1 along its path.

        A new appearance (lighting, viewpoint, colours) is drawn when `new_episode` is true or the
        direction changes; otherwise the picture only changes by the ball's position and the noise,
        as a fixed webcam's would within one episode.
        """
        if direction not in (1, -1):
            raise ValueError(f"direction must be +1 or -1, got {direction!r}")
        progress = float(progress)
        if not (math.isfinite(progress) and 0.0 <= progress <= 1.0):
            raise ValueError(f"progress must be in [0, 1], got {progress!r}")
        if new_episode or direction != self._direction:
            self._appearance = draw_appearance(self._appearance_rng, self.jitter, self.width, self.height)
            self._episodes += 1
            self._clean = None
        if progress != self._progress:
            self._clean = None
        self._direction = direction
        self._progress = progress

    def get_state(self) -> dict[str, Any]:
        """The camera's random state (JSON-ready): its appearance and noise generators and the
        appearance count. Restored with `set_state` before an episode (whose `set_scene(...,
        new_episode=True)` draws its appearance), that episode's frames come out the same again."""
        return {
            "appearance": self._appearance_rng.bit_generator.state,
            "noise": self._noise_rng.bit_generator.state,
            "episodes": self._episodes,
        }

    def set_state(self, state: dict[str, Any]) -> None:
        self._appearance_rng.bit_generator.state = state["appearance"]
        self._noise_rng.bit_generator.state = state["noise"]
        self._episodes = int(state["episodes"])

    def frame(self) -> np.ndarray:
        """The latest frame, HxWx3 uint8 BGR: the current scene plus fresh sensor noise."""
        if self._clean is None:
            self._clean = render_scene(
                self._direction, self._progress, self._appearance, self.width, self.height, arm=self.arm
            )
        return add_sensor_noise(self._clean, self._appearance.noise_std, self._noise_rng)

    def render(self, direction: int, progress: float, rng: np.random.Generator) -> np.ndarray:
        """One frame of a fresh appearance drawn from `rng` (this camera's size, jitter and arm
        setting; its own state is untouched). For making data sets of task images."""
        appearance = draw_appearance(rng, self.jitter, self.width, self.height)
        clean = render_scene(direction, progress, appearance, self.width, self.height, arm=self.arm)
        return add_sensor_noise(clean, appearance.noise_std, rng)


# ----------------------------------------------------------------------------------------------
# drawing helpers


def _c(bgr: Bgr) -> tuple[int, int, int]:
    return tuple(int(round(min(255.0, max(0.0, v)))) for v in bgr)  # type: ignore[return-value]


def _px(points: np.ndarray) -> np.ndarray:
    """Float pixel coordinates to the fixed-point int32 form cv2 draws with sub-pixel accuracy."""
    return np.round(np.asarray(points) * (1 << _SHIFT)).astype(np.int32)


_SHIFT = 4  # sub-pixel bits for cv2 drawing calls
_BOX_DEPTH = 0.55  # a box's drawn top depth, relative to its half width


def _pt(x: float, y: float) -> tuple[int, int]:
    return int(round(x * (1 << _SHIFT))), int(round(y * (1 << _SHIFT)))


def _scale_colour(bgr: Bgr, factor: float) -> Bgr:
    return tuple(min(255.0, v * factor) for v in bgr)  # type: ignore[return-value]


def _shift_colour(bgr: Bgr, hue_deg: float, sat_scale: float, val_scale: float) -> Bgr:
    b, g, r = (v / 255.0 for v in bgr)
    hh, ss, vv = colorsys.rgb_to_hsv(r, g, b)
    hh = (hh + hue_deg / 360.0) % 1.0
    ss = min(1.0, max(0.0, ss * sat_scale))
    vv = min(1.0, max(0.0, vv * val_scale))
    r, g, b = colorsys.hsv_to_rgb(hh, ss, vv)
    return (b * 255.0, g * 255.0, r * 255.0)


def _viewpoint_homography(
    width: int,
    height: int,
    *,
    rotation_deg: float,
    scale: float,
    shift_px: tuple[float, float],
    corner_px: list[tuple[float, float]],
) -> np.ndarray:
    """Roll/zoom/shift about the image centre, then a small keystone from displaced corners."""
    centre = (width / 2.0, height / 2.0)
    similarity = np.vstack([cv2.getRotationMatrix2D(centre, rotation_deg, scale), [0.0, 0.0, 1.0]])
    similarity[0, 2] += shift_px[0]
    similarity[1, 2] += shift_px[1]
    src = np.array([[0, 0], [width, 0], [width, height], [0, height]], dtype=np.float32)
    dst = np.array([[x + dx, y + dy] for (x, y), (dx, dy) in zip(src, corner_px)], dtype=np.float32)
    keystone = cv2.getPerspectiveTransform(src, dst).astype(np.float64)
    return keystone @ similarity


def _fill(img: np.ndarray, points: np.ndarray, bgr: Bgr | int) -> None:
    cv2.fillPoly(img, [_px(points)], bgr if isinstance(bgr, int) else _c(bgr), cv2.LINE_AA, _SHIFT)


def _ellipse(
    img: np.ndarray,
    centre: tuple[float, float],
    axes: tuple[float, float],
    bgr: Bgr | int,
    thickness: int = -1,
    arc_deg: tuple[float, float] = (0, 360),
) -> None:
    colour = bgr if isinstance(bgr, int) else _c(bgr)
    cv2.ellipse(img, _pt(*centre), _pt(*axes), 0, *arc_deg, colour, thickness, cv2.LINE_AA, _SHIFT)


def _circle(img: np.ndarray, centre: tuple[float, float], r: float, bgr: Bgr) -> None:
    cv2.circle(img, _pt(*centre), int(r * (1 << _SHIFT)), _c(bgr), -1, cv2.LINE_AA, _SHIFT)


def _line(img: np.ndarray, a: tuple[float, float], b: tuple[float, float], bgr: Bgr, thickness: int) -> None:
    cv2.line(img, _pt(*a), _pt(*b), _c(bgr), thickness, cv2.LINE_AA, _SHIFT)


def _quad(x: float, y: float, half_bottom: float, half_top: float, height: float) -> np.ndarray:
    """A trapezoid standing on (x, y): bottom edge 2*half_bottom wide, top 2*half_top, `height` up."""
    return np.array(
        [[x - half_bottom, y], [x + half_bottom, y], [x + half_top, y - height], [x - half_top, y - height]]
    )


def _draw_table(img: np.ndarray, corners: np.ndarray, appearance: SceneAppearance) -> None:
    """The table top with a faint wood grain, so it is not a flat colour a detector could key on."""
    h, w = img.shape[:2]
    mask = np.zeros((h, w), np.uint8)
    _fill(mask, corners, 255)
    ys = np.arange(h, dtype=np.float32)[:, None] * np.float32(0.02 * 480 / h)
    xs = np.arange(w, dtype=np.float32)[None, :] * np.float32(0.045 * 640 / w)
    grain = 1.0 + 0.06 * np.sin(xs + 3.0 * np.sin(ys) + appearance.table_grain_phase)
    table = grain[..., None] * np.array(appearance.table_bgr, np.float32)
    alpha = mask.astype(np.float32)[..., None] / 255.0
    img[:] = np.clip(img * (1.0 - alpha) + table * alpha, 0, 255).astype(np.uint8)


def _shadow(img: np.ndarray, centre: tuple[float, float], axes: tuple[float, float], strength: float = 0.35) -> None:
    """A soft dark ellipse on what is already drawn (only the region around it is touched)."""
    if strength <= 0:
        return
    h, w = img.shape[:2]
    k = max(3, int(axes[0] * 0.5) | 1)
    x0, x1 = max(0, int(centre[0] - axes[0]) - k), min(w, int(centre[0] + axes[0]) + k + 1)
    y0, y1 = max(0, int(centre[1] - axes[1]) - k), min(h, int(centre[1] + axes[1]) + k + 1)
    if x1 <= x0 or y1 <= y0:
        return
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    _ellipse(mask, (centre[0] - x0, centre[1] - y0), axes, 255)
    factor = 1.0 - strength * (cv2.GaussianBlur(mask, (k, k), 0).astype(np.float32) / 255.0)
    roi = img[y0:y1, x0:x1]
    roi[:] = np.clip(roi.astype(np.float32) * factor[..., None], 0, 255).astype(np.uint8)


def _draw_cylinder(img: np.ndarray, base: tuple[float, float], *, radius: float, height: float, bgr: Bgr) -> None:
    """A cylinder standing at `base` (centre of its bottom ellipse)."""
    x, y = base
    ry = radius * 0.28
    _shadow(img, (x, y + 0.2 * ry), (radius * 1.15, ry * 1.3))
    _ellipse(img, (x, y), (radius, ry), _scale_colour(bgr, 0.7), arc_deg=(0, 180))
    _fill(img, _quad(x, y, radius, radius, height), _scale_colour(bgr, 0.8))
    _ellipse(img, (x, y - height), (radius, ry), _scale_colour(bgr, 1.2))
    _ellipse(img, (x, y - height), (radius, ry), _scale_colour(bgr, 0.6), thickness=1)


def _draw_box(img: np.ndarray, base: tuple[float, float], *, half_width: float, height: float, bgr: Bgr) -> None:
    """A square box standing at `base` (centre of its front bottom edge)."""
    x, y = base
    depth = half_width * _BOX_DEPTH
    _shadow(img, (x, y), (half_width * 1.3, depth * 0.8))
    front = _quad(x, y, half_width, half_width, height)
    _fill(img, front, bgr)
    _fill(img, _quad(x, y - height, half_width, 0.85 * half_width, depth), _scale_colour(bgr, 1.25))
    cv2.polylines(img, [_px(front)], True, _c(_scale_colour(bgr, 0.6)), 1, cv2.LINE_AA, _SHIFT)


def _draw_ball(img: np.ndarray, centre: tuple[float, float], r: float, bgr: Bgr) -> None:
    """A shaded sphere: a dark rim, the body, a lit side and a specular highlight."""
    x, y = centre
    _circle(img, (x, y), r, _scale_colour(bgr, 0.55))
    _circle(img, (x - 0.12 * r, y - 0.12 * r), 0.85 * r, bgr)
    _circle(img, (x - 0.3 * r, y - 0.3 * r), 0.45 * r, _scale_colour(bgr, 1.3))
    _circle(img, (x - 0.38 * r, y - 0.4 * r), 0.15 * r, (235.0, 235.0, 240.0))


def _arm_joints(tip: tuple[float, float], ball_r: float, w: int, h: int) -> tuple[np.ndarray, ...]:
    """A Dobot Magician seen from the front, its base behind the obstacle: base, shoulder, elbow and
    wrist in pixels, with the wrist vertically above the ball (two-link inverse kinematics in the
    image plane, elbow up)."""
    base = np.array([0.5 * w, 0.43 * h])
    shoulder = np.array([0.5 * w, 0.19 * h])
    wrist = np.array([tip[0], tip[1] - ball_r - 0.07 * h])
    l1 = l2 = 0.26 * w
    d = wrist - shoulder
    dist = float(np.hypot(*d))
    dist_c = min(max(dist, 1e-6), 0.999 * (l1 + l2))
    along = (l1**2 - l2**2 + dist_c**2) / (2 * dist_c)
    up = math.sqrt(max(l1**2 - along**2, 0.0))
    unit = d / max(dist, 1e-6)
    normal = np.array([unit[1], -unit[0]])
    if normal[1] > 0:
        normal = -normal
    elbow = shoulder + unit * along + normal * up
    return base, shoulder, elbow, shoulder + unit * dist_c


def _draw_arm_base(img: np.ndarray, tip: tuple[float, float], ball_r: float, bgr: Bgr, w: int, h: int) -> None:
    """The arm's base and column (drawn before the obstacle, which hides their lower part)."""
    base, shoulder, _, _ = _arm_joints(tip, ball_r, w, h)
    dark = _scale_colour(bgr, 0.8)
    _fill(img, _quad(base[0], base[1], 0.055 * w, 0.045 * w, 0.07 * h), dark)
    _line(img, tuple(base), tuple(shoulder), dark, max(3, int(0.035 * w)))


def _draw_arm_links(img: np.ndarray, tip: tuple[float, float], ball_r: float, bgr: Bgr, w: int, h: int) -> None:
    """Upper arm, forearm and the vertical end-effector above the ball."""
    _, shoulder, elbow, wrist = _arm_joints(tip, ball_r, w, h)
    dark, light = _scale_colour(bgr, 0.8), _scale_colour(bgr, 1.6)
    thick = max(2, int(0.024 * w))
    _line(img, tuple(shoulder), tuple(elbow), light, thick)
    _line(img, tuple(elbow), tuple(wrist), light, max(2, thick - 3))
    for joint in (shoulder, elbow, wrist):
        _circle(img, tuple(joint), 0.5 * thick, dark)
    _line(img, tuple(wrist), (tip[0], tip[1] - ball_r * 0.9), dark, max(2, thick // 2))


def _draw_gripper(img: np.ndarray, centre: tuple[float, float], r: float, bgr: Bgr) -> None:
    x, y = centre
    for side in (-1, 1):
        _line(
            img,
            (x + side * 0.5 * r, y - 1.1 * r),
            (x + side * 1.0 * r, y - 0.1 * r),
            _scale_colour(bgr, 0.8),
            max(1, int(0.25 * r)),
        )


def _light(img: np.ndarray, appearance: SceneAppearance) -> np.ndarray:
    """Contrast, brightness, colour temperature and an illumination gradient, in one pass."""
    h, w = img.shape[:2]
    out = img.astype(np.float32)
    if appearance.gradient_amplitude > 0:
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
        along = (
            (xs - w / 2) * math.cos(appearance.gradient_angle_rad)
            + (ys - h / 2) * math.sin(appearance.gradient_angle_rad)
        ) / (0.5 * math.hypot(w, h))
        out *= (1.0 + appearance.gradient_amplitude * along)[..., None]
    gains = np.array(appearance.colour_gains_bgr, np.float32) * np.float32(appearance.contrast)
    offset = 128.0 * np.array(appearance.colour_gains_bgr, np.float32) + np.float32(appearance.brightness)
    out = (out - 128.0) * gains + offset
    return np.clip(out, 0, 255).astype(np.uint8)
