"""The paper's evolution parameters (appendix A, tables 3 and 4), bound to one assembly.

Reading guide — what each parameter does between α_i = 0 (ADROIT) and α_i = 1 (target):

* ``{f}_{proximal,middle,distal}_length``: the finger segment's length scale goes 1 → ε: the
  child body offset, the collision capsule's half-length and offset, the segment's sites and
  centre of mass all scale. Every finger collapses: the redundant ones vanish, the thumb and
  first finger (and Jaco's ring finger) fold into the gripper fingers that grow in their place.
* ``{f}_shape``: the finger's thickness and mass go 1 → ε (capsule radii, body masses and
  inertias). For a finger that becomes a gripper finger, the same parameter grows that gripper
  finger's collision geometry and mass from ε to robosuite's. For a redundant finger it also
  closes its joint ranges (nothing of it keeps a range).
* ``{f}_joint_{k}_range``: the ADROIT joint's range (and its position servo's ctrlrange) shrinks
  to the point c = clip(0, lo, hi): the finger straightens and freezes.
* ``th_slide_joint`` / ``ff_slide_joint`` (Sawyer): finger synchronisation — the Rethink
  finger's prismatic servo joint opens from the point (its qpos0) to robosuite's range. On
  Jaco the synchronised revolute servo of a finger opens with that finger's flexion range
  parameter (``th_joint_3_range``, ``ff_joint_2_range``, ``rf_joint_2_range``): as the ADROIT
  flexion joint freezes, the gripper's flexion joint takes over.
* ``{f}_knuckle_position``: the finger's root body moves from ADROIT's knuckle to the gripper
  finger's mount (kept fingers) or into the palm centre (redundant fingers).
* ``palm_shape``: the palm's boxes and mass shrink, the palm offset closes, the gripper base
  (collision geometry and mass) grows, and the grasp site ``S_grasp`` (the "palm" of the task
  observation) moves to the gripper's grip site.
* ``wrist_joints``: WRJ1/WRJ0 ranges shrink to 0; the wrist capsule and mass shrink.
* ``arm_length``: the forearm capsule and mass shrink and the wrist offset closes, so the palm
  ends at the robot flange; the robot base comes forward by as much, so the wrist stays put.
* ``elbow_joint_range``: the ADROIT arm joints (ARTx/y/z, ARRx/y/z, as the task has them) freeze
  and the *virtual confinement* opens: the robot arm joints' ranges (and their servos'
  ctrlranges) grow from the home posture to robosuite's ranges, so the end effector is frozen at
  α = 0 and free at α = 1.
"""

from __future__ import annotations

from collections.abc import Iterable

import mujoco
import numpy as np

from herd_core.assembly.build import ROBOT_BASE, Assembly
from herd_core.assembly.targets import compile_quietly
from herd_core.evolution import (
    EvolutionParameter,
    EvolutionSpace,
    FieldBinding,
    HullBinding,
    TargetRemnants,
)

EPS = 1e-3           # what "zero" means for a scale: 45 mm → 0.045 mm, well under 1 mm
MASS_EPS = 1e-4      # "negligible mass" ratio; zero mass would make locked dofs singular
# A frozen joint's range is [c - w, c + w]: MuJoCo's compiler rejects lo == hi, and 1e-9 rad
# (or m) is far below anything the simulation resolves.
FROZEN = 1e-9
# Virtual confinement, second half: the robot's arm servos start this many times stiffer and
# stronger than herd's robosuite servos (kp, kv and force limits alike, so their time constant
# kv/kp stays 0.1 s) and reach them on a log scale. While the joint ranges are still narrow the
# robot must hold the ADROIT arm servos' reaction on the flange (kp 500, up to ~375 N·m, against
# robosuite's 9-80 N·m limits) and carry the whole 4.9 kg hand, and inside them move the forearm
# as the ADROIT arm would. Measured with the DAPG door expert on Sawyer, 10 episodes each,
# against the earlier confinement by armature (1e4 falling to robosuite's on a log scale): at
# α = 0.2·1 100 % (was 30 %), at 0.3·1 70 % (was 0 %), with only the elbow parameter at 0.5
# 100 % (was 0 %); a factor of 3 or 30 does worse, 1000 goes unstable.
CONFINEMENT_SERVO_GAIN = 10.0

