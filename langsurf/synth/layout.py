"""The random layout of a synthetic scene: room, objects, light and cameras, all drawn from the seed.

World frame: z up, metres; the floor is z = 0 and the objects stand on it around the origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from langsurf.errors import LangsurfError
from langsurf.synth.texture import srgb_to_lab

# Object categories: named colours that the built-in palette encoder knows (sRGB base colours). Only chromatic
# names are used, so that the neutral floor and walls never belong to a category.
COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (215, 35, 35),
    "green": (45, 165, 60),
    "blue": (40, 75, 215),
    "yellow": (240, 215, 45),
    "orange": (245, 135, 25),
    "purple": (135, 55, 175),
    "cyan": (45, 200, 215),
    "pink": (240, 140, 190),
}
# With colours="all" objects may also be black or white: these need lightness relative to the room, not hue.
NEUTRAL_COLOURS: dict[str, tuple[int, int, int]] = {"white": (235, 235, 232), "black": (28, 28, 30)}
PRIMITIVES = ("box", "sphere", "cylinder")
ROOM_HALF = 4.0  # the walls stand at x, y = +-ROOM_HALF
ROOM_HEIGHT = 2.8
PLACEMENT_RADIUS = 1.3  # object centres lie within this distance of the origin
SAME_COLOUR_APART = 1.4  # minimum distance of two objects of one colour, so that few views see them touch
CAMERA_RADIUS = 3.2
CAMERA_HEIGHTS = (1.45, 2.1)  # the cameras' height goes up and down twice around the ring, within these
LOOK_AT = np.array([0.0, 0.0, 0.35])
HFOV_DEGREES = 56.0
# Room tones (CIELAB of the floor, then the four walls' tones) for each `room` setting.
ROOM_LABS: dict[str, tuple[np.ndarray, tuple[np.ndarray, ...]]] = {
    "light": (np.array([68.0, 2.0, 9.0]), (np.array([74.0, 1.0, 6.0]), np.array([80.0, 0.0, 0.0]), np.array([78.0, 3.0, 13.0]), np.array([66.0, -1.0, -4.0]))),
    "dark": (np.array([30.0, 1.0, 3.0]), (np.array([34.0, 0.0, 2.0]), np.array([38.0, 0.0, 0.0]), np.array([32.0, 1.0, 4.0]), np.array([36.0, -1.0, -2.0]))),
    "bright": (np.array([84.0, 1.0, 5.0]), (np.array([90.0, 0.0, 2.0]), np.array([93.0, 0.0, 0.0]), np.array([88.0, 1.0, 6.0]), np.array([91.0, -1.0, -2.0]))),
}
PATTERNS = ("plain", "checker", "stripes", "blotches")  # object textures; pattern="mixed" draws one per object
PATTERN_SIZE = 0.09  # metres: checker cell side, stripe width, blotch size


MAX_VIEWS = 1000  # a ring of 1000 views is already ~1 GB of PNGs at 320x240


@dataclass(frozen=True)
class SynthConfig:
    """What to generate; everything else is drawn from `seed`."""

    seed: int = 0
    views: int = 24  # cameras on a ring around and above the objects
    width: int = 320
    height: int = 240
    objects: int = 6  # at least one colour is used by two objects
    supersample: int = 2  # rays per pixel side, averaged (anti-aliasing); ground truth uses the pixel centre
    label_every: int = 4  # LERF-style label JSON for views 0, k, 2k, ...
    arc: float = 360.0  # degrees of the ring the cameras cover (less: a denser arc, e.g. for a quick SfM run)
    # Light and materials (the defaults are the "easy" look; PRESETS["hard"] is a real room's light):
    ambient: float = 0.62  # light that reaches every surface, shadowed and back-facing ones too (white = 1)
    sun: float = 0.38  # directional light with cast shadows, times cos(normal, light) on lit surfaces
    room: str = "light"  # floor and wall tones: light | dark | bright (ROOM_LABS)
    pattern: str = "plain"  # object textures: plain | checker | stripes | blotches | mixed (one drawn per object)
    pattern_shade: float = 0.0  # L* offset of the pattern's second shade; 0: -25 or +20, drawn per object
    specular: float = 0.0  # strength of white Blinn-Phong highlights on glossy objects (0: view-independent)
    glossy: float = 0.5  # share of objects that are glossy when specular > 0
    colours: str = "chromatic"  # object colours: chromatic (COLOURS) | all (also NEUTRAL_COLOURS, black and white)

    def validate(self) -> None:
        if not 2 <= self.views <= MAX_VIEWS:
            raise LangsurfError(f"--views {self.views}: must be 2..{MAX_VIEWS}")
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise LangsurfError(f"--width {self.width} --height {self.height}: each side must be 16..4096 pixels")
        if self.objects < 2:
            raise LangsurfError(f"objects={self.objects}: must be at least 2")
        if not 1 <= self.supersample <= 4:
            raise LangsurfError(f"supersample={self.supersample}: must be 1..4")
        if not 0 < self.arc <= 360:
            raise LangsurfError(f"--arc {self.arc}: must be in (0, 360] degrees")
        if self.label_every < 1:
            raise LangsurfError(f"label_every={self.label_every}: must be at least 1")
        if not (0 <= self.ambient <= 2 and 0 <= self.sun <= 2 and self.ambient + self.sun > 0):
            raise LangsurfError(f"--ambient {self.ambient} --sun {self.sun}: each must be in [0, 2], not both 0")
        if self.room not in ROOM_LABS:
            raise LangsurfError(f"--room {self.room!r}: must be one of {', '.join(ROOM_LABS)}")
        if self.pattern not in (*PATTERNS, "mixed"):
            raise LangsurfError(f"--pattern {self.pattern!r}: must be one of {', '.join(PATTERNS)}, mixed")
        if not -60 <= self.pattern_shade <= 60:
            raise LangsurfError(f"--pattern-shade {self.pattern_shade}: must be in [-60, 60] L* (0: drawn)")
        if not (0 <= self.specular <= 2 and 0 <= self.glossy <= 1):
            raise LangsurfError(f"--specular {self.specular} (0..2) or glossy {self.glossy} (0..1) out of range")
        if self.colours not in ("chromatic", "all"):
            raise LangsurfError(f"--colours {self.colours!r}: must be chromatic or all")
        if self.objects > len(object_colours(self)) + 1:
            raise LangsurfError(f"objects={self.objects}: must be 2..{len(object_colours(self)) + 1}")


# Named settings of the light and materials. "easy" is the default SynthConfig (soft light, light room, plain
# objects); "hard" is what a real indoor capture shows: a face turned away from the sun gets a third to a half of
# the lit face's light, dark grey room, patterned and glossy objects, black and white objects among the colours.
PRESETS: dict[str, dict[str, float | str]] = {
    "easy": {},
    "hard": {"ambient": 0.3, "sun": 0.75, "room": "dark", "pattern": "mixed", "specular": 0.4, "colours": "all"},
}


def preset_config(preset: str = "easy", **overrides: object) -> SynthConfig:
    """The SynthConfig of a named preset (PRESETS) with some fields replaced; overrides of None are ignored."""
    if preset not in PRESETS:
        raise LangsurfError(f"--preset {preset!r}: must be one of {', '.join(PRESETS)}")
    fields = {**PRESETS[preset], **{k: v for k, v in overrides.items() if v is not None}}
    return SynthConfig(**fields)  # type: ignore[arg-type]


def object_colours(config: SynthConfig) -> dict[str, tuple[int, int, int]]:
    """name -> sRGB of the colours objects are painted in."""
    return {**COLOURS, **NEUTRAL_COLOURS} if config.colours == "all" else COLOURS


@dataclass
class Instance:
    """One object. `size` is its full extent in its own frame (box sides; sphere and cylinder: diameter,
    diameter, height), `yaw` its rotation about the world z axis; it stands on the floor at `center` - z."""

    id: int  # index into the instance list; the value in instance maps
    category: str  # a colour name
    category_id: int  # index into the category list; the value in category maps
    primitive: str  # box | sphere | cylinder
    rgb: tuple[int, int, int]  # sRGB base colour
    center: list[float]  # [3] world
    size: list[float]  # [3]
    yaw: float  # radians
    pattern: str = "plain"  # PATTERNS
    pattern_shade: float = 0.0  # L* offset of the pattern's second shade
    glossy: bool = False  # gets specular highlights (when the config's specular > 0)

    @property
    def bounds(self) -> np.ndarray:
        """[2, 3] world axis-aligned bounding box (min, max)."""
        c, s = np.asarray(self.center), np.asarray(self.size)
        if self.primitive == "box":
            cos, sin = abs(math.cos(self.yaw)), abs(math.sin(self.yaw))
            half = np.array([cos * s[0] + sin * s[1], sin * s[0] + cos * s[1], s[2]]) / 2
        else:
            half = s / 2
        return np.stack([c - half, c + half])


@dataclass
class Surface:
    """A mesh in the ray-casting scene: an object or a part of the room."""

    kind: str  # floor | wall | box | sphere | cylinder
    mesh: o3d.geometry.TriangleMesh
    instance: int = -1  # -1 for the room
    lab: np.ndarray = field(default_factory=lambda: np.zeros(3))  # base CIELAB of a room part
    along: np.ndarray = field(default_factory=lambda: np.zeros(3))  # a wall's horizontal direction
    bricks: bool = False


@dataclass
class Layout:
    config: SynthConfig
    categories: list[str]
    instances: list[Instance]
    surfaces: list[Surface]
    light: np.ndarray  # [3] unit direction towards the light
    K: np.ndarray  # [3, 3] shared pinhole intrinsics
    poses: list[tuple[np.ndarray, np.ndarray]]  # per view world-to-camera (R [3, 3], t [3]), OpenCV axes


def make_layout(config: SynthConfig) -> Layout:
    """Draw the scene for `config.seed`: same seed, same scene."""
    config.validate()
    rng = np.random.default_rng(config.seed)
    palette = object_colours(config)
    instances = _draw_instances(rng, config.objects, palette)
    categories = sorted({i.category for i in instances}, key=list(palette).index)
    _draw_materials(np.random.default_rng([config.seed, 4]), config, instances)  # own stream: layouts stay as they were
    for inst in instances:
        inst.category_id = categories.index(inst.category)
    surfaces = _room(rng, config.room) + [Surface(i.primitive, _object_mesh(i), instance=i.id) for i in instances]
    azimuth = rng.uniform(0, 2 * math.pi)
    light = np.array([math.cos(azimuth) * 0.45, math.sin(azimuth) * 0.45, 0.9])
    fx = config.width / 2 / math.tan(math.radians(HFOV_DEGREES) / 2)
    K = np.array([[fx, 0.0, config.width / 2], [0.0, fx, config.height / 2], [0.0, 0.0, 1.0]])
    return Layout(config, categories, instances, surfaces, light / np.linalg.norm(light), K, _draw_poses(rng, config.views, config.arc))


def _draw_instances(rng: np.random.Generator, n: int, palette: dict[str, tuple[int, int, int]]) -> list[Instance]:
    names = list(palette)
    distinct = [names[k] for k in rng.choice(len(names), size=min(n - 1, len(names)), replace=False)]
    colours = distinct + [distinct[0]] + [distinct[k] for k in rng.integers(0, len(distinct), n - len(distinct) - 1)]
    colours = [colours[k] for k in rng.permutation(n)]
    for attempt in range(1000):
        shapes = [_draw_shape(rng, scale=1.0 - 0.0004 * attempt) for _ in range(n)]
        placed: list[tuple[np.ndarray, float]] = []
        for k, (_, size, _) in enumerate(shapes):
            reach = 0.5 * math.hypot(size[0], size[1])
            for _ in range(200):
                r, a = PLACEMENT_RADIUS * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
                xy = np.array([r * math.cos(a), r * math.sin(a)])
                gaps = [np.linalg.norm(xy - q) - reach - s for q, s in placed]
                same = [np.linalg.norm(xy - placed[j][0]) for j in range(len(placed)) if colours[j] == colours[k]]
                if all(g > 0.12 for g in gaps) and all(d > SAME_COLOUR_APART for d in same):
                    placed.append((xy, reach))
                    break
            else:
                break
        if len(placed) == n:
            break
    else:
        raise AssertionError("object placement failed")  # unreachable for n <= 9 at these sizes
    return [
        Instance(k, colours[k], -1, prim, palette[colours[k]], [float(xy[0]), float(xy[1]), size[2] / 2], size, yaw)
        for k, ((prim, size, yaw), (xy, _)) in enumerate(zip(shapes, placed))
    ]


def _draw_materials(rng: np.random.Generator, config: SynthConfig, instances: list[Instance]) -> None:
    """Each object's pattern, the L* offset of its second shade and whether it is glossy."""
    for inst in instances:
        pattern = PATTERNS[rng.integers(len(PATTERNS))] if config.pattern == "mixed" else config.pattern
        shade = config.pattern_shade or float(rng.choice([-25.0, 20.0]))
        if inst.category in NEUTRAL_COLOURS:  # white gets a darker shade, black a lighter one, both small
            shade = 12.0 if srgb_to_lab(inst.rgb)[0] < 50 else -12.0
        glossy = bool(rng.random() < config.glossy) and config.specular > 0
        inst.pattern, inst.pattern_shade, inst.glossy = pattern, shade, glossy


