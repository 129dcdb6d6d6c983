"""MJCF models of the houses: a standalone model per house and the fixed-slot template shared by all.

The template holds one world geom per slot of `scene_types.slot_types(cfg)` (geom i = slot i of every
Scene), followed by the agent: a planar body (slide x, slide y, hinge yaw) with a vertical capsule
collider and velocity actuators. A scene is put into the template by overwriting the jax-array model
fields (`scene_model_arrays`); those fields may carry a batch axis (`batched_mjx_model`), so one compiled
program steps B houses.

Collision layout: every world geom has contype 0 / conaffinity 1 and the agent capsule contype 1 /
conaffinity 0, so the agent collides with walls and furniture while the static geoms (all on the world
body) are never paired with each other. Floors and ceilings never touch the capsule because it spans
z in [clearance_height, height] (thin things such as rugs are walked over). In the template a slot's
class is not static, so floors/ceilings stay collidable there but are kept out of the collision work by
the broad phase (`envs_mjx.env.NavEnv.collision_keys`); the standalone model gives them conaffinity 0.
Contacts are frictionless (condim 1), so the agent slides along walls.

Broad phase: MJX-JAX runs every candidate pair every step (capsule-box goes through the convex path,
hundreds of box slots). The custom numeric `max_geom_pairs` makes MJX keep only the K pairs with the
smallest `|xpos1 - xpos2| - rbound1 - rbound2` per collision function, which bounds the cost; the env
sets `geom_rbound` (used by MJX for nothing else) so that this key is a lower bound of each slot's
clearance to the agent.

Collider fixes: importing this module replaces two of mujoco-mjx 3.17's collision functions in its
dispatch table (`_patch_mjx_colliders`): capsule-box misses contacts beside vertical box edges and
capsule-ellipsoid (an SDF gradient descent) is off by up to decimetres; see the functions at the end. The
replacement capsule-ellipsoid collider is straight-line code (no loops), so it adds a few fused kernels per
mjx.step, not a launch per iteration.
"""
from __future__ import annotations

import numpy as np
import mujoco
from mujoco import mjx

from .config import AgentConfig, SceneConfig
from .scene_types import (CLASS_ID, GEOM_BOX, GEOM_CAPSULE, GEOM_ELLIPSOID, GEOM_SPHERE, SEMANTIC_CLASSES,
                          Scene, slot_types)

GEOM_NAMES = {GEOM_BOX: "box", GEOM_SPHERE: "sphere", GEOM_CAPSULE: "capsule", GEOM_ELLIPSOID: "ellipsoid"}
AGENT_BODY = "agent"
AGENT_GEOM = "agent_collider"
AGENT_CAMERA = "agent_camera"
# Unused slots are parked far below the house, tiny and fully transparent (mjx.ray skips alpha-0 geoms
# without a material), so they are neither seen nor touched.
PARK_POS = np.array([0.0, 0.0, -1000.0])
PARK_SIZE = 1e-3
# Model fields that `scene_model_arrays` fills per scene (all jax-array fields of mjx.Model).
SCENE_FIELDS = ("geom_pos", "geom_quat", "geom_size", "geom_rgba", "geom_rbound", "geom_aabb")


def _f(x) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.atleast_1d(x))


def _option_xml(agent: AgentConfig) -> str:
    # Planar joints: gravity has nothing to act on, so it is switched off. Semi-implicit Euler with
    # kv * dt / mass = 1 makes the velocity actuator dead-beat (qvel equals ctrl after one free substep);
    # implicitfast would also damp the contact impulses by (1 + kv * dt / mass) and soften the walls.
    return (f'<option timestep="{agent.timestep:.9g}" gravity="0 0 0" integrator="Euler" '
            f'cone="pyramidal" iterations="{agent.solver_iterations}" '
            f'ls_iterations="{agent.solver_iterations}"/>')


