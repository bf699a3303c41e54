"""Privileged geometry of a LIBERO scene: object poses with oriented boxes, and goal regions.

Boxes come from the objects' collision geoms (MuJoCo `geom_aabb`, in each geom's frame), gathered in the
object's root-body frame, so `half` (3,) is the extent along the object's own axes and the narrow horizontal
axis is the one a parallel gripper should close across.
"""

from __future__ import annotations

import numpy as np

_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)


def _subtree(m, root: int) -> list[int]:
    parents = np.asarray(m.body_parentid)
    keep = {root}
    for b in range(root + 1, m.nbody):  # MuJoCo orders bodies depth first: children follow parents
        if int(parents[b]) in keep:
            keep.add(b)
    return sorted(keep)


def _geom_corners(m, d, geoms: list[int]) -> np.ndarray:
    """World corners (8 * G, 3) of the geoms' local bounding boxes."""
    aabb = np.asarray(m.geom_aabb)[geoms]  # (G, 6): centre (3), half sizes (3) in the geom frame
    xpos = np.asarray(d.geom_xpos)[geoms]
    xmat = np.asarray(d.geom_xmat)[geoms].reshape(-1, 3, 3)
    local = aabb[:, None, :3] + _CORNERS[None] * aabb[:, None, 3:]  # (G, 8, 3)
    return (np.einsum("gij,gkj->gki", xmat, local) + xpos[:, None]).reshape(-1, 3)


def body_box(sim, body_name: str) -> dict:
    """{"pos", "rot" (3, 3), "center", "half" (body-frame box), "lo", "hi" (world AABB)} of a body subtree."""
    m, d = sim.model._model, sim.data._data
    import mujoco

    root = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body_name)
    if root < 0:
        raise KeyError(f"body {body_name!r} is not in the LIBERO scene")
    bodies = set(_subtree(m, root))
    geoms = [g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in bodies]
    coll = [g for g in geoms if m.geom_contype[g] or m.geom_conaffinity[g]]
    geoms = coll or geoms
    pos, rot = np.array(d.xpos[root]), np.array(d.xmat[root]).reshape(3, 3)
    if not geoms:
        return {"pos": pos, "rot": rot, "center": pos, "half": np.zeros(3), "lo": pos, "hi": pos}
    pts = _geom_corners(m, d, geoms)
    loc = (pts - pos) @ rot  # body frame
    lo_b, hi_b = loc.min(0), loc.max(0)
    centre = pos + rot @ ((lo_b + hi_b) / 2)
    return {
        "pos": pos,
        "rot": rot,
        "center": centre,
        "half": (hi_b - lo_b) / 2,
        "lo": pts.min(0),
        "hi": pts.max(0),
    }


def object_boxes(raw_env) -> dict[str, dict]:
    """Movable objects and fixtures of a LIBERO env by bddl name -> `body_box`."""
    out = {}
    for name, obj in {**raw_env.fixtures_dict, **raw_env.objects_dict}.items():
        try:
            out[name] = body_box(raw_env.sim, obj.root_body)
        except KeyError:
            continue
    return out


def region_boxes(raw_env) -> dict[str, dict]:
    """bddl regions (MuJoCo sites) -> {"pos" (3,), "size" (3,) half sizes, "parent": owner or None}."""
    m, d = raw_env.sim.model, raw_env.sim.data
    out = {}
    for name in raw_env.object_sites_dict:
        try:
            i = m.site_name2id(name)
        except ValueError:
            continue
        parent = getattr(raw_env.object_sites_dict[name], "parent_name", None)
        out[name] = {"pos": np.array(d.site_xpos[i]), "size": np.array(m.site_size[i]), "parent": parent}
    return out


def finger_axis(sim) -> np.ndarray:
    """Unit world direction from the right to the left Panda finger: the axis the gripper closes along."""
    m, d = sim.model._model, sim.data._data
    import mujoco

    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"gripper0_{s}finger") for s in ("left", "right")]
    if min(ids) < 0:
        raise KeyError("the scene has no gripper0_leftfinger / gripper0_rightfinger bodies (not a Panda?)")
    v = np.array(d.xpos[ids[0]]) - np.array(d.xpos[ids[1]])
    return v / max(np.linalg.norm(v), 1e-9)