def _draw_shape(rng: np.random.Generator, scale: float) -> tuple[str, list[float], float]:
    prim = PRIMITIVES[rng.integers(len(PRIMITIVES))]
    if prim == "box":
        size = [rng.uniform(0.3, 0.65), rng.uniform(0.3, 0.65), rng.uniform(0.3, 0.75)]
    elif prim == "sphere":
        d = 2 * rng.uniform(0.18, 0.32)
        size = [d, d, d]
    else:
        d = 2 * rng.uniform(0.14, 0.26)
        size = [d, d, rng.uniform(0.4, 0.9)]
    return prim, [float(s * scale) for s in size], float(rng.uniform(0, math.pi) if prim == "box" else 0.0)


def _object_mesh(inst: Instance) -> o3d.geometry.TriangleMesh:
    sx, sy, sz = inst.size
    if inst.primitive == "box":
        mesh = o3d.geometry.TriangleMesh.create_box(sx, sy, sz).translate([-sx / 2, -sy / 2, -sz / 2])
    elif inst.primitive == "sphere":
        mesh = o3d.geometry.TriangleMesh.create_sphere(sx / 2, resolution=48)
    else:
        mesh = o3d.geometry.TriangleMesh.create_cylinder(sx / 2, sz, resolution=64, split=1)
    rot = o3d.geometry.get_rotation_matrix_from_axis_angle(np.array([0.0, 0.0, inst.yaw]))
    return mesh.rotate(rot, center=np.zeros(3)).translate(inst.center)


