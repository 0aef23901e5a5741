"""Offscreen pictures of a character: the simulated body, translucent "puppets" of body states
(the kinematic reference, a world-model prediction), a following camera, a grid floor and a caption.

A puppet is a copy of the character's shapes on free mocap bodies, so it can show any body states
``[B]`` (positions and rotations) without joint coordinates. Rendering is MuJoCo's offscreen
renderer (``MUJOCO_GL=egl``, set by the package unless given; ``osmesa`` works too), encoding is imageio with the ffmpeg
that ``imageio-ffmpeg`` ships (``.mp4``) or Pillow (``.gif``).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np

from supertrack.character.character import Character
from supertrack.errors import SupertrackError
from supertrack.sim.boxes import BoxConfig, with_boxes
from supertrack.sim.terrain import TerrainConfig, with_terrain
from supertrack.state import BodyState

GHOST_RGBA = (0.35, 0.65, 1.0, 0.35)
PREDICTION_RGBA = (1.0, 0.45, 0.2, 0.45)
FOLLOW_TAU_S = 0.25  # the follow camera's time constant (seconds)
_GRID = """<texture name="grid" type="2d" builtin="checker" rgb1=".32 .36 .4" rgb2=".26 .3 .34" width="300"
  height="300" mark="edge" markrgb=".6 .6 .6"/>