_ROBOT_PREFIXES = ("robot0_", "gripper0_", "mount0_")  # bodies of the Panda, its gripper and its mount


def obstacle_geoms(raw_env) -> dict:
    """Collision geoms that are not the robot: {"corners": (G, 8, 3) world box corners, "owner": (G,) names}.

    `owner` is the bddl object whose subtree holds the geom ("" for the table, walls and other scenery).
    Planes (the floor) are left out: their boxes are unbounded. Experts read this once per episode to pick
    grasps whose hand and fingers clear the neighbours.
    """
    import mujoco

    sim = raw_env.sim
    m, d = sim.model._model, sim.data._data
    owner_of_body: dict[int, str] = {}
    for name, obj in {**raw_env.fixtures_dict, **raw_env.objects_dict}.items():
        root = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, obj.root_body)
        if root >= 0:
            for b in _subtree(m, root):
                owner_of_body[b] = name
    keep, owners = [], []
    for g in range(m.ngeom):
        if not (m.geom_contype[g] or m.geom_conaffinity[g]) or m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            continue
        b = int(m.geom_bodyid[g])
        body = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or ""
        if body.startswith(_ROBOT_PREFIXES):
            continue
        keep.append(g)
        owners.append(owner_of_body.get(b, ""))
    corners = _geom_corners(m, d, keep).reshape(-1, 8, 3) if keep else np.zeros((0, 8, 3))
    return {"corners": corners, "owner": owners}


def articulations(raw_env, names) -> dict[str, list[dict]]:
    """Hinge / slide joints of bddl objects or sites (what Open / Close / TurnOn goals test) -> per name a
    list of {"joint", "type" ("hinge" | "slide"), "qpos", "axis" (3,) world, "anchor" (3,) world, "corners"
    (G, 8, 3) world boxes of the moving body's collision geoms, "open_range" / "close_range" (LIBERO's
    thresholds)}. Free joints are left out."""
    import mujoco

    m, d = raw_env.sim.model._model, raw_env.sim.data._data
    out: dict[str, list[dict]] = {}
    for name in names:
        obj = raw_env.fixtures_dict.get(name) or raw_env.objects_dict.get(name)
        obj = obj if obj is not None else raw_env.object_sites_dict.get(name)
        owner = getattr(obj, "parent_name", None)  # a site's joints belong to its parent's articulation
        owner = (raw_env.fixtures_dict.get(owner) or raw_env.objects_dict.get(owner)) if owner else obj
        props = (getattr(owner, "object_properties", None) or {}).get("articulation") or {}
        rows = []
        for jn in getattr(obj, "joints", None) or ():
            j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, jn)
            hinge, slide = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)
            if j < 0 or int(m.jnt_type[j]) not in (hinge, slide):  # (pybind enums are not ints)
                continue
            b = int(m.jnt_bodyid[j])
            geoms = [g for g in range(m.ngeom) if int(m.geom_bodyid[g]) == b]
            coll = [g for g in geoms if m.geom_contype[g] or m.geom_conaffinity[g]] or geoms
            corners = _geom_corners(m, d, coll).reshape(-1, 8, 3) if coll else np.zeros((0, 8, 3))
            rows.append({
                "joint": jn,
                "type": "hinge" if int(m.jnt_type[j]) == hinge else "slide",
                "qpos": float(d.qpos[m.jnt_qposadr[j]]),
                "axis": np.array(d.xaxis[j]),
                "anchor": np.array(d.xanchor[j]),
                "corners": corners,
                # LIBERO's Open / Close thresholds (joint ranges; [] when the object declares none)
                "open_range": [float(x) for x in props.get("default_open_ranges", ())],
                "close_range": [float(x) for x in props.get("default_close_ranges", ())],
            })  # fmt: skip
        if rows:
            out[name] = rows
    return out
