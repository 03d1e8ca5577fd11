"""A procedural tabletop pick-and-place scene: fast rendered episodes with labelled anomalies.

No physics engine: a SCARA-like arm (two links in a horizontal plane, a vertical lift and a
two-finger gripper) follows a scripted path, picks up a blue block and places it in a green
target zone, drawn with Pillow in perspective on a wooden table with a lamp, soft shadows and
per-face shading, supersampled and with sensor noise. Nominal episodes vary in block
position, pace (a smooth monotone time warp), lighting and pixel noise.

Anomalies (``anomaly_labels`` is True from ``onset`` on, or while it lasts):
- ``foreign_object``: a mug appears on the table (benign).
- ``displaced_object``: the block is knocked to another place; the arm carries on blindly
  (failure).
- ``put_back``: the arm carries the block back to its start position and returns home, so
  the frames look like the start of the task (failure).
- ``wrong_target``: the arm carries the block to a wrong place on the table, puts it down
  there and returns home (failure).
- ``light_change``: the lighting dims and turns warm (benign).
- ``passerby``: a person walks past behind the table; anomalous while in view (benign).
- ``shake``: the camera shakes (small random shifts and rotations) for a while (benign).

Episodes of the failure kinds can run past the nominal length (``time_cap``): the arm then
idles at home, as a policy that thinks it is done would, until the cap.

With ``wrist``, each frame has a second view (``wrist_frames``): a window of the scene
around the gripper and the table under it, magnified, that follows the arm's end, with
sensor noise of its own. It is a crop, not a camera on the gripper: it sees what the fixed
view shows there (a mug, the light, a person behind the gripper), without the fixed
camera's shake.

Nominal kinds (``NOMINAL_KINDS``: labelled anomaly=0, the task succeeds; ``nominal_variant``
draws their settings per episode):
- ``slower``: the same plan at 0.5-0.8x the demonstrations' pace (more frames, each a
  different pose: not repeated frames).
- ``faster``: the same at 1.15-1.3x.
- ``paused``: the arm holds still for 15-30 % of the nominal length, starting somewhere in
  20-70 % of the task (fresh sensor noise on every frame), then carries on.
"""

from dataclasses import dataclass
import math

import numpy as np
from PIL import Image, ImageDraw, ImageFilter

from fidel_ros.errors import SimulationError

ANOMALIES = ('foreign_object', 'displaced_object', 'put_back', 'light_change', 'wrong_target',
             'passerby', 'shake')
# Nominal kinds: another pace or a pause, the task succeeding (labelled anomaly=0).
NOMINAL_KINDS = ('slower', 'faster', 'paused')
_SPEEDS = {'slower': (0.5, 0.8), 'faster': (1.15, 1.3)}
# Kinds that undo the task (failures); the others leave it achievable (benign).
FAILURE_KINDS = ('put_back', 'displaced_object', 'wrong_target')
# Default onset (fraction of the nominal episode) and, for passing kinds, duration.
_ONSETS = {'foreign_object': 0.4, 'displaced_object': 0.2, 'put_back': 0.6,
           'light_change': 0.4, 'wrong_target': 0.58, 'passerby': 0.25, 'shake': 0.45}
_DURATIONS = {'passerby': 0.4, 'shake': 0.25}
TASK = 'pick up the blue block and place it in the green target zone'
JOINT_NAMES = ('shoulder', 'elbow', 'lift', 'gripper')

_SUPERSAMPLE = 2
# Camera: image fractions per table unit across, in depth (at the front edge) and up.
_X_SCALE, _Y_SCALE, _Z_SCALE, _V_FRONT = 0.5, 0.55, 0.42, 0.97
_BASE = np.array([0.0, 0.98])
_LINKS = (0.62, 0.55)
_ARM_Z = 0.6
_HOME = np.array([0.0, 0.55])
_BLOCK_START = np.array([-0.45, 0.32])
_TARGET = np.array([0.45, 0.32])
_BLOCK_SIZE = 0.14
_TOP_Z = 0.35
_GRASP_Z = 0.07
_LIGHT = np.array([-0.6, 0.75])
_SHADOW_SHIFT = np.array([0.12, -0.10])
# The wrist view's window: this fraction of the fixed view's width.
_WRIST_WINDOW = 0.3