<material name="grid" texture="grid" texrepeat="1 1" texuniform="true" reflectance=".1"/>"""


def viz_mjcf(character: Character, puppets: list[tuple[float, float, float, float]],
             terrain: TerrainConfig | None = None, boxes: BoxConfig | None = None) -> str:
    """The character's MJCF plus one mocap-body puppet per colour, a grid floor (on ``terrain``, the
    gym's ground), the gym's thrown ``boxes`` (if their mass is above 0) and a skybox."""
    mjcf = with_terrain(character.mjcf, terrain or TerrainConfig())
    root = ET.fromstring(mjcf)
    world = root.find("worldbody")
    bodies = [b for b in world.iter("body")]  # the character's, before any boxes
    if boxes is not None and boxes.mass > 0:
        root = ET.fromstring(with_boxes(mjcf, boxes))
        world = root.find("worldbody")
    for k, rgba in enumerate(puppets):
        for b in bodies:
            pb = ET.SubElement(world, "body", name=f"puppet{k}_{b.get('name')}", mocap="true")
            for g in b.findall("geom"):
                attrs = {a: v for a, v in g.attrib.items() if a not in ("mass", "density")}
                attrs.update(contype="0", conaffinity="0", rgba=" ".join(str(c) for c in rgba))
                ET.SubElement(pb, "geom", attrs)
    asset = root.find("asset")
    if asset is None:
        asset = ET.SubElement(root, "asset")
    for el in ET.fromstring(f"<a>{_GRID}</a>"):
        asset.append(el)
    for floor in world.findall("geom"):
        if floor.get("name", "").startswith("floor"):  # the plane, or each copy of the terrain
            floor.set("material", "grid")
            floor.attrib.pop("rgba", None)
    visual = ET.SubElement(root, "visual")
    ET.SubElement(visual, "global", offwidth="1280", offheight="960")
    ET.SubElement(visual, "headlight", ambient=".45 .45 .45", diffuse=".5 .5 .5")
    return ET.tostring(root, encoding="unicode")


def follow_step(lookat: np.ndarray, vel: np.ndarray, target: np.ndarray, dt: float,
                tau: float = FOLLOW_TAU_S) -> tuple[np.ndarray, np.ndarray]:
    """One step of the follow camera: its point ``lookat`` and that point's velocity ``vel`` (``[2]``, on
    the ground) move towards ``target`` ``[2]`` over ``dt`` seconds (double exponential smoothing, with
    time constant ``tau``). A target moving at a constant velocity is followed without lag (a plain
    exponential average trails it by velocity x ``tau``), its sway is smoothed over ``tau``, and after
    a gap of many ``tau`` (a strip's moments, seconds apart) the camera is on the target. Returns the
    new ``(lookat, vel)``."""
    if dt <= 0:
        raise ValueError(f"dt must be positive (got {dt})")
    a = 1.0 - math.exp(-dt / tau)
    predicted = lookat + vel * dt
    new = predicted + a * (target - predicted)
    return new, vel + a * ((new - lookat) / dt - vel)


class Scene:
    """A renderer for one character and its puppets; ``frame(...)`` returns an RGB image."""

    def __init__(self, character: Character, puppets: int = 1, width: int = 640, height: int = 480,
                 colours: list[tuple[float, float, float, float]] | None = None, terrain: TerrainConfig | None = None,
                 boxes: BoxConfig | None = None):
        colours = colours or [GHOST_RGBA, PREDICTION_RGBA][:puppets]
        try:
            self.model = mujoco.MjModel.from_xml_string(viz_mjcf(character, colours, terrain, boxes))
            self.data = mujoco.MjData(self.model)
            self.renderer = mujoco.Renderer(self.model, height, width)
        except Exception as e:  # no GL: say what to install
            raise SupertrackError(f"offscreen rendering failed ({e}); install Mesa's EGL "
                                  "(apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri) or set MUJOCO_GL=osmesa "
                                  "with libosmesa6") from None
        self.nb = character.num_bodies
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.distance = 3.2
        self.camera.elevation = -12.0
        self.camera.azimuth = 120.0
        self._lookat: np.ndarray | None = None  # [2] the follow camera's point on the ground
        self._lookat_vel = np.zeros(2)  # [2] its velocity (m/s)
        self._t: float | None = None  # the time of the last frame drawn (s)

    def set_puppet(self, k: int, state: BodyState) -> None:
        """Put puppet ``k`` at body states ``[B]`` (``pos [B, 3]``, ``rot [B, 4]``)."""
        rows = slice(k * self.nb, (k + 1) * self.nb)
        self.data.mocap_pos[rows] = state.pos.detach().double().cpu().numpy()
        self.data.mocap_quat[rows] = state.rot.detach().double().cpu().numpy()

    def frame(self, qpos: np.ndarray | None, caption: str = "", follow: np.ndarray | None = None,
              t: float | None = None) -> np.ndarray:
        """Render the simulated character at ``qpos`` (or hidden far away if None; with the scene's boxes,
        their coordinates follow the character's). The camera looks at ``follow`` (default: the root
        body), smoothed in time (:func:`follow_step`) from the frame before when ``t`` (seconds) is later
        than that frame's, else straight at it. ``[H, W, 3]`` uint8."""
        if qpos is None:
            self.data.qpos[:] = self.model.qpos0
            self.data.qpos[2] = -50.0
        else:
            self.data.qpos[: len(qpos)] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        target = np.array(follow if follow is not None else self.data.xpos[1], dtype=float)[:2]
        if self._lookat is None or t is None or self._t is None or t <= self._t:
            self._lookat, self._lookat_vel = target, np.zeros(2)
        else:
            self._lookat, self._lookat_vel = follow_step(self._lookat, self._lookat_vel, target, t - self._t)
        self._t = t
        self.camera.lookat[:] = (*self._lookat, 0.9)
        self.renderer.update_scene(self.data, self.camera)
        img = self.renderer.render()
        return _caption(img, caption) if caption else img

    def cut(self) -> None:
        """The next frame looks straight at its target (after the character is moved elsewhere)."""
        self._lookat = None

    def close(self) -> None:
        self.renderer.close()


def _caption(img: np.ndarray, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw

    im = Image.fromarray(img)
    draw = ImageDraw.Draw(im)
    x, y = 10, 8
    for dx, dy in ((1, 1), (-1, 1), (1, -1), (-1, -1)):
        draw.text((x + dx, y + dy), text, fill=(0, 0, 0))
    draw.text((x, y), text, fill=(255, 255, 255))
    return np.asarray(im)


def write_video(frames: list[np.ndarray], path: str | Path, fps: float) -> Path:
    """Encode ``frames`` to ``.mp4`` (H.264 through imageio-ffmpeg) or ``.gif``."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        imageio.mimsave(path, frames, duration=1000.0 / fps, loop=0)
    elif path.suffix.lower() == ".mp4":
        with imageio.get_writer(path, fps=fps, codec="libx264", quality=7, macro_block_size=8) as w:
            for f in frames:
                w.append_data(f)
    else:
        raise SupertrackError(f"{path}: the output must end in .mp4 or .gif")
    return path