FINGERS = ("th", "ff", "mf", "rf", "lf")
FINGER_GROUP = {"th": "thumb", "ff": "first finger", "mf": "middle finger",
                "rf": "ring finger", "lf": "little finger"}
SEGMENTS = ("proximal", "middle", "distal")
# The body of each segment; the thumb's proximal segment ends at the hub.
SEGMENT_BODY = {(f, s): f"{f}{s}" for f in FINGERS for s in SEGMENTS}
KNUCKLE_BODY = {"th": "thbase", "ff": "ffknuckle", "mf": "mfknuckle", "rf": "rfknuckle",
                "lf": "lfmetacarpal"}
FINGER_BODIES = {
    "th": ("thbase", "thproximal", "thhub", "thmiddle", "thdistal"),
    "ff": ("ffknuckle", "ffproximal", "ffmiddle", "ffdistal"),
    "mf": ("mfknuckle", "mfproximal", "mfmiddle", "mfdistal"),
    "rf": ("rfknuckle", "rfproximal", "rfmiddle", "rfdistal"),
    "lf": ("lfmetacarpal", "lfknuckle", "lfproximal", "lfmiddle", "lfdistal"),
}
JOINT_RANGE_PARAMS = {
    "th": ("THJ4", "THJ3", "THJ2", "THJ1", "THJ0"),
    "ff": ("FFJ3", "FFJ2", "FFJ1", "FFJ0"),
    "rf": ("RFJ3", "RFJ2", "RFJ1", "RFJ0"),
}
# Which flexion-range parameter opens a Jaco finger's synchronised servo.
JACO_SERVO_PARAM = {"th": "th_joint_3_range", "ff": "ff_joint_2_range", "rf": "rf_joint_2_range"}


def parameter_names(robot: str) -> tuple[str, ...]:
    """The names of tables 3 (Sawyer, D = 40) and 4 (Jaco, D = 42), in the paper's order."""
    names = [f"{f}_{s}_length" for f in FINGERS for s in SEGMENTS]
    names += [f"th_joint_{k}_range" for k in (4, 3, 2, 1, 0)]
    names += [f"ff_joint_{k}_range" for k in (3, 2, 1, 0)]
    if robot == "jaco":
        names += [f"rf_joint_{k}_range" for k in (3, 2, 1, 0)]
    elif robot == "sawyer":
        names += ["th_slide_joint", "ff_slide_joint"]
    else:
        raise ValueError(f"unknown robot {robot!r}; valid robots: sawyer, jaco")
    names += [f"{f}_shape" for f in FINGERS]
    names += [f"{f}_knuckle_position" for f in FINGERS]
    names += ["palm_shape", "wrist_joints", "arm_length", "elbow_joint_range"]
    return tuple(names)


def parameter_group(name: str) -> str:
    """The table group of a parameter name: its finger, or palm, wrist or arm."""
    finger = name.split("_", 1)[0]
    if finger in FINGER_GROUP:
        return FINGER_GROUP[finger]
    group = {"palm_shape": "palm", "wrist_joints": "wrist", "arm_length": "arm",
             "elbow_joint_range": "arm"}.get(name)
    if group is None:
        raise ValueError(f"unknown evolution parameter {name!r}")
    return group


def body_parts(asm: Assembly) -> dict[str, str]:
    """Body name → the part of the evolving robot it belongs to, in the words of the parameter
    groups: "palm", "thumb", …, "little finger", "wrist", "forearm" for the hand; "gripper
    base" and "gripper finger (thumb)" (the gripper finger that grows in the thumb's place)
    for the gripper; "robot arm" for the arm's links. Says, for instance, what touches an
    object."""
    parts = {b: "robot arm" for b in asm.arm.bodies}
    for body in asm.hand_bodies:
        parts[body] = FINGER_GROUP.get(body[:2]) or body
    for finger, bodies in asm.gripper.part_bodies.items():
        label = "gripper base" if finger == "base" else f"gripper finger ({FINGER_GROUP[finger]})"
        parts.update(dict.fromkeys(bodies, label))
    return parts