def _agent_xml(agent: AgentConfig) -> str:
    r = agent.radius
    z0, z1 = agent.clearance_height, agent.height
    if not (0.0 <= z0 and z0 + 2 * r < z1):
        raise ValueError(f"AgentConfig: need 0 <= clearance_height and clearance_height + 2*radius < height, "
                         f"got clearance_height={z0}, radius={r}, height={z1}")
    half = 0.5 * (z1 - z0) - r
    zc = 0.5 * (z0 + z1)
    mass = agent.mass
    # The capsule is symmetric about the yaw axis, so turning never collides.
    return f"""
    <body name="{AGENT_BODY}" pos="0 0 0">
      <joint name="agent_x" type="slide" axis="1 0 0"/>
      <joint name="agent_y" type="slide" axis="0 1 0"/>
      <joint name="agent_yaw" type="hinge" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="{mass:.9g}" diaginertia="{mass * r * r:.9g} {mass * r * r:.9g} {mass * r * r:.9g}"/>
      <geom name="{AGENT_GEOM}" type="capsule" pos="0 0 {zc:.9g}" size="{r:.9g} {half:.9g}" contype="1"
            conaffinity="0" condim="1" margin="{agent.collision_margin:.9g}" rgba="0.9 0.3 0.2 1"/>
      <camera name="{AGENT_CAMERA}" pos="0 0 {agent.camera_height:.9g}" xyaxes="0 -1 0 0 0 1" fovy="90"/>
    </body>"""


def _actuator_xml(agent: AgentConfig) -> str:
    # kv in units of the agent's mass (and yaw inertia): kv * dt / mass = velocity_gain.
    kv_lin = agent.velocity_gain * agent.mass / agent.timestep
    kv_yaw = agent.velocity_gain * agent.mass * agent.radius ** 2 / agent.timestep
    return f"""
  <actuator>
    <velocity name="vel_x" joint="agent_x" kv="{kv_lin:.9g}"/>
    <velocity name="vel_y" joint="agent_y" kv="{kv_lin:.9g}"/>
    <velocity name="vel_yaw" joint="agent_yaw" kv="{kv_yaw:.9g}"/>
  </actuator>"""


def _geom_xml(name: str, gtype: int, pos, quat, size, rgba, conaffinity: int = 1) -> str:
    n = {GEOM_BOX: 3, GEOM_SPHERE: 1, GEOM_CAPSULE: 2, GEOM_ELLIPSOID: 3}[int(gtype)]
    return (f'<geom name="{name}" type="{GEOM_NAMES[int(gtype)]}" pos="{_f(pos)}" quat="{_f(quat)}" '
            f'size="{_f(np.maximum(np.asarray(size)[:n], PARK_SIZE))}" rgba="{_f(rgba)}" contype="0" '
            f'conaffinity="{conaffinity}" condim="1"/>')


def _wrap(name: str, agent: AgentConfig, geoms: list[str], agent_xml: str, custom: str, extra: str = "") -> str:
    body = "\n    ".join(geoms)
    return f"""<mujoco model="{name}">
  <compiler angle="radian" autolimits="true"/>
  {_option_xml(agent)}
  <visual><headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/><global offwidth="640" offheight="480"/></visual>
  {custom}
  <default><geom solref="{2 * agent.timestep:.9g} 1"
                 solimp="{agent.contact_impedance:.9g} {agent.contact_impedance:.9g} 0.001"/></default>
  <asset><material name="default" rgba="1 1 1 1"/></asset>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 10" dir="-0.3 -0.5 -1"/>
    {body}
    {agent_xml}
  </worldbody>
  {_actuator_xml(agent)}
  {extra}
</mujoco>"""


def template_xml(cfg: SceneConfig, agent: AgentConfig) -> str:
    """MJCF text of the template model (see `template_model`)."""
    geoms = [_geom_xml(f"slot{i}", t, PARK_POS, (1, 0, 0, 0), (PARK_SIZE,) * 3, (0.5, 0.5, 0.5, 0.0))
             for i, t in enumerate(slot_types(cfg))]
    agent_xml = _agent_xml(agent)
    custom = f'<custom><numeric name="max_geom_pairs" data="{agent.max_contact_geoms}"/></custom>'
    return _wrap("p3nav_template", agent, geoms, agent_xml, custom)


def template_model(cfg: SceneConfig, agent: AgentConfig | None = None) -> mujoco.MjModel:
    """The fixed-slot template: geom i is slot i of every Scene (all parked), then the agent capsule.

    Joints qpos = (x, y, yaw); actuators ctrl = velocity set-points (vx, vy world frame, yaw rate).
    """
    agent = agent or AgentConfig()
    m = mujoco.MjModel.from_xml_string(template_xml(cfg, agent))
    _check_template(m, cfg)
    return m


def _check_template(m: mujoco.MjModel, cfg: SceneConfig):
    types = slot_types(cfg)
    if not np.array_equal(m.geom_type[: len(types)], types):
        raise ValueError("template geom types do not follow slot_types(cfg)")


