"""``supertrack view RUN``: a web page that shows the run's character tracking a clip live, with the
mocap as a translucent ghost, served from Python by viser (its wheel ships the page; no build).

The page is a three.js scene: each geom of the character is a mesh under its body's frame, the
simulated character solid and the reference ghost blue; a panel picks the clip, restarts, pauses,
steps one frame, slows time down, makes the camera follow, and shows the survival clock and the
falls. The character (:class:`~supertrack.viz.live.LiveCharacter`) is stepped by one thread at
60 control steps a second of wall-clock (times the speed); each step's body poses go to every
open page at once. It needs no display: over SSH, forward the port
(``ssh -L 8080:localhost:8080 HOST``) and open ``http://localhost:8080``.

With a :class:`~supertrack.control.live.SteeredCharacter` (``view --control``), the panel also
steers its motion-matching controller: buttons, and viser's hotkeys W A S D (shift runs) and X.

On rough ground (a run trained there, or ``view --terrain rough``) the heightfield is drawn as the
simulation has it; with boxes (``view --boxes KG``) the panel throws one now or turns the gym's
throw every ``--box-every`` seconds on and off, and the boxes are drawn in flight.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import torch

from supertrack.sim.terrain import TerrainConfig, make_heights
from supertrack.viz.live import GeomShape, LiveCharacter, character_shapes

GHOST_RGB = (77, 128, 255)
GHOST_OPACITY = 0.35
PREDICTION_RGB = (255, 140, 26)
STEER_MOVES = ("forward", "left", "back", "right", "stop")
STEER_KEYS = {"W": "forward", "A": "left", "S": "back", "D": "right", "X": "stop"}
PREDICTION_FRAMES = 32  # each open-loop prediction of the world model, as Fig. 1 and the policy's window
TERRAIN_RGB = (190, 190, 180)
BOX_RGB = (230, 77, 51)  # the boxes' colour in the model (with_boxes)
TERRAIN_TILES = 3  # copies of the heightfield drawn along each side (the simulation's repeat on)


def shape_mesh(shape: GeomShape) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices [V, 3], faces [F, 3])`` of a geom in its own frame (MuJoCo's sizes: radius and
    half-length for capsules and cylinders, half-sizes for boxes, radius for spheres)."""
    import trimesh  # viser's dependency

    size = shape.size
    if shape.kind == "capsule":
        mesh = trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=[12, 12])
    elif shape.kind == "sphere":
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=size[0])
    elif shape.kind == "box":
        mesh = trimesh.creation.box(extents=[2 * s for s in size[:3]])
    elif shape.kind == "cylinder":
        mesh = trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=16)
    elif shape.kind == "ellipsoid":
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        mesh.apply_scale(size[:3])
    else:
        raise ValueError(f"the viewer cannot draw a {shape.kind} geom")
    return np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.faces, dtype=np.uint32)