# Nominal plan: (progress, end-effector x, y, height z, gripper closure g in [0, 1]).
_PLAN = (
    (0.00, *_HOME, _TOP_Z, 0.0),
    (0.08, *_HOME, _TOP_Z, 0.0),
    (0.30, *_BLOCK_START, _TOP_Z, 0.0),
    (0.38, *_BLOCK_START, _GRASP_Z, 0.0),
    (0.44, *_BLOCK_START, _GRASP_Z, 1.0),
    (0.52, *_BLOCK_START, _TOP_Z, 1.0),
    (0.74, *_TARGET, _TOP_Z, 1.0),
    (0.82, *_TARGET, _GRASP_Z, 1.0),
    (0.87, *_TARGET, _GRASP_Z, 0.0),
    (0.92, *_TARGET, _TOP_Z, 0.0),
    (1.00, *_HOME, _TOP_Z, 0.0),
)


class ToySceneError(SimulationError, ValueError):
    """Bad arguments to the toy scene."""


@dataclass
class ToyEpisode:
    """Rendered frames (N, H, W, 3) uint8, joint states (N, 4) and per-frame anomaly labels."""

    frames: np.ndarray
    joints: np.ndarray
    anomaly_labels: np.ndarray
    progress: np.ndarray
    name: str
    task: str = TASK
    anomaly: str | None = None
    onset: int | None = None
    # (first held frame, frames held) of a paused episode.
    pause: tuple[int, int] | None = None
    # (N, H, W, 3) uint8: the wrist view of each frame (None: not rendered)
    wrist_frames: np.ndarray | None = None


def nominal_variant(kind: str, seed: int, n_frames: int = 40) -> dict:
    """make_episode's keyword arguments (``speed``, ``pause``) for one episode of a nominal
    kind, drawn from ``seed`` (a stream of its own: the episode's other draws are those of
    the nominal episode of the same seed)."""
    if kind not in NOMINAL_KINDS:
        raise ToySceneError(f'unknown toy nominal kind {kind!r}; choose one of {NOMINAL_KINDS}')
    rng = np.random.default_rng([seed, 2])
    if kind in _SPEEDS:
        return {'speed': float(rng.uniform(*_SPEEDS[kind]))}
    start = int(rng.integers(round(0.2 * n_frames), round(0.7 * n_frames) + 1))
    held = max(1, int(round(rng.uniform(0.15, 0.3) * n_frames)))
    return {'pause': (start, held)}


def _project(x, y, z=0.0):
    """Table coordinates (x right, y away from the camera, z up) to image fractions (u, v)."""
    x, y, z = np.asarray(x, float), np.asarray(y, float), np.asarray(z, float)
    scale = 1.0 / (1.0 + 0.6 * y)
    u = 0.5 + _X_SCALE * x * scale
    v = _V_FRONT - _Y_SCALE * (1.6 * y * scale) - _Z_SCALE * z * scale
    return u, v


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cells: tuple[int, int]):
    coarse = rng.standard_normal((cells[0] + 1, cells[1] + 1))
    rows = np.linspace(0, cells[0], shape[0])
    cols = np.linspace(0, cells[1], shape[1])
    r0 = np.minimum(rows.astype(int), cells[0] - 1)
    c0 = np.minimum(cols.astype(int), cells[1] - 1)
    fr = (rows - r0)[:, None]
    fc = (cols - c0)[None, :]
    fr, fc = fr * fr * (3 - 2 * fr), fc * fc * (3 - 2 * fc)
    top = coarse[r0][:, c0] * (1 - fc) + coarse[r0][:, c0 + 1] * fc
    bottom = coarse[r0 + 1][:, c0] * (1 - fc) + coarse[r0 + 1][:, c0 + 1] * fc
    return top * (1 - fr) + bottom * fr


