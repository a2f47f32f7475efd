"""Builds the one MjModel every env shares: tabletop + UR5 + `MAX_OBJECTS` object slots (MjSpec).

Each object slot i is a free body `obj{i}` carrying
* `MAX_BOXES` collision boxes `obj{i}_col{k}` (group 3, never drawn): their size/pos/quat come per
  env from `shapes.box_table()` scaled to `Layout.size`; unused ones are parked far above the scene
  (a distinct height per (slot, box) so parked boxes never touch each other) with a tiny size.
* `MAX_BOXES` visual boxes `obj{i}_vbox{k}` (contype 0, group 1) for objects whose geometry follows
  the sampled size (blocks, container, line): same table, per-env size.
* one visual mesh geom `obj{i}_mesh{v}` per entry of `MESH_VARIANTS` (object type, height scale),
  sharing mesh assets across slots. An env shows at most one of them per slot.
Per env, geoms are shown or hidden by data only (geom_rgba alpha 0 + parked geom_pos); textures are
materials (one per image texture) chosen with geom_matid, colours go into geom_rgba. For its ray
cast only, WarpRenderer turns hidden visual geoms into point boxes at their body
(`render.collapse_hidden`, docs/design.md 5d); simulated parking is unchanged.

`build()` returns the compiled model and a `SceneIndex` of static numpy ids (cached per process).
"""
from __future__ import annotations

import dataclasses
import functools
import os
import warnings

import mujoco
import numpy as np

from vimajax import layout as L
from vimajax.assets import encyclopedia as E

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENE_XML = os.path.join(ROOT, "mjcf", "scene.xml")
ARM_XML = os.path.join(ROOT, "mjcf", "ur5e.xml")

MAX_BOXES = 5
TEXTURE_SIZE = 64  # image textures are TEXTURE_SIZE^2 RGB
PARK_Z = 50.0  # parked (hidden) geoms sit PARK_Z + 1 m * (slot * n + k) above their body
KIT_HEIGHT_SCALES = (1.0, 0.35, 2.35)  # task 06/08 heights: s_short ~ U(.3,.4), s_tall = +2
BOX_VISUAL_KINDS = ("box", "container", "line")  # objects drawn with their (per-env) boxes

# Contact bits. The arm file gives its two tips contype = conaffinity = 2.
BIT_OBJECT, BIT_EE, BIT_GROUND = 1, 2, 4
GROUP_STATIC, GROUP_OBJECT, GROUP_COLLISION, GROUP_ROBOT = 0, 1, 3, 4


def _mesh_variants() -> tuple[tuple[int, float], ...]:
  out = []
  for t, o in enumerate(E.OBJECTS):
    if o.kind in BOX_VISUAL_KINDS:
      continue
    for h in (KIT_HEIGHT_SCALES if o.kind == "kit" else (1.0,)):
      out.append((t, h))
  return tuple(out)


MESH_VARIANTS = _mesh_variants()


