"""MJCF and MuJoCo model building for the mazes: the point and ant robot bodies (and their
physical constants), the walls, the tracking camera, the position-coloured floor texture and the
fast visual settings; plus :func:`refresh_render_kinematics`, what rendering needs after a step.

See :mod:`vision_mscp.envs.mujoco_maze` for how the scene looks and is used.
"""

from __future__ import annotations

import numpy as np

from vision_mscp.envs.gl_backend import ensure_gl_backend
from vision_mscp.envs.maze_layouts import MazeLayout
from vision_mscp.errors import UserError

ensure_gl_backend()

import mujoco  # noqa: E402  (imported after MUJOCO_GL is chosen)

WALL_HEIGHT = 2.0  # OGBench: maze_height 0.5 * unit
FLOOR_TEXELS_PER_CELL = 16
# Fast visuals: no multisampling, no shadow map, coarser sphere/capsule meshes (MuJoCo's defaults are
# offsamples 4, shadowsize 4096, numslices 28, numstacks 16), an offscreen buffer of the frame size.
FAST_NUMSLICES, FAST_NUMSTACKS = 12, 8

CAMERA_NAME = "track"
# Camera offset from the agent (behind and above); its optical axis (0, 1, -2) passes through the
# agent's centre of mass, which therefore sits at the image centre. (OGBench's "back" camera.)
_CAMERA_XML = f'<camera name="{CAMERA_NAME}" mode="trackcom" pos="0 -2.5 5" xyaxes="1 0 0 0 2 1"/>'

# Point robot.
POINT_RADIUS = 0.5
POINT_MASS = 1.0
POINT_DAMPING = 4.0
POINT_GEAR = 10.0  # terminal speed gear / damping = 2.5 units/s, i.e. 0.25 units per env step
POINT_TIMESTEP, POINT_FRAME_SKIP = 0.01, 10

# Ant robot (gymnasium/dm_control ant proportions; OGBench's 10 Hz control).
ANT_TIMESTEP, ANT_FRAME_SKIP = 0.02, 5
ANT_TORSO_HEIGHT = 0.75
ANT_STANDING_ANKLE = 1.0  # rad; every ankle's range is [30, 70] degrees, leg pointing down
ANT_LEG_DIRECTIONS = ((1, 1), (-1, 1), (-1, -1), (1, -1))  # front-left, front-right, back-right, back-left


def _point_body_xml() -> tuple[str, str]:
    # The point's contacts are frictionless: its friction 0 outranks the walls' default 1 by its geom priority
    # (MuJoCo otherwise takes the larger friction of the two), so a push at an angle into a wall slides along it,
    # as OGBench's point does, instead of sticking where it touches.
    body = f"""
    <body name="agent" pos="0 0 {POINT_RADIUS}">
      {_CAMERA_XML}
      <joint name="slide_x" type="slide" axis="1 0 0" damping="{POINT_DAMPING}" limited="false"/>
      <joint name="slide_y" type="slide" axis="0 1 0" damping="{POINT_DAMPING}" limited="false"/>
      <geom name="agent_geom" type="sphere" size="{POINT_RADIUS}" mass="{POINT_MASS}"
            rgba=".95 .45 .1 1" contype="1" conaffinity="1" condim="3" friction="0 0 0" priority="1"/>
    </body>"""
    actuators = f"""
    <motor name="force_x" joint="slide_x" gear="{POINT_GEAR}" ctrlrange="-1 1" ctrllimited="true"/>
    <motor name="force_y" joint="slide_y" gear="{POINT_GEAR}" ctrlrange="-1 1" ctrllimited="true"/>"""
    return body, actuators