def terrain_mesh(cfg: TerrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices [S*S, 3], faces [F, 3])`` of rough ground's heightfield centred on the origin, split
    into triangles as MuJoCo splits it (see :func:`~supertrack.sim.terrain.height_at`): the ground the
    simulation has, to draw. Copies of it every ``(S - 1) * cell`` metres continue it."""
    heights = make_heights(cfg)
    rows, cols = heights.shape
    x = (np.arange(cols) - (cols - 1) / 2) * cfg.cell
    y = (np.arange(rows) - (rows - 1) / 2) * cfg.cell
    gx, gy = np.meshgrid(x, y)  # [rows, cols]: x along the columns, y along the rows
    vertices = np.stack((gx, gy, heights), axis=-1).reshape(-1, 3).astype(np.float32)
    at = np.arange(rows * cols).reshape(rows, cols)
    a, b, c, d = at[:-1, :-1], at[:-1, 1:], at[1:, :-1], at[1:, 1:]  # (r, c), (r, c+1), (r+1, c), (r+1, c+1)
    faces = np.concatenate((np.stack((a, b, d), -1).reshape(-1, 3),  # u >= v, counter-clockwise from above
                            np.stack((a, d, c), -1).reshape(-1, 3)))  # u < v
    return vertices, faces.astype(np.uint32)


class Viewer:
    """The server, the scene and the stepping thread; see the module docstring."""

    def __init__(self, live: LiveCharacter, host: str = "0.0.0.0", port: int = 8080, speed: float = 1.0):
        import viser

        self.live = live
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.port = self.server.get_port()
        self.paused = False
        self.speed = speed
        self.follow = True
        self._step_once = False
        self.last_move = "stop"  # the stick's last move (a SteeredCharacter)
        self.last_view = (-1.0, 1.0)  # and the camera's forward on the ground it was seen from (not normalised here)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.steps = 0
        self._rate = (time.monotonic(), 0)  # (when, steps) at the last rate reading
        self.steps_per_s = 0.0  # control steps a second of wall-clock over the last second or so (real time: 60)
        self._lock = threading.Lock()  # the character is stepped and restarted under it
        scene = self.server.scene
        scene.set_up_direction("+z")
        terrain = live.run.config.gym.terrain
        if terrain.kind == "flat":
            self.floor = scene.add_grid("/floor", width=40.0, height=40.0, plane="xy", cell_size=0.5,
                                        section_size=2.0)
        else:
            vertices, faces = terrain_mesh(terrain)
            step = float(vertices[:, 0].max() - vertices[:, 0].min())  # the field's period
            side = min(TERRAIN_TILES, terrain.tiles) // 2
            at = [(i * step, j * step, 0.0) for i in range(-side, side + 1) for j in range(-side, side + 1)]
            self.floor = scene.add_batched_meshes_simple(
                "/floor", vertices, faces, batched_wxyzs=[(1.0, 0.0, 0.0, 0.0)] * len(at), batched_positions=at,
                batched_colors=TERRAIN_RGB, lod="off", cast_shadow=False)
        edge = live.run.config.gym.boxes.size
        self.box_frames = [scene.add_box(f"/boxes/box{k}", color=BOX_RGB, dimensions=(edge,) * 3)
                           for k in range(live.box_count)]
        shapes = character_shapes(live.run.character.mjcf)
        nbodies = live.run.character.num_bodies
        puppets = ("sim", "ghost", "prediction") if live.can_predict else ("sim", "ghost")
        self.frames = {who: [scene.add_frame(f"/{who}/b{b}", show_axes=False, visible=who != "prediction")
                             for b in range(nbodies)] for who in puppets}
        for k, shape in enumerate(shapes):
            vertices, faces = shape_mesh(shape)
            solid = tuple(int(255 * c) for c in shape.rgba[:3])
            scene.add_mesh_simple(f"/sim/b{shape.body}/g{k}", vertices, faces, color=solid, position=shape.pos,
                                  wxyz=shape.quat)
            for who, rgb in (("ghost", GHOST_RGB), ("prediction", PREDICTION_RGB))[: len(puppets) - 1]:
                scene.add_mesh_simple(f"/{who}/b{shape.body}/g{k}", vertices, faces, color=rgb, opacity=GHOST_OPACITY,
                                      position=shape.pos, wxyz=shape.quat, cast_shadow=False)
        self._gui()
        if live.box_count:
            self._boxes_gui()
        if hasattr(live, "steer"):
            self._steering_gui()
        self._show()

    # -- the panel ---------------------------------------------------------------------------
    def _gui(self) -> None:
        gui = self.server.gui
        live = self.live
        clip = gui.add_dropdown("clip", tuple(live.clips), initial_value=live.clips[live.clip])
        restart = gui.add_button("restart")
        pause = gui.add_checkbox("paused", initial_value=False)
        step = gui.add_button("step one frame")
        speed = gui.add_slider("speed", min=0.05, max=1.0, step=0.05, initial_value=self.speed)
        follow = gui.add_checkbox("follow camera", initial_value=True)
        ghost = gui.add_checkbox("show the mocap ghost", initial_value=True)
        on_character = gui.add_checkbox("the ghost on the character", initial_value=live.ghost_place == "character",
                                        hint="moved on the ground onto the simulated root, turned to its heading: "
                                             "the pose the policy tracks; off, the ghost is where the mocap is (on "
                                             "flat ground the character drifts away from it)")
        predict = gui.add_checkbox(f"world model, {PREDICTION_FRAMES} frames open loop (orange)", initial_value=False,
                                   visible=live.can_predict,
                                   hint="the world model steps beside the simulation with the same PD targets, "
                                        f"from the simulated state every {PREDICTION_FRAMES} frames (Fig. 1)")
        self.clock = gui.add_markdown("")

        @clip.on_update
        def _(_event) -> None:
            with self._lock:
                live.restart(clip.value)

        @restart.on_click
        def _(_event) -> None:
            with self._lock:
                live.restart()

        @pause.on_update
        def _(_event) -> None:
            self.paused = pause.value

        @step.on_click
        def _(_event) -> None:
            self._step_once = True

        @speed.on_update
        def _(_event) -> None:
            self.speed = float(speed.value)

        @follow.on_update
        def _(_event) -> None:
            self.follow = follow.value

        @ghost.on_update
        def _(_event) -> None:
            for f in self.frames["ghost"]:
                f.visible = ghost.value

        @on_character.on_update
        def _(_event) -> None:
            with self._lock:
                live.ghost_place = "character" if on_character.value else "world"

        @predict.on_update
        def _(_event) -> None:
            with self._lock:
                live.predict = PREDICTION_FRAMES if predict.value else 0
            for f in self.frames.get("prediction", []):
                f.visible = predict.value

    # -- boxes (paper §5.1.7) ------------------------------------------------------------------
    def _boxes_gui(self) -> None:
        gui, live, boxes = self.server.gui, self.live, self.live.run.config.gym.boxes
        throw = gui.add_button(f"throw a box ({boxes.mass:g} kg)")
        clock = gui.add_checkbox(f"throw one every {boxes.every_s:g} s", initial_value=live.shard.boxes_on_clock)

        @throw.on_click
        def _(_event) -> None:
            self.throw_box()

        @clock.on_update
        def _(_event) -> None:
            live.shard.boxes_on_clock = clock.value

    def throw_box(self) -> None:
        """Throw the next box at the character (as the gym does) before its next step."""
        with self._lock:
            self.live.throw_box()

    # -- steering (a SteeredCharacter: the motion-matching controller) --------------------------
    def _steering_gui(self) -> None:
        """Buttons and keys that point the controller's stick, as seen from the camera: W A S D (shift
        runs), X stops. A press sets the stick until the next (viser's hotkeys see presses, not holds)."""
        gui = self.server.gui
        buttons = gui.add_button_group("steer (keys W A S D, shift runs, X stops)", STEER_MOVES)
        run = gui.add_checkbox("run", initial_value=False)

        @buttons.on_click
        def _(event) -> None:
            self.steer(event.target.value, run.value, event.client)

        for key, move in STEER_KEYS.items():
            for shift in (False, True) if move != "stop" else (False,):
                command = gui.add_command(f"{'run' if shift else 'walk'} {move}" if move != "stop" else "stop",
                                          hotkey=key, modifier="shift" if shift else None)
                command.on_trigger(lambda event, move=move, shift=shift: self.steer(move, shift, event.client))

    def steer(self, move: str, run: bool = False, client=None) -> None:
        """Point the stick ``move`` (one of ``STEER_MOVES``) as seen from ``client``'s camera (None: the
        follow camera's), walking or running."""
        if move not in STEER_MOVES:
            raise ValueError(f"unknown move {move!r}; known: {STEER_MOVES}")
        forward = np.array([-1.0, 1.0])  # the follow camera looks along (-1, 1)
        if client is not None:
            cam = client.camera
            seen = np.asarray(cam.look_at, dtype=float)[:2] - np.asarray(cam.position, dtype=float)[:2]
            if np.linalg.norm(seen) > 1e-6:
                forward = seen
        fx, fy = forward / np.linalg.norm(forward)
        direction = {"forward": (fx, fy), "back": (-fx, -fy), "left": (-fy, fx), "right": (fy, -fx),
                     "stop": (0.0, 0.0)}[move]
        with self._lock:
            self.live.steer(torch.tensor(direction, dtype=torch.float64), run)
        self.last_view = (float(fx), float(fy))  # the camera's forward on the ground that this move was seen from
        self.last_move = move

    # -- stepping ----------------------------------------------------------------------------
    def _show(self) -> None:
        """Send the current poses, the clock and (when following) the camera to every page."""
        live = self.live
        with self._lock:
            poses = {"sim": live.bodies(), "ghost": live.ghost()}
            predicted = live.predicted()
            if predicted is not None:
                poses["prediction"] = predicted
            text = (f"**{live.clips[live.clip]}**: up for {live.alive_s:5.1f} s, {live.falls} "
                    f"fall{'s' if live.falls != 1 else ''}; step {self.steps}, {self.steps_per_s:.0f} a second")
            if hasattr(live, "steer"):
                text += f"; heading {live.desired_heading:.0f} deg, {self.last_move}"
            boxes = live.boxes() if self.box_frames else None
        with self.server.atomic():
            for who, (pos, rot) in poses.items():
                for f, p, q in zip(self.frames[who], pos, rot, strict=True):
                    f.position, f.wxyz = p, q
            if boxes is not None:
                for f, p, q in zip(self.box_frames, *boxes, strict=True):
                    f.position, f.wxyz = p, q
            self.clock.content = text
        if self.follow:
            root = poses["sim"][0][0]
            for client in self.server.get_clients().values():
                cam = client.camera
                cam.look_at = (root[0], root[1], 0.9)
                cam.position = (root[0] + 2.5, root[1] - 2.5, 1.6)

    def step(self) -> None:
        """One control step of the character, then its poses on the pages."""
        with self._lock:
            self.live.step()
        self.steps += 1
        when, steps = self._rate
        now = time.monotonic()
        if now - when >= 1.0:
            self.steps_per_s = (self.steps - steps) / (now - when)
            self._rate = (now, self.steps)
        self._show()

    def run(self, seconds: float | None = None) -> None:
        """Step in real time (times the speed) until :meth:`stop`, Ctrl-C or ``seconds`` of wall-clock."""
        t_end = None if seconds is None else time.monotonic() + seconds
        next_t = time.monotonic()
        while not self._stop.is_set() and (t_end is None or time.monotonic() < t_end):
            if self.paused and not self._step_once:
                time.sleep(0.02)
                next_t = time.monotonic()
                continue
            self._step_once = False
            self.step()
            next_t += 1.0 / (self.live.fps * max(self.speed, 1e-3))
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.monotonic()  # behind: do not try to catch up

    def start(self) -> threading.Thread:
        """:meth:`run` on a daemon thread."""
        self._thread = threading.Thread(target=self.run, name="supertrack-view", daemon=True)
        self._thread.start()
        return self._thread

    def stop(self) -> None:
        """End the stepping (waiting for its thread, if :meth:`start` made one), then the server."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.server.stop()