@dataclasses.dataclass(frozen=True)
class SceneIndex:
  """Static ids of the compiled model (numpy; shapes with S = MAX_OBJECTS, B = MAX_BOXES)."""
  num_slots: int
  slot_body: np.ndarray  # int [S]
  slot_qpos: np.ndarray  # int [S, 7] qpos addresses of each slot's free joint
  slot_dof: np.ndarray  # int [S, 6]
  col_geom: np.ndarray  # int [S, B]
  vbox_geom: np.ndarray  # int [S, B]
  mesh_geom: np.ndarray  # int [S, V]
  park_pos: np.ndarray  # float [ngeom, 3] body-frame position of a parked geom (0 if unused)
  variant_type: np.ndarray  # int [V]
  variant_height: np.ndarray  # float [V] full height of each mesh variant
  box_table: np.ndarray  # float [n_types, B, 10] (pos, quat wxyz, half size) at `extent`
  vis_box_table: np.ndarray  # float [n_types, B, 10] visual boxes (box-drawn kinds; line: 1 box)
  type_extent: np.ndarray  # float [n_types, 3]
  type_mass: np.ndarray  # float [n_types]
  type_friction: np.ndarray  # float [n_types]
  type_collides: np.ndarray  # bool [n_types]
  type_box_visual: np.ndarray  # bool [n_types]
  texture_matid: np.ndarray  # int [n_textures] material id, -1 for plain colours
  texture_rgba: np.ndarray  # float [n_textures, 4] (white for image textures)
  weld_eq: np.ndarray  # int [S] weld (suction body -> slot body), inactive by default
  geom_seg: np.ndarray  # uint8 [ngeom] segmentation id of each geom (255: never drawn)
  has_arm: bool
  arm_qpos: np.ndarray  # int [6]
  arm_dof: np.ndarray  # int [6]
  home_qpos: np.ndarray  # float [6]
  suction_body: int
  suction_tip_geom: int
  spatula_blade_geom: int
  ee_geoms: np.ndarray  # int [2] collision geom of (suction, spatula), indexed by Layout.ee
  tool_tip_site: int
  tool0_site: int
  plane_geom: int
  table_geom: int


HOME_QPOS = np.pi * np.array([-1.0, -0.5, 0.5, -0.5, -0.5, 0.0])


def _assets():
  """(box_table [n, B, 10], mesh(name, h) -> (verts, faces, uv), texture_image(name, size))."""
  from vimajax.assets import shapes, textures
  table = np.asarray(shapes.box_table(), np.float64)
  if table.shape[1] != MAX_BOXES:
    raise ValueError(f"shapes.box_table has {table.shape[1]} boxes per type, scene expects {MAX_BOXES}")

  def mesh(name, h):
    tm = shapes.visual_mesh(name, h)
    return np.asarray(tm.vertices), np.asarray(tm.faces), np.asarray(shapes.visual_uv(tm))
  return table, mesh, textures.texture_image


def _add_slot(spec, i, nvar, mesh_names, park):
  body = spec.worldbody.add_body(name=f"obj{i}", pos=[10.0 + i, 10.0, 1.0])
  body.add_freejoint(name=f"obj{i}_joint")
  # Inertia is a diagonal 1 kg m^2 for every object, as VIMA-Bench's URDFs (spec 3.3). Mass:
  # deviation from the spec's per-type masses (down to 1 g): World.env_fields floors it at 0.1 kg;
  # a 1 g body was kicked off the spatula's line in MJX pushes (issue 3). VIMA's success rules
  # do not depend on mass.
  body.mass, body.inertia, body.explicitinertial = 0.1, [1.0, 1.0, 1.0], True
  body.ipos, body.iquat = [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]  # MjSpec default is not 0
  names = []
  for k in range(MAX_BOXES):
    p = park(i, k, 0)
    g = body.add_geom(name=f"obj{i}_col{k}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[1e-3] * 3,
                      pos=p, contype=BIT_OBJECT, conaffinity=BIT_OBJECT | BIT_EE | BIT_GROUND,
                      condim=3, group=GROUP_COLLISION, rgba=[0, 0, 0, 0])
    g.friction = [1.0, 0.005, 0.0001]
    names.append(g.name)
  for k in range(MAX_BOXES):
    body.add_geom(name=f"obj{i}_vbox{k}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[1e-3] * 3,
                  pos=park(i, k, 1), contype=0, conaffinity=0, group=GROUP_OBJECT,
                  rgba=[1, 1, 1, 0])
  for v in range(nvar):
    body.add_geom(name=f"obj{i}_mesh{v}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh_names[v],
                  pos=park(i, v, 2), contype=0, conaffinity=0, group=GROUP_OBJECT,
                  rgba=[1, 1, 1, 0])
  return body