def _ant_body_xml() -> tuple[str, str]:
    """A gymnasium-style ant: sphere torso, four legs of hip (yaw) and ankle (lift) hinges.

    The four legs are identical up to a rotation of 90 degrees about z: every ankle axis is the leg
    direction turned by +90 degrees, so a positive ankle angle points the foot down.
    """
    legs = []
    actuators = []
    for k, (dx, dy) in enumerate(ANT_LEG_DIRECTIONS, start=1):
        hip = (0.2 * dx, 0.2 * dy)
        foot = (0.4 * dx, 0.4 * dy)
        # One white leg breaks the ant's symmetry in pixels (as OGBench does).
        material = ' material="ant_white"' if k == 1 else ""
        legs.append(f"""
      <body name="leg_{k}" pos="0 0 0">
        <geom name="hip_geom_{k}" type="capsule" size="0.08" fromto="0 0 0 {hip[0]} {hip[1]} 0"{material}/>
        <body name="thigh_{k}" pos="{hip[0]} {hip[1]} 0">
          <joint name="hip_{k}" type="hinge" axis="0 0 1" range="-30 30"/>
          <geom name="thigh_geom_{k}" type="capsule" size="0.08" fromto="0 0 0 {hip[0]} {hip[1]} 0"{material}/>
          <body name="shin_{k}" pos="{hip[0]} {hip[1]} 0">
            <joint name="ankle_{k}" type="hinge" axis="{-dy} {dx} 0" range="30 70"/>
            <geom name="shin_geom_{k}" type="capsule" size="0.08" fromto="0 0 0 {foot[0]} {foot[1]} 0"{material}/>
          </body>
        </body>
      </body>""")
        actuators.append(
            f'<motor name="hip_{k}" joint="hip_{k}" gear="30" ctrlrange="-1 1" ctrllimited="true"/>'
        )
        actuators.append(
            f'<motor name="ankle_{k}" joint="ankle_{k}" gear="30" ctrlrange="-1 1" ctrllimited="true"/>'
        )
    body = f"""
    <body name="agent" pos="0 0 {ANT_TORSO_HEIGHT}">
      {_CAMERA_XML}
      <freejoint name="root"/>
      <geom name="torso_geom" type="sphere" size="0.25"/>
      {"".join(legs)}
    </body>"""
    return body, "\n    ".join(actuators)


def build_maze_mjcf(robot: str, layout: MazeLayout, frame_size: int = 64, fast_visuals: bool = True) -> str:
    """MJCF text of a maze with the given robot.

    ``fast_visuals=True`` sets ``offsamples=0``, ``shadowsize=0``, coarser sphere and capsule meshes,
    a frame-sized offscreen buffer and non-shadow-casting lights; ``False`` keeps MuJoCo's default
    visual settings (the render benchmark's baseline). The floor plane's third size (its render grid
    spacing) is one cell: MuJoCo's finer default-style grids cost most of the frame time at 64x64.
    """
    if robot == "point":
        body, actuators = _point_body_xml()
        option = f'<option timestep="{POINT_TIMESTEP}" integrator="implicitfast"/>'
        defaults = '<default><geom contype="1" conaffinity="1"/></default>'
        floor_collision = 'contype="0" conaffinity="0"'  # the ball floats at its radius: walls only
    elif robot == "ant":
        body, actuators = _ant_body_xml()
        option = f'<option timestep="{ANT_TIMESTEP}" integrator="RK4"/>'
        defaults = """<default>
      <joint limited="true" armature="1" damping="1"/>
      <geom condim="3" contype="1" conaffinity="0" margin="0.01" friction="1 0.5 0.5" solref=".02 1"
            solimp=".8 .8 .01" density="5.0" material="ant"/>
    </default>"""
        floor_collision = 'contype="1" conaffinity="1"'
    else:
        raise UserError(f"maze robot {robot!r}: unknown; use 'point' or 'ant'")

    low, high = layout.bounds_xy()
    centre, half = (low + high) / 2, (high - low) / 2
    rows, cols = layout.shape
    walls = []
    for i, j in zip(*np.nonzero(layout.grid == 1), strict=True):
        x, y = layout.cell_to_xy((int(i), int(j)))
        walls.append(
            f'<geom name="wall_{i}_{j}" type="box" pos="{x} {y} {WALL_HEIGHT / 2}" '
            f'size="{layout.unit / 2} {layout.unit / 2} {WALL_HEIGHT / 2}" material="wall" '
            'contype="1" conaffinity="1"/>'
        )
    if fast_visuals:
        quality = f'<quality offsamples="0" shadowsize="0" numslices="{FAST_NUMSLICES}" numstacks="{FAST_NUMSTACKS}"/>'
        offscreen = f'<global offwidth="{frame_size}" offheight="{frame_size}"/>'
        shadow = 'castshadow="false"'
    else:
        quality = offscreen = shadow = ""
    return f"""<mujoco model="{robot}_maze">
  <compiler angle="degree" inertiafromgeom="true"/>
  {option}
  <visual>
    {quality}
    {offscreen}
    <headlight ambient=".35 .35 .35" diffuse=".45 .45 .45" specular="0 0 0"/>
  </visual>
  {defaults}
  <asset>
    <texture name="floor_tex" type="2d" builtin="flat" rgb1=".5 .5 .5"
             width="{cols * FLOOR_TEXELS_PER_CELL}" height="{rows * FLOOR_TEXELS_PER_CELL}"/>
    <material name="floor" texture="floor_tex" texrepeat="1 1" texuniform="false"/>
    <material name="wall" rgba=".6 .6 .6 1"/>
    <material name="ant" rgba=".7 .5 .3 1"/>
    <material name="ant_white" rgba=".9 .9 .9 1"/>
  </asset>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 10" dir="0.2 0.3 -1" diffuse=".5 .5 .5" specular="0 0 0" {shadow}/>
    <geom name="floor" type="plane" pos="{centre[0]} {centre[1]} 0" size="{half[0]} {half[1]} {layout.unit}"
          material="floor" {floor_collision}/>
    {"".join(walls)}
    {body}
  </worldbody>
  <actuator>
    {actuators}
  </actuator>
</mujoco>
"""