def agent_ids(m) -> dict[str, int]:
    """Ids of the agent body, collider geom and camera in a template or standalone model (MjModel/mjx)."""
    if isinstance(m, mujoco.MjModel):
        name2id = lambda t, n: mujoco.mj_name2id(m, t, n)
    else:
        name2id = lambda t, n: mjx.name2id(m, t, n)
    return dict(body=name2id(mujoco.mjtObj.mjOBJ_BODY, AGENT_BODY),
                geom=name2id(mujoco.mjtObj.mjOBJ_GEOM, AGENT_GEOM),
                camera=name2id(mujoco.mjtObj.mjOBJ_CAMERA, AGENT_CAMERA))


def _check_scene(scene: Scene):
    g = len(slot_types(scene.cfg))
    for name, shape in (("geom_type", (g,)), ("geom_pos", (g, 3)), ("geom_quat", (g, 4)), ("geom_size", (g, 3)),
                        ("geom_rgba", (g, 4)), ("geom_mask", (g,))):
        a = np.asarray(getattr(scene, name))
        if a.shape != shape:
            raise ValueError(f"Scene.{name}: expected shape {shape} (slot layout of scene.cfg), got {a.shape}")
    if not np.array_equal(np.asarray(scene.geom_type), slot_types(scene.cfg)):
        raise ValueError("Scene.geom_type: must equal slot_types(scene.cfg) (fixed slot layout)")


def scene_xml(scene: Scene, agent: AgentConfig | None = None, start_pose=None) -> str:
    """MJCF text of the standalone model of one house (see `scene_to_mjmodel`); write it to a file and
    open it with `python -m mujoco.viewer --mjcf=house.xml` (keyframe "start" holds the start pose)."""
    agent = agent or AgentConfig()
    _check_scene(scene)
    no_touch = {CLASS_ID["floor"], CLASS_ID["ceiling"]}
    geoms = []
    for i in np.flatnonzero(scene.geom_mask):
        cls = int(scene.geom_class[i])
        cname = SEMANTIC_CLASSES[cls].replace(" ", "_") if 0 <= cls < len(SEMANTIC_CLASSES) else "unknown"
        rgba = np.asarray(scene.geom_rgba[i], float).copy()
        rgba[3] = 1.0 if rgba[3] <= 0 else rgba[3]
        geoms.append(_geom_xml(f"s{i}_{cname}", scene.geom_type[i], scene.geom_pos[i], scene.geom_quat[i],
                               scene.geom_size[i], rgba, 0 if cls in no_touch else 1))
    if start_pose is None:
        if scene.rooms:
            x0, y0, x1, y1 = scene.rooms[0].rect
            start_pose = (0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0)
        else:
            start_pose = (0.0, 0.0, 0.0)
    key = f'<keyframe><key name="start" qpos="{_f(start_pose)}"/></keyframe>'
    return _wrap(f"house_{scene.seed}", agent, geoms, _agent_xml(agent), "", key)


def scene_to_mjmodel(scene: Scene, agent: AgentConfig | None = None, start_pose=None) -> mujoco.MjModel:
    """**contract** A standalone MuJoCo model of one house, which opens in MuJoCo's viewer: every used slot
    as a world geom named `s{slot}_{class}` (contype 0; conaffinity 1, floors and ceilings 0, so only the
    agent touches them), a material, the agent body (slide x, slide y, hinge yaw; capsule collider of
    agent.radius; camera at camera_height) with velocity actuators, and the agent at `start_pose`
    (x, y, yaw; default: centre of the first room) as qpos0 and keyframe "start"."""
    m = mujoco.MjModel.from_xml_string(scene_xml(scene, agent, start_pose))
    m.qpos0[:] = m.key_qpos[0]
    return m


def _local_aabb(gtype: int, size: np.ndarray) -> np.ndarray:
    """(6,) MuJoCo's geom_aabb: centre (0, 0, 0) and half-extents in the geom frame."""
    s = size
    if gtype == GEOM_BOX or gtype == GEOM_ELLIPSOID:
        half = s[:3]
    elif gtype == GEOM_SPHERE:
        half = np.full(3, s[0])
    elif gtype == GEOM_CAPSULE:
        half = np.array([s[0], s[0], s[0] + s[1]])
    else:
        raise ValueError(f"geom type {gtype}: expected one of box, sphere, capsule, ellipsoid")
    return np.concatenate([np.zeros(3), half])