@functools.lru_cache(maxsize=4)
def build(num_slots: int = L.MAX_OBJECTS, with_arm: bool = True,
          max_contact_points: int = 64, max_geom_pairs: int = 48) -> tuple[mujoco.MjModel, SceneIndex]:
  """Compiles the shared model. Cached: call freely. Returns (m, SceneIndex)."""
  table, mesh_fn, image_fn = _assets()
  spec = mujoco.MjSpec.from_file(SCENE_XML)
  if with_arm:
    arm = mujoco.MjSpec.from_file(ARM_XML)
    frame = spec.worldbody.add_frame(pos=[0, 0, 0])
    frame.attach_body(arm.body("base"), "", "")
  spec.add_numeric(name="max_contact_points", data=[float(max_contact_points)])
  spec.add_numeric(name="max_geom_pairs", data=[float(max_geom_pairs)])

  # Image textures -> one material each; plain colours use geom_rgba with no material.
  tex_matid = np.full(len(E.TEXTURES), -1, np.int64)
  tex_rgba = np.ones((len(E.TEXTURES), 4))
  mat_names = {}
  for t, tex in enumerate(E.TEXTURES):
    if tex.kind == "image":
      img = np.ascontiguousarray(image_fn(tex.name, TEXTURE_SIZE), np.uint8)
      st = spec.add_texture(name=f"tex{t}", type=mujoco.mjtTexture.mjTEXTURE_2D,
                            width=img.shape[1], height=img.shape[0], nchannel=3)
      st.data = img.tobytes()
      mat = spec.add_material(name=f"mat{t}", specular=0.0, shininess=0.0, reflectance=0.0)
      mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"tex{t}"
      mat_names[t] = mat.name
    else:
      tex_rgba[t, :3] = tex.rgb

  mesh_names = []
  for v, (t, h) in enumerate(MESH_VARIANTS):
    verts, faces, uv = mesh_fn(E.OBJECTS[t].name, h)
    mname = f"mesh{v}"
    spec.add_mesh(name=mname, uservert=np.asarray(verts, np.float64).ravel().tolist(),
                  userface=np.asarray(faces, np.int64).ravel().tolist(),
                  usertexcoord=np.asarray(uv, np.float64).ravel().tolist(),
                  userfacetexcoord=np.asarray(faces, np.int64).ravel().tolist())
    mesh_names.append(mname)
  nvar = len(mesh_names)
  per_slot = 2 * MAX_BOXES + nvar

  def park(i, k, kind):
    j = i * per_slot + (0 if kind == 0 else MAX_BOXES if kind == 1 else 2 * MAX_BOXES) + k
    return [0.0, 0.0, PARK_Z + 1.0 * j]

  for i in range(num_slots):
    _add_slot(spec, i, nvar, mesh_names, park)
  if with_arm:
    for g in spec.geoms:
      if g.name not in ("plane", "table") and not g.name.startswith("obj"):
        g.group = GROUP_ROBOT
    for i in range(num_slots):
      spec.add_equality(type=mujoco.mjtEq.mjEQ_WELD, objtype=mujoco.mjtObj.mjOBJ_BODY,
                        name1="suction", name2=f"obj{i}", active=False, name=f"hold{i}")
    # The tip that a given env does not use is parked per env; start with both in place.
  with warnings.catch_warnings():  # "empty prefix" on attach: names stay as in ur5e.xml
    warnings.simplefilter("ignore")
    m = spec.compile()
  return m, _index(m, num_slots, nvar, per_slot, table, tex_matid, mat_names, tex_rgba, with_arm,
                   park)


def _vis_boxes(table):
  """Visual boxes of box-drawn kinds: the collision boxes, or one box of `extent` if none (line)."""
  vis = table.copy()
  for t, o in enumerate(E.OBJECTS):
    if o.kind in BOX_VISUAL_KINDS and not (table[t, :, 7:] > 0).any():
      vis[t] = 0.0
      vis[t, 0, 3] = 1.0
      vis[t, 0, 7:] = np.asarray(o.extent) / 2
  return vis