def floor_texture_rgb(layout: MazeLayout, texels_per_cell: int = FLOOR_TEXELS_PER_CELL) -> np.ndarray:
    """The floor texture, (rows * n, cols * n, 3) uint8, row 0 at the smallest y.

    Red rises with x and green with y (0..192, as OGBench's visual mazes); blue alternates
    between two levels from cell to cell.
    """
    rows, cols = layout.shape
    height, width = rows * texels_per_cell, cols * texels_per_cell
    u = (np.arange(width) + 0.5) / width  # along x
    v = (np.arange(height) + 0.5) / height  # along y
    red = np.broadcast_to((u * 192)[None, :], (height, width))
    green = np.broadcast_to((v * 192)[:, None], (height, width))
    cell_parity = (
        np.arange(height)[:, None] // texels_per_cell + np.arange(width)[None, :] // texels_per_cell
    ) % 2
    blue = np.where(cell_parity == 0, 96, 160)
    return np.stack([red, green, blue], axis=-1).astype(np.uint8)


def build_maze_model(
    robot: str, layout: MazeLayout, frame_size: int = 64, fast_visuals: bool = True
) -> mujoco.MjModel:
    """Compile the maze MJCF and write the position-coloured floor texture into the model."""
    model = mujoco.MjModel.from_xml_string(build_maze_mjcf(robot, layout, frame_size, fast_visuals))
    tex_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, "floor_tex")
    height, width = int(model.tex_height[tex_id]), int(model.tex_width[tex_id])
    nchannel = int(model.tex_nchannel[tex_id])
    adr = int(model.tex_adr[tex_id])
    rgb = floor_texture_rgb(layout)
    # MuJoCo maps texture row 0 to the plane's +y edge, so flip rows to put row 0 (small y) at -y.
    texels = np.ascontiguousarray(rgb[::-1])
    if nchannel == 4:
        texels = np.concatenate([texels, np.full((height, width, 1), 255, np.uint8)], axis=-1)
    model.tex_data[adr : adr + height * width * nchannel] = texels.reshape(-1)
    return model


def refresh_render_kinematics(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Compute what rendering reads (body/geom poses, subtree centres of mass, camera poses) for
    the current ``qpos``; ``mj_step`` leaves these one substep behind."""
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    mujoco.mj_camlight(model, data)