class _Reader:
    """Source values straight from the assembly spec (the ADROIT hand as gym builds it)."""

    def __init__(self, spec: mujoco.MjSpec):
        self.spec = spec
        self.model = compile_quietly(spec.copy())

    def geom_pos_scaled(self, geom: str, factor: float, *, grow: bool = False) -> FieldBinding:
        """Scale a geom's offset in its body by ``factor`` (or grow it from ``factor`` to 1).

        Mesh geoms carry the compiler's centring offset; a shrinking part keeps it (the visual
        mesh is scaled about its centre by the viewer), a growing part grows from its body origin.
        """
        pos = self.get("geom", geom, "pos")
        if self.spec.geom(geom).type != mujoco.mjtGeom.mjGEOM_MESH:
            b = _scale("geom", geom, "pos", pos, factor)
            return FieldBinding(b.kind, b.name, b.attr, b.index, b.target, b.source) if grow else b
        centre = np.array(self.model.geom(geom).pos) - pos
        full = pos + centre
        small = factor * full if grow else pos * factor + centre
        src, tgt = (small, full) if grow else (full, small)
        return FieldBinding("geom", geom, "pos", (0, 1, 2), tuple(src), tuple(tgt),
                            spec_offset=tuple(-centre))

    def hull(self, geom: str, factor: float) -> HullBinding:
        """A collision mesh that grows from ``factor`` to its true size (the spec's)."""
        return HullBinding.from_model(self.model, geom, factor)

    def get(self, kind: str, name: str, attr: str) -> np.ndarray:
        element = getattr(self.spec, kind)(name)
        if element is None:
            raise KeyError(f"assembly has no {kind} {name!r}")
        return np.array(getattr(element, attr), dtype=np.float64).reshape(-1)

    def body_children(self, name: str) -> list[str]:
        return [b.name for b in self.spec.body(name).bodies]

    def body_geoms(self, name: str) -> list[str]:
        return [g.name for g in self.spec.body(name).geoms if g.name]

    def body_sites(self, name: str) -> list[str]:
        return [s.name for s in self.spec.body(name).sites if s.name]


def _scale(kind: str, name: str, attr: str, src: np.ndarray, factor: float,
           index: Iterable[int] | None = None) -> FieldBinding:
    idx = tuple(range(src.size)) if index is None else tuple(index)
    s = src[list(idx)]
    return FieldBinding(kind, name, attr, idx, tuple(s), tuple(s * factor))


def _to(kind: str, name: str, attr: str, src: np.ndarray, target: np.ndarray,
        index: Iterable[int] | None = None) -> FieldBinding:
    idx = tuple(range(src.size)) if index is None else tuple(index)
    return FieldBinding(kind, name, attr, idx, tuple(src[list(idx)]), tuple(np.asarray(target, float)))


def _freeze_range(kind: str, name: str, attr: str, src: np.ndarray, point: float) -> FieldBinding:
    return FieldBinding(kind, name, attr, (0, 1), tuple(src), (point - FROZEN, point + FROZEN))


def _open_range(kind: str, name: str, attr: str, point: float, target) -> FieldBinding:
    return FieldBinding(kind, name, attr, (0, 1), (point - FROZEN, point + FROZEN),
                        tuple(map(float, target)))


def _strong_servo(reader: _Reader, actuator: str) -> list[FieldBinding]:
    """A position servo's kp, kv and force limits from CONFINEMENT_SERVO_GAIN × to the
    assembly's (log scale, signs kept)."""
    out = []
    for attr, index in (("gainprm", (0,)), ("biasprm", (1, 2)), ("forcerange", (0, 1))):
        value = reader.get("actuator", actuator, attr)[list(index)]
        out.append(FieldBinding("actuator", actuator, attr, index,
                                tuple(float(v) * CONFINEMENT_SERVO_GAIN for v in value),
                                tuple(map(float, value)), log=True))
    return out


def _is_visual(reader: _Reader, geom: str) -> bool:
    g = reader.spec.geom(geom)
    return g.contype == 0 and g.conaffinity == 0