def _index(m, num_slots, nvar, per_slot, table, tex_matid, mat_names, tex_rgba, with_arm, park):
  gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
  bid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)
  sid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)
  S, B = num_slots, MAX_BOXES
  col = np.array([[gid(f"obj{i}_col{k}") for k in range(B)] for i in range(S)])
  vbox = np.array([[gid(f"obj{i}_vbox{k}") for k in range(B)] for i in range(S)])
  mesh = np.array([[gid(f"obj{i}_mesh{v}") for v in range(nvar)] for i in range(S)])
  slot_body = np.array([bid(f"obj{i}") for i in range(S)])
  jnt = m.body_jntadr[slot_body]
  slot_qpos = m.jnt_qposadr[jnt][:, None] + np.arange(7)
  slot_dof = m.jnt_dofadr[jnt][:, None] + np.arange(6)
  park_pos = np.zeros((m.ngeom, 3))
  for i in range(S):
    for k in range(B):
      park_pos[col[i, k]] = park(i, k, 0)
      park_pos[vbox[i, k]] = park(i, k, 1)
    for v in range(nvar):
      park_pos[mesh[i, v]] = park(i, v, 2)
  seg = np.full(m.ngeom, L.SEG_EMPTY, np.uint8)
  plane, tablegeom = gid("plane"), gid("table")
  seg[plane], seg[tablegeom] = L.SEG_PLANE, L.SEG_TABLE
  for i in range(S):
    seg[vbox[i]] = L.SEG_FIRST_OBJECT + i
    seg[mesh[i]] = L.SEG_FIRST_OBJECT + i
  for g in range(m.ngeom):
    if m.geom_group[g] == GROUP_ROBOT:
      seg[g] = L.SEG_ROBOT
  matid = tex_matid.copy()
  for t, name in mat_names.items():
    matid[t] = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, name)
  if with_arm:
    arm_j = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in
             ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")]
    arm_qpos, arm_dof = m.jnt_qposadr[arm_j], m.jnt_dofadr[arm_j]
    weld = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"hold{i}")
                     for i in range(S)])
    tip, blade = gid("suction_tip"), gid("spatula_blade")
    ids = dict(suction_body=bid("suction"), suction_tip_geom=tip, spatula_blade_geom=blade,
               tool_tip_site=sid("tool_tip"), tool0_site=sid("tool0"))
    # Park positions for the unused tip: 50 m along the tip body's +z (up when pointing down).
    park_pos[tip] = [0.0, 0.0, PARK_Z]
    park_pos[blade] = [0.0, 0.0, PARK_Z + 1.0]
  else:
    arm_qpos = arm_dof = np.zeros(0, np.int64)
    weld = np.full(S, -1)
    tip = blade = -1
    ids = dict(suction_body=-1, suction_tip_geom=-1, spatula_blade_geom=-1, tool_tip_site=-1,
               tool0_site=-1)
  return SceneIndex(
      num_slots=S, slot_body=slot_body, slot_qpos=slot_qpos, slot_dof=slot_dof, col_geom=col,
      vbox_geom=vbox, mesh_geom=mesh, park_pos=park_pos,
      variant_type=np.array([t for t, _ in MESH_VARIANTS]),
      variant_height=np.array([E.OBJECTS[t].extent[2] * h for t, h in MESH_VARIANTS]),
      box_table=table, vis_box_table=_vis_boxes(table), type_extent=np.array([o.extent for o in E.OBJECTS]),
      type_mass=np.array([o.mass for o in E.OBJECTS]),
      type_friction=np.array([o.friction for o in E.OBJECTS]),
      type_collides=np.array([o.collides for o in E.OBJECTS]),
      type_box_visual=np.array([o.kind in BOX_VISUAL_KINDS for o in E.OBJECTS]),
      texture_matid=matid, texture_rgba=tex_rgba, weld_eq=weld, geom_seg=seg, has_arm=with_arm,
      arm_qpos=np.asarray(arm_qpos), arm_dof=np.asarray(arm_dof), home_qpos=HOME_QPOS,
      ee_geoms=np.array([tip, blade]), plane_geom=plane, table_geom=tablegeom, **ids)