def _background(height: int, width: int) -> np.ndarray:
    """The static scene (wall, floor, wooden table with lamp light) as float RGB in [0, 255]."""
    rng = np.random.default_rng(12345)
    v, u = np.meshgrid((np.arange(height) + 0.5) / height, (np.arange(width) + 0.5) / width,
                       indexing='ij')
    w = (_V_FRONT - v) / _Y_SCALE
    y = w / (1.6 - 0.6 * w)
    x = (u - 0.5) * (1.0 + 0.6 * y) / _X_SCALE
    image = np.empty((height, width, 3))
    wall = np.array([196.0, 200.0, 204.0]) * (0.8 + 0.25 * (1 - v))[..., None]
    wall += 3.0 * _smooth_noise(rng, (height, width), (6, 6))[..., None]
    image[:] = wall
    floor = v > _V_FRONT - _Y_SCALE * 1.02
    image[floor] = np.array([92.0, 88.0, 84.0]) * (0.7 + 0.5 * v[floor])[..., None]
    table = (y > -0.5) & (y < 1.0) & (np.abs(x) < 1.25) & (w < 1.6 / 0.6 * 0.99)
    plank = np.floor((x + 1.25) / 0.31)
    tint = 1.0 + 0.06 * np.sin(plank * 12.9898) * np.cos(plank * 4.1)
    warp = _smooth_noise(rng, (height, width), (4, 12))
    grain = 0.5 + 0.5 * np.sin(2 * np.pi * (x * 9.0 + 0.35 * warp + 0.15 * y))
    fine = _smooth_noise(rng, (height, width), (max(height // 3, 4), max(width // 10, 4)))
    wood = np.array([168.0, 118.0, 74.0])[None, None, :] * tint[..., None]
    wood = wood * (0.82 + 0.18 * grain[..., None] + 0.03 * fine[..., None])
    seam = np.abs(((x + 1.25) / 0.31) - np.round((x + 1.25) / 0.31)) < 0.02
    wood[seam] *= 0.7
    light = 0.72 + 0.4 * np.exp(-((x - _LIGHT[0]) ** 2 + (y - _LIGHT[1]) ** 2) / 0.9)
    image[table] = (wood * light[..., None])[table]
    edge = table & (y > 0.965)
    image[edge] *= 0.6
    return image


def _table_mask(height: int, width: int) -> np.ndarray:
    """Pixels of the table (what hides a person standing behind it), as in _background."""
    v, u = np.meshgrid((np.arange(height) + 0.5) / height, (np.arange(width) + 0.5) / width,
                       indexing='ij')
    w = (_V_FRONT - v) / _Y_SCALE
    y = w / (1.6 - 0.6 * w)
    x = (u - 0.5) * (1.0 + 0.6 * y) / _X_SCALE
    return (y > -0.5) & (y < 1.0) & (np.abs(x) < 1.25) & (w < 1.6 / 0.6 * 0.99)


def _draw_person(image: Image.Image, table: np.ndarray, u: float, stride: float,
                 colours: tuple[tuple[int, ...], ...]) -> Image.Image:
    """A person (torso, arms, head) centred at image fraction ``u``, behind the table."""
    width, height = image.size
    layer = Image.new('RGBA', image.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(layer)
    shirt, skin, trousers = colours
    cx, w = u * width, 0.085 * width

    def box(x0, y0, x1, y1, colour, ellipse=False):
        shape = draw.ellipse if ellipse else draw.rounded_rectangle
        args = {} if ellipse else {'radius': max(1, int(0.02 * width))}
        shape([cx + x0 * w, y0 * height, cx + x1 * w, y1 * height], fill=(*colour, 255),
              **args)

    swing = 0.25 * stride
    box(-0.85, 0.33, -0.15, 0.6, trousers)
    box(0.15, 0.33, 0.85, 0.6, trousers)
    box(-1.45 + swing, 0.13, -0.95 + swing, 0.42, shirt)
    box(0.95 - swing, 0.13, 1.45 - swing, 0.42, shirt)
    box(-1.0, 0.1, 1.0, 0.4, shirt)
    box(-0.55, -0.02, 0.55, 0.11, skin, ellipse=True)
    alpha = np.asarray(layer, np.float32)[..., 3:] / 255.0 * (~table)[..., None]
    rgb = np.asarray(layer, np.float32)[..., :3]
    base = np.asarray(image, np.float32)
    return Image.fromarray(np.clip(base * (1 - alpha) + rgb * alpha, 0, 255).astype(np.uint8))


def _shake(image: np.ndarray, dx: float, dy: float, degrees: float) -> np.ndarray:
    """The image as seen by a camera shifted by (dx, dy) image fractions and rolled by
    ``degrees`` (|dx|, |dy| <= 0.024, |degrees| <= 2), zoomed 10 % so no border shows."""
    height, width = image.shape[:2]
    small = Image.fromarray(np.clip(image, 0, 255).astype(np.uint8))
    a = math.radians(degrees)
    zoom = 1.0 / 1.1
    cos, sin = zoom * math.cos(a), zoom * math.sin(a)
    cx, cy = width / 2, height / 2
    # Output pixel (x, y) samples the input at this affine map of it.
    coeffs = (cos, -sin, cx - cos * cx + sin * cy + dx * width,
              sin, cos, cy - sin * cx - cos * cy + dy * height)
    moved = small.transform(small.size, Image.Transform.AFFINE, coeffs,
                            resample=Image.Resampling.BILINEAR)
    return np.asarray(moved, np.float32)


class _Canvas:
    """Supersampled drawing in table coordinates."""

    def __init__(self, background: np.ndarray):
        self.height, self.width = background.shape[:2]
        self.image = Image.fromarray(np.clip(background, 0, 255).astype(np.uint8))
        self.draw = ImageDraw.Draw(self.image)
        self.shadow = Image.new('L', self.image.size, 0)
        self.shadow_draw = ImageDraw.Draw(self.shadow)

    def px(self, x, y, z=0.0) -> tuple[float, float]:
        u, v = _project(x, y, z)
        return float(u * self.width), float(v * self.height)

    def scale(self, y) -> float:
        return _X_SCALE * self.width / (1.0 + 0.6 * float(y))

    def polygon(self, points, colour, outline=None) -> None:
        self.draw.polygon([self.px(*p) for p in points], fill=tuple(int(c) for c in colour),
                          outline=outline)

    def shadow_ellipse(self, x, y, rx, ry, z, strength=150) -> None:
        sx, sy = np.array([x, y]) + _SHADOW_SHIFT * z
        cx, cy = self.px(sx, sy)
        s = self.scale(sy) * (1.0 + 0.4 * z)
        self.shadow_draw.ellipse([cx - rx * s, cy - ry * s * 0.55, cx + rx * s,
                                  cy + ry * s * 0.55], fill=int(strength / (1.0 + 1.5 * z)))

    def link(self, a, b, width, colour) -> None:
        pa, pb = self.px(*a), self.px(*b)
        w = max(2, int(width * self.scale((a[1] + b[1]) / 2)))
        dark = tuple(int(c * 0.45) for c in colour)
        light = tuple(int(min(255, c * 1.3 + 30)) for c in colour)
        self.draw.line([pa, pb], fill=dark, width=w + 2)
        self.draw.line([pa, pb], fill=tuple(colour), width=w)
        off = w / 4
        self.draw.line([(pa[0], pa[1] - off), (pb[0], pb[1] - off)], fill=light,
                       width=max(1, w // 3))
        for p in (pa, pb):
            r = w / 2 + 1
            self.draw.ellipse([p[0] - r, p[1] - r, p[0] + r, p[1] + r], fill=dark)
            r = w / 2 - 0.5
            self.draw.ellipse([p[0] - r, p[1] - r, p[0] + r, p[1] + r], fill=tuple(colour))

    def finish(self) -> np.ndarray:
        blurred = self.shadow.filter(ImageFilter.GaussianBlur(radius=self.width / 80))
        shade = 1.0 - np.asarray(blurred, dtype=np.float32)[..., None] / 255.0
        return np.asarray(self.image, dtype=np.float32) * shade


def _draw_box(canvas: _Canvas, centre, z_bottom, size, colour) -> None:
    x, y = centre
    h = size / 2
    top = z_bottom + size
    base = np.array(colour, float)
    canvas.polygon([(x - h, y - h, z_bottom), (x + h, y - h, z_bottom), (x + h, y - h, top),
                    (x - h, y - h, top)], base * 0.62)
    side = x + h if x < _LIGHT[0] else x - h
    canvas.polygon([(side, y - h, z_bottom), (side, y + h, z_bottom), (side, y + h, top),
                    (side, y - h, top)], base * 0.45)
    canvas.polygon([(x - h, y - h, top), (x + h, y - h, top), (x + h, y + h, top),
                    (x - h, y + h, top)], np.minimum(base * 1.15 + 25, 255))


def _draw_mug(canvas: _Canvas, centre) -> None:
    x, y = centre
    radius, height = 0.075, 0.16
    canvas.shadow_ellipse(x + 0.03, y - 0.02, radius * 1.3, radius * 1.6, 0.1, strength=160)
    s = canvas.scale(y)
    bx, by = canvas.px(x, y, 0.0)
    tx, ty = canvas.px(x, y, height)
    r, ry = radius * s, radius * s * 0.45
    body = (200, 40, 40)
    canvas.draw.rectangle([bx - r, ty, bx + r, by], fill=body)
    canvas.draw.rectangle([bx + r * 0.2, ty, bx + r, by], fill=(150, 28, 28))
    canvas.draw.rectangle([bx - r * 0.7, ty, bx - r * 0.35, by], fill=(235, 95, 90))
    canvas.draw.ellipse([bx - r, by - ry, bx + r, by + ry], fill=(150, 28, 28))
    canvas.draw.ellipse([tx - r, ty - ry, tx + r, ty + ry], fill=(230, 70, 70))
    canvas.draw.ellipse([tx - r * 0.8, ty - ry * 0.8, tx + r * 0.8, ty + ry * 0.8],
                        fill=(70, 15, 15))
    canvas.draw.arc([bx + r * 0.6, ty + ry, bx + r * 1.6, by - ry], 270, 90,
                    fill=(160, 30, 30), width=max(2, int(r * 0.3)))


def _draw_target(canvas: _Canvas, centre) -> None:
    x, y = centre
    h = 0.13
    base = canvas.image.copy()
    overlay = ImageDraw.Draw(base)
    corners = [canvas.px(x + dx, y + dy) for dx, dy in ((-h, -h), (h, -h), (h, h), (-h, h))]
    overlay.polygon(corners, fill=(70, 170, 80))
    canvas.image.paste(Image.blend(canvas.image, base, 0.55))
    canvas.draw = ImageDraw.Draw(canvas.image)
    canvas.draw.line(corners + corners[:1], fill=(30, 110, 40), width=max(1, canvas.width // 90))


def _wrist_window(image: np.ndarray, centre: tuple[float, float],
                  size: tuple[int, int]) -> Image.Image:
    """The window of ``image`` centred on pixel ``centre`` (kept inside the image), of the
    output's aspect and ``_WRIST_WINDOW`` of the image's width, resized to ``size`` (w, h)."""
    height, width = image.shape[:2]
    w = _WRIST_WINDOW * width
    h = w * size[1] / size[0]
    left = min(max(centre[0] - w / 2, 0.0), width - w)
    top = min(max(centre[1] - h / 2, 0.0), height - h)
    whole = Image.fromarray(np.clip(image, 0, 255).astype(np.uint8))
    return whole.resize(size, Image.Resampling.BILINEAR, box=(left, top, left + w, top + h))


def _inverse_kinematics(ee: np.ndarray) -> tuple[float, float]:
    dx, dy = ee - _BASE
    l1, l2 = _LINKS
    dist = min(math.hypot(dx, dy), l1 + l2 - 1e-6)
    cos_elbow = (dist * dist - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    elbow = math.acos(max(-1.0, min(1.0, cos_elbow)))
    shoulder = math.atan2(dy, dx) - math.atan2(l2 * math.sin(elbow), l1 + l2 * math.cos(elbow))
    return shoulder, elbow


def _draw_arm(canvas: _Canvas, ee: np.ndarray, z: float, grip: float) -> None:
    shoulder, elbow = _inverse_kinematics(ee)
    elbow_xy = _BASE + _LINKS[0] * np.array([math.cos(shoulder), math.sin(shoulder)])
    wrist = elbow_xy + _LINKS[1] * np.array([math.cos(shoulder + elbow),
                                             math.sin(shoulder + elbow)])
    orange, grey = (226, 132, 38), (120, 124, 130)
    for p, zz in ((_BASE, _ARM_Z), (elbow_xy, _ARM_Z), (wrist, _ARM_Z - 0.05)):
        canvas.shadow_ellipse(p[0], p[1], 0.08, 0.08, zz, strength=90)
    canvas.shadow_ellipse(wrist[0], wrist[1], 0.07, 0.05, z, strength=110)
    canvas.link((_BASE[0], _BASE[1], 0.0), (_BASE[0], _BASE[1], _ARM_Z), 0.16, grey)
    canvas.link((_BASE[0], _BASE[1], _ARM_Z), (elbow_xy[0], elbow_xy[1], _ARM_Z), 0.11, orange)
    canvas.link((elbow_xy[0], elbow_xy[1], _ARM_Z - 0.05), (wrist[0], wrist[1], _ARM_Z - 0.05),
                0.09, orange)
    canvas.link((wrist[0], wrist[1], _ARM_Z - 0.05), (wrist[0], wrist[1], z + 0.08), 0.035, grey)
    opening = 0.1 - 0.03 * grip
    canvas.link((wrist[0] - opening, wrist[1], z + 0.08), (wrist[0] + opening, wrist[1], z + 0.08),
                0.03, (70, 72, 78))
    for side in (-1, 1):
        fx = wrist[0] + side * opening
        canvas.link((fx, wrist[1], z + 0.08), (fx, wrist[1], z - 0.02), 0.025, (55, 57, 62))


def _ease(a: float) -> float:
    return a * a * (3.0 - 2.0 * a)


def _interpolate(plan, s: float) -> np.ndarray:
    """End-effector state (x, y, z, g) at progress s along a plan of keyframes."""
    times = [k[0] for k in plan]
    s = min(max(s, times[0]), times[-1])
    i = max(0, min(int(np.searchsorted(times, s, side='right')) - 1, len(plan) - 2))
    span = times[i + 1] - times[i]
    a = _ease((s - times[i]) / span) if span > 0 else 1.0
    return (1 - a) * np.array(plan[i][1:]) + a * np.array(plan[i + 1][1:])


def _put_back_plan(state: np.ndarray, block: np.ndarray, held: bool, start: np.ndarray,
                   remaining: float):
    """Keyframes that carry the block back to ``start`` and the arm home within ``remaining``."""
    x, y, z, g = state
    keys = [(0.0, x, y, z, g)]
    t = 0.0
    if not held:
        keys += [(t + 0.1, x, y, _TOP_Z, 0.0), (t + 0.25, *block, _TOP_Z, 0.0),
                 (t + 0.32, *block, _GRASP_Z, 0.0), (t + 0.38, *block, _GRASP_Z, 1.0),
                 (t + 0.45, *block, _TOP_Z, 1.0)]
        t = 0.45
    keys += [(t + 0.08, keys[-1][1], keys[-1][2], _TOP_Z, 1.0), (t + 0.3, *start, _TOP_Z, 1.0),
             (t + 0.38, *start, _GRASP_Z, 1.0), (t + 0.43, *start, _GRASP_Z, 0.0),
             (t + 0.48, *start, _TOP_Z, 0.0), (t + 0.65, *_HOME, _TOP_Z, 0.0)]
    squeeze = min(1.0, 0.85 * remaining / keys[-1][0])
    return tuple((k[0] * squeeze, *k[1:]) for k in keys)


def make_episode(seed: int, n_frames: int = 40, speed: float = 1.0, anomaly: str | None = None,
                 onset: int | None = None, size: tuple[int, int] = (128, 128),
                 noise: float = 2.0, time_cap: float = 1.0,
                 pause: tuple[int, int] | None = None, wrist: bool = False) -> ToyEpisode:
    """Render one episode; ``n_frames`` is its length at ``speed`` 1 (it lasts n_frames/speed).
    ``wrist``: a second view per frame too (``wrist_frames``; the others are the same).

    ``pause`` = (start, frames): the arm holds still from frame ``start`` for ``frames``
    frames (the task's progress stops, the sensor noise does not), then carries on; the
    episode lasts that much longer. Nominal episodes only.

    ``onset`` is the first anomalous frame (default: a kind-dependent point of the task).
    An episode of a failure kind lasts ``time_cap`` times the nominal length (the arm idles
    at the end); the others last the nominal length.
    """
    if anomaly is not None and anomaly not in ANOMALIES:
        raise ToySceneError(f'unknown anomaly {anomaly!r}; choose one of {ANOMALIES} or None')
    if n_frames < 4:
        raise ToySceneError(f'n_frames must be at least 4; got {n_frames}')
    if not speed > 0:
        raise ToySceneError(f'speed must be positive; got {speed}')
    if not time_cap >= 1.0:
        raise ToySceneError(f'time_cap must be at least 1; got {time_cap}')
    height, width = int(size[0]), int(size[1])
    if pause is not None and anomaly is not None:
        raise ToySceneError(f'a pause is for nominal episodes; got anomaly {anomaly!r} too')
    if height < 16 or width < 16:
        raise ToySceneError(f'size must be at least 16 x 16 pixels; got {size}')
    rng = np.random.default_rng(seed)
    count = max(4, int(round(n_frames / speed)))
    total = max(count, int(round(count * time_cap))) if anomaly in FAILURE_KINDS else count
    pause_from, pause_len = (0, 0) if pause is None else (int(pause[0]), int(pause[1]))
    if pause is not None and not (0 <= pause_from < count and pause_len >= 1):
        raise ToySceneError(f'pause must start at a frame in [0, {count}) and last >= 1 frame; '
                            f'got {pause}')
    total += pause_len
    end = total
    if anomaly is not None:
        onset = int(round(_ONSETS[anomaly] * (count - 1))) if onset is None else int(onset)
        if not 0 <= onset < count:
            raise ToySceneError(f'onset must be a frame index in [0, {count}); got {onset}')
        if anomaly in _DURATIONS:
            end = min(count, onset + max(2, int(round(_DURATIONS[anomaly] * count))))
    else:
        onset = None
    first = total if onset is None else onset  # the first anomalous frame (none: total)

    start = _BLOCK_START + rng.normal(0.0, 0.015, 2)
    place = _TARGET + rng.normal(0.0, 0.01, 2)
    plan = [list(k) for k in _PLAN]
    for k in plan:
        if np.allclose(k[1:3], _BLOCK_START):
            k[1:3] = start
        elif np.allclose(k[1:3], _TARGET):
            k[1:3] = place
    a1, a2 = rng.uniform(-0.25, 0.25), rng.uniform(-0.12, 0.12)
    brightness = 1.0 + rng.normal(0.0, 0.02)
    mug_at = np.array([rng.uniform(-0.25, 0.2), rng.uniform(0.05, 0.2)])
    knocked = start + np.array([rng.uniform(0.25, 0.4), rng.uniform(-0.28, -0.2)])
    # A stream of its own for the kinds below: the frames of the other kinds and of
    # nominal episodes do not depend on it.
    more = np.random.default_rng([seed, 1])
    wrong = np.array([more.uniform(-0.05, 0.15), more.uniform(0.0, 0.1)])
    person = (tuple(int(c) for c in more.integers(40, 220, size=3)),
              ((224, 180, 150), (170, 120, 90), (110, 75, 55))[int(more.integers(3))],
              (int(more.integers(30, 90)),) * 3)
    # From just inside one edge of the view to just inside the other: in view throughout.
    walk = (-0.1, 1.1) if more.integers(2) else (1.1, -0.1)
    shake = np.clip(more.normal(0.0, 1.0, (total, 3)), -2.0, 2.0) * np.array([0.012, 0.012, 1.0])
    # The wrist view's sensor noise: a stream of its own, so the fixed view is the same with it.
    wrist_noise = np.random.default_rng([seed, 3])
    wrist_frames = np.empty((total, height, width, 3), np.uint8) if wrist else None

    ss = _SUPERSAMPLE
    background = _background(height * ss, width * ss)
    table = _table_mask(height * ss, width * ss) if anomaly == 'passerby' else None
    frames = np.empty((total, height, width, 3), np.uint8)
    joints = np.empty((total, len(JOINT_NAMES)))
    progress = np.empty(total)
    labels = np.zeros(total, bool)
    block = start.copy()
    held = False
    back_plan = None
    knocked_done = False

    def clock(t: float) -> float:
        """Time along the plan (in frames) at frame time ``t``: stopped during the pause."""
        return t if t <= pause_from else max(pause_from, t - pause_len)

    def warp(t: float) -> float:
        tau = clock(t) / (count - 1)
        return tau + a1 * math.sin(math.pi * tau) / math.pi + a2 * math.sin(
            2 * math.pi * tau) / (2 * math.pi)

    for i in range(total):
        anomalous = first <= i < end
        labels[i] = anomalous
        replanned = anomaly in ('put_back', 'wrong_target') and i >= first
        progress[i] = np.nan if replanned else min(1.0, warp(i))
        # Sub-steps between frames, so that a coarse frame rate never skips a grasp.
        for t in (np.linspace(i - 1, i, 9)[1:] if i > 0 else (0.0,)):
            if anomaly in ('put_back', 'wrong_target') and t >= first:
                if back_plan is None:
                    back_plan = _put_back_plan(_interpolate(plan, warp(first)), block, held,
                                               start if anomaly == 'put_back' else wrong,
                                               (count - 1 - first) / (count - 1))
                state = _interpolate(back_plan, (t - first) / (count - 1))
            else:
                state = _interpolate(plan, warp(t))
            if anomaly == 'displaced_object' and t >= first and not knocked_done and not held:
                block, knocked_done = knocked.copy(), True
            ee, z, grip = state[:2], float(state[2]), float(state[3])
            if not held and grip > 0.5 and np.linalg.norm(ee - block) < 0.06 and z < 0.1:
                held = True
            elif held and grip <= 0.5:
                held = False
            if held:
                block = ee.copy()
        block_z = max(0.0, z - _GRASP_Z) if held else 0.0
        shoulder, elbow = _inverse_kinematics(ee)
        joints[i] = (shoulder, elbow, z, grip)

        canvas = _Canvas(background * brightness)
        if anomaly == 'passerby' and anomalous and table is not None:
            a = (i - first) / max(1, end - first - 1)
            canvas.image = _draw_person(canvas.image, table, walk[0] + a * (walk[1] - walk[0]),
                                        math.sin(2 * math.pi * a * 2.5), person)
            canvas.draw = ImageDraw.Draw(canvas.image)
        _draw_target(canvas, place)
        canvas.shadow_ellipse(block[0], block[1], _BLOCK_SIZE * 0.75, _BLOCK_SIZE * 0.9,
                              block_z, strength=170)
        if anomaly == 'foreign_object' and anomalous:
            _draw_mug(canvas, mug_at)
        _draw_box(canvas, block, block_z, _BLOCK_SIZE, (40, 88, 205))
        _draw_arm(canvas, ee, z, grip)
        image = canvas.finish()
        if anomaly == 'light_change' and anomalous:
            ramp = min(1.0, (i - first + 1) / 3.0)
            image = image * (1.0 - ramp * np.array([0.3, 0.42, 0.55]))
        if wrist_frames is not None:
            # Around the fingers and the table under them.
            view = _wrist_window(image, canvas.px(ee[0], ee[1], z / 2), (width, height))
            noisy = np.asarray(view, np.float32) + wrist_noise.normal(0.0, noise,
                                                                      (height, width, 3))
            wrist_frames[i] = np.clip(np.round(noisy), 0, 255).astype(np.uint8)
        if anomaly == 'shake' and anomalous:
            image = _shake(image, *shake[i])
        small = Image.fromarray(np.clip(image, 0, 255).astype(np.uint8)).resize(
            (width, height), Image.Resampling.BOX)
        pixels = np.asarray(small, np.float32) + rng.normal(0.0, noise, (height, width, 3))
        frames[i] = np.clip(np.round(pixels), 0, 255).astype(np.uint8)
    name = f'toy_{seed}' + (f'_{anomaly}' if anomaly else '') + (
        f'_x{speed:g}' if speed != 1.0 else '') + (
        f'_pause{pause_from}+{pause_len}' if pause is not None else '')
    return ToyEpisode(frames=frames, joints=joints, anomaly_labels=labels, progress=progress,
                      name=name, anomaly=anomaly, onset=onset,
                      pause=None if pause is None else (pause_from, pause_len),
                      wrist_frames=wrist_frames)