def build_space(asm) -> EvolutionSpace:  # asm: herd_core.assembly.build.Assembly
    """Bind the paper's parameters to the elements of one assembly."""
    r = _Reader(asm.spec)
    kept = asm.gripper.finger_map            # hand finger → gripper finger subtree root
    params: dict[str, EvolutionParameter] = {}

    def add(name, description, quantity, ts, tt, bindings, hulls=()):
        params[name] = EvolutionParameter(name, parameter_group(name), description, quantity,
                                          float(ts), float(tt), tuple(bindings), tuple(hulls))

    # -- segment lengths ------------------------------------------------------------------
    for f in FINGERS:
        for s in SEGMENTS:
            body = SEGMENT_BODY[(f, s)]
            b = []
            length_child = None
            for child in r.body_children(body):
                pos = r.get("body", child, "pos")
                b.append(_scale("body", child, "pos", pos, EPS))
                length_child = length_child or float(np.linalg.norm(pos))
            # the thumb's proximal segment ends in the hub, whose child carries no offset
            for geom in r.body_geoms(body):
                size = r.get("geom", geom, "size")
                gtype = asm.spec.geom(geom).type
                b.append(r.geom_pos_scaled(geom, EPS))
                if gtype == mujoco.mjtGeom.mjGEOM_CAPSULE:
                    b.append(_scale("geom", geom, "size", size, EPS, index=(1,)))
            for site in r.body_sites(body):
                b.append(_scale("site", site, "pos", r.get("site", site, "pos"), EPS))
            b.append(_scale("body", body, "ipos", r.get("body", body, "ipos"), EPS))
            if length_child is None:  # distal: the capsule's full length
                cap = [g for g in r.body_geoms(body) if asm.spec.geom(g).type == mujoco.mjtGeom.mjGEOM_CAPSULE]
                length_child = 2 * float(r.get("geom", cap[0], "size")[1]) if cap else 0.0
            add(f"{f}_{s}_length", f"{f} {s} segment shrinks to zero length",
                "segment length (m)", length_child, EPS * length_child, b)

    # -- joint ranges -----------------------------------------------------------------------
    def joint_freeze(joint: str) -> list[FieldBinding]:
        rng = r.get("joint", joint, "range")
        c = float(np.clip(0.0, rng[0], rng[1]))
        out = [_freeze_range("joint", joint, "range", rng, c)]
        act = f"A_{joint}"
        if asm.spec.actuator(act) is not None:
            out.append(_freeze_range("actuator", act, "ctrlrange", r.get("actuator", act, "ctrlrange"), c))
        return out

    servo_bindings: dict[str, list[FieldBinding]] = {}
    for servo in asm.gripper.servos:
        bl = [_open_range("joint", servo.joint, "range", servo.frozen, servo.range)]
        if servo.actuator:
            bl.append(_open_range("actuator", servo.actuator, "ctrlrange", servo.frozen,
                                  servo.ctrlrange))
        servo_bindings.setdefault(servo.finger, []).extend(bl)

    for f, joints in JOINT_RANGE_PARAMS.items():
        if f == "rf" and asm.robot != "jaco":
            continue
        for k, joint in zip(range(len(joints) - 1, -1, -1), joints, strict=True):
            name = f"{f}_joint_{k}_range"
            b = joint_freeze(joint)
            rng = r.get("joint", joint, "range")
            desc = f"{joint} range shrinks to a point"
            if asm.robot == "jaco" and JACO_SERVO_PARAM.get(f) == name:
                b += servo_bindings.get(f, [])
                desc += f"; the Jaco {kept[f]} servo opens to its range"
            add(name, desc, f"{joint} range width (rad)", rng[1] - rng[0], 0.0, b)

    if asm.robot == "sawyer":
        for f in ("th", "ff"):
            servo = [s for s in asm.gripper.servos if s.finger == f][0]
            add(f"{f}_slide_joint",
                f"Rethink {servo.joint} (synchronised prismatic servo) opens from frozen to its range",
                "slide range width (m)", 0.0, servo.range[1] - servo.range[0], servo_bindings[f])

    # -- shapes -----------------------------------------------------------------------------
    for f in FINGERS:
        b, sw = [], []
        for body in FINGER_BODIES[f]:
            b.append(_scale("body", body, "mass", r.get("body", body, "mass"), MASS_EPS))
            b.append(_scale("body", body, "inertia", r.get("body", body, "inertia"), MASS_EPS))
            for geom in r.body_geoms(body):
                if _is_visual(r, geom):
                    continue
                size = r.get("geom", geom, "size")
                gtype = asm.spec.geom(geom).type
                if gtype == mujoco.mjtGeom.mjGEOM_CAPSULE:
                    b.append(_scale("geom", geom, "size", size, EPS, index=(0,)))
                elif gtype == mujoco.mjtGeom.mjGEOM_BOX:
                    b.append(_scale("geom", geom, "size", size, EPS))
        desc = f"{f} thickness and mass shrink to zero"
        if f in kept:
            desc += f"; the gripper finger {kept[f]} grows in (collision geometry and mass)"
            grown, sw = _grow_gripper_part(r, asm.gripper.part_bodies[f])
            b += grown
        else:
            for joint in _finger_joints(f):
                b += joint_freeze(joint)
            desc += "; its joints freeze"
        radius = r.get("geom", f"C_{f}proximal", "size")[0]
        add(f"{f}_shape", desc, "proximal capsule radius (m)", radius, EPS * radius,
            b, sw)

    # -- knuckle positions ------------------------------------------------------------------
    for f in FINGERS:
        body = KNUCKLE_BODY[f]
        pos = r.get("body", body, "pos")
        target = asm.gripper.knuckle_targets.get(f, asm.gripper.palm_centre)
        add(f"{f}_knuckle_position",
            f"{body} moves to {'the gripper finger mount' if f in kept else 'the palm centre'}",
            "knuckle displacement (m)", 0.0, float(np.linalg.norm(np.asarray(target) - pos)),
            [_to("body", body, "pos", pos, target)])

    # -- palm, wrist, arm -------------------------------------------------------------------
    b = [_scale("body", "palm", "mass", r.get("body", "palm", "mass"), MASS_EPS),
         _scale("body", "palm", "inertia", r.get("body", "palm", "inertia"), MASS_EPS),
         _scale("body", "palm", "pos", r.get("body", "palm", "pos"), 0.0),
         _to("site", "S_grasp", "pos", r.get("site", "S_grasp", "pos"), asm.gripper.grasp_site_in_palm)]
    for geom in ("C_palm0", "C_palm1"):
        b.append(_scale("geom", geom, "size", r.get("geom", geom, "size"), EPS))
    grown, sw = _grow_gripper_part(r, asm.gripper.part_bodies["base"])
    add("palm_shape", "palm boxes and mass shrink, the gripper base grows, S_grasp moves "
        "to the gripper's grip site", "palm box half-width (m)",
        r.get("geom", "C_palm0", "size")[0], EPS * r.get("geom", "C_palm0", "size")[0], b + grown, sw)

    b = []
    for joint in ("WRJ1", "WRJ0"):
        b += joint_freeze(joint)
    b.append(_scale("geom", "C_wrist", "size", r.get("geom", "C_wrist", "size"), EPS))
    b.append(_scale("body", "wrist", "mass", r.get("body", "wrist", "mass"), MASS_EPS))
    b.append(_scale("body", "wrist", "inertia", r.get("body", "wrist", "inertia"), MASS_EPS))
    wr = r.get("joint", "WRJ0", "range")
    add("wrist_joints", "WRJ1/WRJ0 freeze; the wrist shrinks", "WRJ0 range width (rad)",
        wr[1] - wr[0], 0.0, b)

    wrist_pos = r.get("body", "wrist", "pos")
    b = [_scale("body", "wrist", "pos", wrist_pos, 0.0),
         _scale("body", "forearm", "mass", r.get("body", "forearm", "mass"), MASS_EPS),
         _scale("body", "forearm", "inertia", r.get("body", "forearm", "inertia"), MASS_EPS),
         _scale("body", "forearm", "ipos", r.get("body", "forearm", "ipos"), 0.0)]
    for geom in r.body_geoms("forearm"):
        b.append(r.geom_pos_scaled(geom, 0.0))
        if not _is_visual(r, geom):
            b.append(_scale("geom", geom, "size", r.get("geom", geom, "size"), EPS))
    # The robot comes forward by the forearm's length as it shrinks, so that at the home
    # posture the wrist stays where the ADROIT arm holds it (the arm command and observation
    # are about the wrist: herd_core.control).
    base_pos = r.get("body", ROBOT_BASE, "pos")
    reach = asm.mount_home[1] @ wrist_pos
    b.append(FieldBinding("body", ROBOT_BASE, "pos", (0, 1, 2), tuple(base_pos),
                          tuple(base_pos + reach)))
    add("arm_length", "forearm shrinks; the palm closes onto the robot flange",
        "forearm length (m)", float(np.linalg.norm(wrist_pos)), 0.0, b)

    b = []
    for joint in asm.task.arm_joints:
        b += joint_freeze(joint)
    for joint, act, home, rng in zip(asm.arm.joints, asm.arm.actuators, asm.home_q, asm.arm.ranges,
                                     strict=True):
        b.append(_open_range("joint", joint, "range", home, rng))
        b.append(_open_range("actuator", act, "ctrlrange", home, rng))
        b += _strong_servo(r, act)
    add("elbow_joint_range",
        "ADROIT arm joints freeze; the virtual confinement of the robot opens: its joint ranges "
        "grow from the home posture to robosuite's, its servos weaken from 10x to herd's "
        "robosuite servos (log scale)", "robot joint range, mean width (rad)", 0.0,
        float(np.mean([rg[1] - rg[0] for rg in asm.arm.ranges])), b)

    names = parameter_names(asm.robot)
    missing = [n for n in names if n not in params]
    if missing or len(params) != len(names):
        raise AssertionError(f"evolution table incomplete: missing {missing}")
    return EvolutionSpace(asm.robot, [params[n] for n in names], _hand_remnants(r, asm.hand_bodies))