def _rbound(gtype: int, size: np.ndarray) -> float:
    if gtype == GEOM_BOX:
        return float(np.linalg.norm(size[:3]))
    if gtype == GEOM_SPHERE:
        return float(size[0])
    if gtype == GEOM_CAPSULE:
        return float(size[0] + size[1])
    return float(np.max(size[:3]))


def scene_model_arrays(scene: Scene, template: mujoco.MjModel) -> dict[str, np.ndarray]:
    """Values of the jax-array model fields in SCENE_FIELDS for `scene` put into `template`.

    Rows past the slots (the agent) keep the template's values. Unused slots are parked (PARK_POS, tiny,
    alpha 0). float32 arrays: geom_pos (ngeom, 3), geom_quat (ngeom, 4) (w, x, y, z) unit,
    geom_size (ngeom, 3), geom_rgba (ngeom, 4), geom_rbound (ngeom,), geom_aabb (ngeom, 6).
    """
    _check_scene(scene)
    g = len(scene.geom_type)
    if template.ngeom < g or not np.array_equal(template.geom_type[:g], scene.geom_type):
        raise ValueError("template: its first geoms must follow the scene's slot layout (template_model(scene.cfg))")
    out = {k: np.array(getattr(template, k), np.float64) for k in SCENE_FIELDS}
    mask = np.asarray(scene.geom_mask, bool)
    quat = np.asarray(scene.geom_quat, np.float64)
    norm = np.linalg.norm(quat, axis=1, keepdims=True)
    quat = np.where(norm > 0, quat / np.where(norm > 0, norm, 1), np.array([1.0, 0, 0, 0]))
    size = np.maximum(np.asarray(scene.geom_size, np.float64), 0.0)
    for i in range(g):
        t = int(scene.geom_type[i])
        if mask[i]:
            s = _fill_size(t, size[i])
            out["geom_pos"][i] = scene.geom_pos[i]
            out["geom_quat"][i] = quat[i]
            out["geom_size"][i] = s
            rgba = np.asarray(scene.geom_rgba[i], np.float64)
            out["geom_rgba"][i] = rgba
        else:
            s = _fill_size(t, np.full(3, PARK_SIZE))
            out["geom_pos"][i] = PARK_POS
            out["geom_quat"][i] = (1, 0, 0, 0)
            out["geom_size"][i] = s
            out["geom_rgba"][i] = (0.5, 0.5, 0.5, 0.0)
        out["geom_rbound"][i] = _rbound(t, s)
        out["geom_aabb"][i] = _local_aabb(t, s)
    return {k: v.astype(np.float32) for k, v in out.items()}


def _fill_size(gtype: int, size: np.ndarray) -> np.ndarray:
    """MuJoCo's stored size: unused components are 0 (sphere: r,0,0; capsule: r,h,0)."""
    s = np.array(size[:3], np.float64)
    s = np.maximum(s, PARK_SIZE)
    if gtype == GEOM_SPHERE:
        s[1:] = 0.0
    elif gtype == GEOM_CAPSULE:
        s[2] = 0.0
    return s


def world_aabbs(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """(ngeom, 2, 3) world-frame axis-aligned bounds (lo, hi) of every geom of static world geoms."""
    pos, quat, aabb = arrays["geom_pos"].astype(np.float64), arrays["geom_quat"].astype(np.float64), arrays["geom_aabb"]
    out = np.zeros((len(pos), 2, 3))
    for i in range(len(pos)):
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, quat[i])
        half = np.abs(mat.reshape(3, 3)) @ aabb[i, 3:].astype(np.float64)
        out[i, 0], out[i, 1] = pos[i] - half, pos[i] + half
    return out.astype(np.float32)


def put_scene(mx: mjx.Model, arrays: dict) -> mjx.Model:
    """The mjx.Model `mx` with the per-scene fields replaced by `arrays` (any leading batch axes)."""
    return mx.replace(**{k: arrays[k] for k in SCENE_FIELDS})


def batched_mjx_model(mx_template: mjx.Model, arrays_batch: dict):
    """(mx_batched, in_axes): `mx_template` with the SCENE_FIELDS taken from `arrays_batch` (each with a
    leading batch axis B) and the matching `in_axes` pytree for `jax.vmap` (0 on those fields, None
    elsewhere)."""
    import jax
    sizes = {k: np.shape(arrays_batch[k])[0] for k in SCENE_FIELDS}
    if len(set(sizes.values())) != 1:
        raise ValueError(f"arrays_batch: all fields need the same leading batch size, got {sizes}")
    mx_b = put_scene(mx_template, arrays_batch)
    in_axes = jax.tree_util.tree_map(lambda _: None, mx_template)
    in_axes = in_axes.replace(**{k: 0 for k in SCENE_FIELDS})
    return mx_b, in_axes