def _quad(corners: np.ndarray) -> o3d.geometry.TriangleMesh:
    """corners [4, 3] in order around the quad -> a two-triangle mesh."""
    return o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(corners), o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]]))
    )


def _room(rng: np.random.Generator, room: str) -> list[Surface]:
    h, z = ROOM_HALF, ROOM_HEIGHT
    floor_lab, wall_labs = ROOM_LABS[room]
    floor = Surface("floor", _quad(np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], float)), lab=floor_lab)
    walls = []
    brick_walls = set(rng.choice(4, size=2, replace=False).tolist())
    tones = rng.permutation(len(wall_labs))
    for k in range(4):
        a = k * math.pi / 2
        normal = np.array([math.cos(a), math.sin(a), 0.0])  # outward; the wall stands at distance h
        along = np.array([-math.sin(a), math.cos(a), 0.0])
        base = normal * h
        corners = np.array([base - h * along, base + h * along, base + h * along + [0, 0, z], base - h * along + [0, 0, z]])
        walls.append(Surface("wall", _quad(corners), lab=wall_labs[tones[k]], along=along, bricks=k in brick_walls))
    return [floor, *walls]


def _draw_poses(rng: np.random.Generator, n: int, arc: float) -> list[tuple[np.ndarray, np.ndarray]]:
    phase = rng.uniform(0, 2 * math.pi)
    step = math.radians(arc) / (n if arc >= 360 else n - 1)  # a full ring does not repeat its first view
    poses = []
    for k in range(n):
        a = phase + step * (k + rng.uniform(-0.1, 0.1))
        r = CAMERA_RADIUS + rng.uniform(-0.15, 0.15)
        lo, hi = CAMERA_HEIGHTS
        z = lo + (hi - lo) * (0.5 - 0.5 * math.cos(2 * (a - phase))) + rng.uniform(-0.05, 0.05)
        centre = np.array([r * math.cos(a), r * math.sin(a), z])
        poses.append(look_at(centre, LOOK_AT + rng.uniform(-0.1, 0.1, 3)))
    return poses


def look_at(centre: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R [3, 3], t [3]) in OpenCV axes (x right, y down, z forward) of a camera at `centre`
    looking at `target` with the world z axis up."""
    forward = (target - centre) / np.linalg.norm(target - centre)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    return R, -R @ centre