def _hand_remnants(r: _Reader, hand_bodies: Iterable[str]) -> TargetRemnants:
    """Every collision geom of the ADROIT hand and forearm: all of them are ε-sized at α = 1."""
    m = r.model
    bodies = {m.body(b).id for b in hand_bodies}
    geoms = [g for g in range(m.ngeom)
             if m.geom_bodyid[g] in bodies and (m.geom_contype[g] or m.geom_conaffinity[g])]
    return TargetRemnants(tuple(m.geom(g).name for g in geoms),
                          tuple(int(m.geom_contype[g]) for g in geoms),
                          tuple(int(m.geom_conaffinity[g]) for g in geoms))


def _finger_joints(f: str) -> tuple[str, ...]:
    from herd_core.tasks.base import FINGER_JOINTS

    return FINGER_JOINTS[f]


def _grow_gripper_part(r: _Reader, bodies: Iterable[str]
                       ) -> tuple[list[FieldBinding], list[HullBinding]]:
    """Grow a gripper part from ε to robosuite's: collision primitive sizes, collision mesh
    hulls (scaled with the part's offsets, so the part grows as one rigid shape about its
    root), masses, inertias."""
    out, hulls = [], []
    bodies = tuple(bodies)
    for k, body in enumerate(bodies):
        if r.model.body(body).mass[0] == 0 and not r.body_geoms(body):
            continue  # a massless site frame (robosuite's eef): nothing physical to grow
        if k:  # the part grows out of its root: inner offsets from ε to robosuite's
            pos = r.get("body", body, "pos")
            out.append(FieldBinding("body", body, "pos", (0, 1, 2), tuple(pos * EPS), tuple(pos)))
        for geom in r.body_geoms(body):
            out.append(r.geom_pos_scaled(geom, EPS, grow=True))
        if not r.spec.body(body).explicitinertial:
            continue
        ipos = r.get("body", body, "ipos")
        out.append(FieldBinding("body", body, "ipos", (0, 1, 2), tuple(ipos * EPS), tuple(ipos)))
        mass = r.get("body", body, "mass")
        inertia = r.get("body", body, "inertia")
        out.append(FieldBinding("body", body, "mass", (0,), tuple(mass * MASS_EPS), tuple(mass)))
        out.append(FieldBinding("body", body, "inertia", (0, 1, 2), tuple(inertia * MASS_EPS),
                                tuple(inertia)))
        for geom in r.body_geoms(body):
            g = r.spec.geom(geom)
            if _is_visual(r, geom):
                continue
            if g.type == mujoco.mjtGeom.mjGEOM_MESH:
                hulls.append(r.hull(geom, EPS))
                continue
            size = r.get("geom", geom, "size")
            n = {mujoco.mjtGeom.mjGEOM_SPHERE: 1, mujoco.mjtGeom.mjGEOM_CAPSULE: 2,
                 mujoco.mjtGeom.mjGEOM_CYLINDER: 2}.get(g.type, 3)
            out.append(FieldBinding("geom", geom, "size", tuple(range(n)),
                                    tuple(size[:n] * EPS), tuple(size[:n])))
    return out, hulls