# ------------------------------------------------------------------------------- MJX capsule-box fix
def _capsule_box_fixed(cap, convex):
    """mujoco-mjx 3.17's `collision_convex._capsule_convex` (Apache-2.0, DeepMind) with one change.

    Two changes, both for a capsule beside a vertical box edge (outside both adjacent faces' extents), where
    the original reports no contact at all and the agent walks into furniture corners (MuJoCo's C collider
    reports them): (1) the original picks the edge nearest to the capsule axis and only then checks that
    the capsule lies in that edge's Voronoi region; when the box's top or bottom lies within the capsule's
    height (all furniture), the horizontal edges meeting the vertical edge at the corner are equally near,
    argmin picks one of them and its Voronoi test fails. Here the nearest edge is chosen among those whose
    Voronoi test passes (falling back to the original choice when none does). (2) An edge contact whose
    direction is nearly parallel to the best face's normal was dropped in favour of a face contact even
    when there was none.
    """
    from mujoco.mjx._src import math as mmath
    from mujoco.mjx._src.collision_convex import _clip_edge_to_planes, _project_pt_onto_plane
    import jax
    from jax import numpy as jp

    faces = convex.face
    normals = convex.face_normal
    cap_pos = convex.mat.T @ (cap.pos - convex.pos)
    axis, length = cap.mat[:, 2], cap.size[1]
    axis = convex.mat.T @ axis
    seg = axis * length
    cap_pts = jp.array([cap_pos - seg, cap_pos + seg])

    @jax.vmap
    def get_support(face, normal):
        pts = cap_pts - normal * cap.size[0]
        sup = jax.vmap(lambda x: jp.dot(x - face[0], normal))(pts)
        return sup.min()

    support = get_support(faces, normals)
    has_support = jp.all(support < 0)
    best_idx = support.argmax()
    face = faces[best_idx]
    normal = normals[best_idx]
    edge_p0 = jp.roll(face, 1, axis=0)
    edge_p1 = face
    side_planes = jax.vmap(jp.cross, in_axes=[0, None])(edge_p1 - edge_p0, normal)
    cap_pts_clipped, mask = _clip_edge_to_planes(cap_pts[0], cap_pts[1], edge_p0, side_planes)
    cap_pts_clipped = cap_pts_clipped - normal * cap.size[0]
    face_pts = jax.vmap(_project_pt_onto_plane, in_axes=[0, None, None])(cap_pts_clipped, face[0], normal)
    pos = (cap_pts_clipped + face_pts) * 0.5
    contact_normal = -jp.stack([normal] * 2, 0)
    face_penetration = jp.where(mask & has_support, jp.dot(face_pts - cap_pts_clipped, normal), -1)

    def get_edge_axis(edge):
        edge_closest_pt, cap_closest_pt = mmath.closest_segment_to_segment_points(
            edge[0], edge[1], cap_pts[0], cap_pts[1])
        edge_dir = edge_closest_pt - cap_closest_pt
        degenerate_edge_dir = jp.sum(jp.square(edge_dir)) < 1e-6
        edge_axis, edge_dist = mmath.normalize_with_norm(edge_dir)
        return edge_dist, edge_axis, degenerate_edge_dir, edge_closest_pt, cap_closest_pt

    edge = jp.take(convex.vert, convex.edge, axis=0)
    edge_face_normal = convex.edge_face_normal
    res = jax.vmap(get_edge_axis)(edge.reshape(-1, 2, 3))
    # the fix: prefer edges whose Voronoi region holds the capsule
    front_all = jax.vmap(lambda efn, ax: (efn @ ax < 0).all())(edge_face_normal, res[1]) & ~res[2]
    e_idx = jp.where(front_all, jp.abs(res[0]), jp.abs(res[0]) + 1e6).argmin()
    edge_dist, edge_axis, degenerate_edge_dir, edge_closest_pt, cap_closest_pt = jax.tree_util.tree_map(
        lambda x, i=e_idx: jp.take(x, i, axis=0), res)

    edge_face_normals = edge_face_normal[e_idx]
    edge_voronoi_front = ((edge_face_normals @ edge_axis) < 0).all()
    shallow = ~degenerate_edge_dir & edge_voronoi_front
    edge_penetration = jp.where(shallow, cap.size[0] - edge_dist, -1)
    edge_pos = (edge_closest_pt + (cap_closest_pt + edge_axis * cap.size[0])) * 0.5
    edge_dir_parallel_to_face = (jp.abs(edge_axis.dot(normal)) > 0.99) & ~degenerate_edge_dir
    min_face_penetration = face_penetration.min()
    # second change: an edge direction parallel to the face normal defers to the face contact only
    # if there is one (the capsule axis may lie beside the face, where clipping leaves no face points)
    has_face_contact = jp.any(face_penetration > 0)
    has_edge_contact = ((edge_penetration > 0)
                        & jp.where(min_face_penetration > 0, edge_penetration < min_face_penetration, True)
                        & ~(edge_dir_parallel_to_face & has_face_contact) & edge_voronoi_front)
    pos = jp.where(has_edge_contact, pos.at[0].set(edge_pos), pos)
    n = jp.where(has_edge_contact, contact_normal.at[0].set(edge_axis), contact_normal)
    pos = convex.pos + pos @ convex.mat.T
    n = n @ convex.mat.T
    dist = -jp.where(has_edge_contact, jp.array([edge_penetration, -1]), face_penetration)
    return dist, pos, n


def _capsule_ellipsoid_fixed(cap, ell):
    """Replacement for mujoco-mjx's SDF capsule-ellipsoid collider (10 gradient steps on an approximate
    ellipsoid SDF from the midpoint of the centres, off by up to tens of centimetres for an upright agent
    capsule beside a plant). The nearest point pair of the capsule's axis segment and the ellipsoid in straight-
    line code (`primitive_distance.segment_ellipsoid`: exact start for segments along a principal axis, a few
    unrolled bisection / secant steps for any other). Returns (dist, pos, normal) like MJX's colliders:
    dist = signed distance - radius, pos the midpoint of the two surface points, normal from the capsule
    towards the ellipsoid (world frame)."""
    from jax import numpy as jp
    from .primitive_distance import segment_ellipsoid
    rel = ell.mat.T
    a = rel @ (cap.pos - cap.mat[:, 2] * cap.size[1] - ell.pos)
    b = rel @ (cap.pos + cap.mat[:, 2] * cap.size[1] - ell.pos)
    s, x, sd = segment_ellipsoid(a, b, ell.size)
    outward = x / (ell.size * ell.size)
    outward = outward / jp.maximum(jp.linalg.norm(outward), 1e-12)
    n = -outward                                      # from the capsule's axis point towards the ellipsoid
    pos = 0.5 * (x + s + n * cap.size[0])
    return sd - cap.size[0], ell.mat @ pos + ell.pos, ell.mat @ n


def _patch_mjx_colliders():
    """Route MJX's capsule-box (and capsule-mesh) pairs through `_capsule_box_fixed` and capsule-ellipsoid
    pairs through `_capsule_ellipsoid_fixed` (idempotent; affects every MJX model in the process, only
    for the better)."""
    import jax
    from mujoco.mjx._src import collision_convex, collision_driver, collision_sdf
    from mujoco.mjx._src import math as mmath
    from mujoco.mjx._src.types import GeomType

    table = collision_driver._COLLISION_FUNC
    if getattr(table[(GeomType.CAPSULE, GeomType.BOX)], "_p3nav_fixed", False):
        return

    @collision_convex.collider(ncon=2)
    def capsule_convex_fixed(cap, convex):
        dist, pos, n = _capsule_box_fixed(cap, convex)
        return dist, pos, jax.vmap(mmath.make_frame)(n)

    @collision_sdf.collider(ncon=1)
    def capsule_ellipsoid_fixed(cap, ell):
        dist, pos, n = _capsule_ellipsoid_fixed(cap, ell)
        return dist, pos, mmath.make_frame(n)

    capsule_convex_fixed._p3nav_fixed = True
    capsule_ellipsoid_fixed._p3nav_fixed = True
    table[(GeomType.CAPSULE, GeomType.BOX)] = capsule_convex_fixed
    table[(GeomType.CAPSULE, GeomType.MESH)] = capsule_convex_fixed
    table[(GeomType.CAPSULE, GeomType.ELLIPSOID)] = capsule_ellipsoid_fixed


_patch_mjx_colliders()
