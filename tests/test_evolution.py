"""The evolution space: the paper's tables, α validation, in place == recompiled."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import herd_core
from herd_core.assembly.model import EvolvableModel, compile_model

# Appendix A, table 3 (Sawyer + Rethink, D = 40) and table 4 (Jaco, D = 42), verbatim.
_LENGTHS = [f"{f}_{s}_length" for f in ("th", "ff", "mf", "rf", "lf")
            for s in ("proximal", "middle", "distal")]
SAWYER_TABLE = _LENGTHS + [
    "th_joint_4_range", "th_joint_3_range", "th_joint_2_range", "th_joint_1_range",
    "th_joint_0_range", "ff_joint_3_range", "ff_joint_2_range", "ff_joint_1_range",
    "ff_joint_0_range", "th_slide_joint", "ff_slide_joint", "th_shape", "ff_shape", "mf_shape",
    "rf_shape", "lf_shape", "th_knuckle_position", "ff_knuckle_position", "mf_knuckle_position",
    "rf_knuckle_position", "lf_knuckle_position", "palm_shape", "wrist_joints", "arm_length",
    "elbow_joint_range"]
JACO_TABLE = _LENGTHS + [
    "th_joint_4_range", "th_joint_3_range", "th_joint_2_range", "th_joint_1_range",
    "th_joint_0_range", "ff_joint_3_range", "ff_joint_2_range", "ff_joint_1_range",
    "ff_joint_0_range", "rf_joint_3_range", "rf_joint_2_range", "rf_joint_1_range",
    "rf_joint_0_range", "th_shape", "ff_shape", "mf_shape", "rf_shape", "lf_shape",
    "th_knuckle_position", "ff_knuckle_position", "mf_knuckle_position", "rf_knuckle_position",
    "lf_knuckle_position", "palm_shape", "wrist_joints", "arm_length", "elbow_joint_range"]


@pytest.mark.parametrize(("robot", "table"), [("sawyer", SAWYER_TABLE), ("jaco", JACO_TABLE)])
def test_space_is_the_papers_table(robot, table):
    space = herd_core.evolution_space(robot)
    assert space.robot == robot
    assert space.dim == len(table) == (40 if robot == "sawyer" else 42)
    assert space.names == tuple(table)
    rows = space.table()
    assert [r["name"] for r in rows] == table
    for r in rows:
        assert r["fields"], f"{r['name']} touches no model field"
        assert r["group"] and r["description"] and r["quantity"]
    assert set(space.groups) == {"thumb", "first finger", "middle finger", "ring finger",
                                 "little finger", "palm", "wrist", "arm"}


@pytest.mark.parametrize("robot", ["sawyer", "jaco"])
def test_names_and_groups_do_not_depend_on_task(robot):
    spaces = [herd_core.evolution_space(robot, task) for task in herd_core.TASKS]
    assert len({s.names for s in spaces}) == 1
    assert len({tuple(s.groups.items()) for s in spaces}) == 1


@pytest.mark.parametrize(("robot", "gripper_fingers"), [
    ("sawyer", {"thumb", "first finger"}), ("jaco", {"thumb", "first finger", "ring finger"})])
def test_every_robot_body_is_named_as_a_part(robot, gripper_fingers):
    from herd_core.assembly.parameters import body_parts
    from herd_core.kinematics import is_below

    env = herd_core.make_env("door", robot)
    parts = body_parts(env.evolvable.assembly)
    assert parts["palm"] == "palm" and parts["wrist"] == "wrist" and parts["forearm"] == "forearm"
    assert parts["thbase"] == parts["thdistal"] == "thumb"
    assert parts["lfmetacarpal"] == parts["lfdistal"] == "little finger"
    assert {p for p in parts.values() if p.startswith("gripper finger")} == \
        {f"gripper finger ({f})" for f in gripper_fingers}
    assert "gripper base" in parts.values() and "robot arm" in parts.values()
    # every colliding body of the hand and of the robot has a part
    m = env.model
    labelled = {m.body(name).id for name in parts}
    roots = (m.body("forearm").id, m.body("robot0_base").id)
    colliding = {int(m.geom_bodyid[g]) for g in range(m.ngeom)
                 if m.geom_contype[g] or m.geom_conaffinity[g]}
    robot_side = {b for b in colliding if any(is_below(m, b, r) for r in roots)}
    assert robot_side and robot_side <= labelled, [m.body(b).name for b in robot_side - labelled]


@pytest.mark.parametrize(("alpha", "message"), [
    (np.zeros(39), "length 40"),
    (np.zeros((2, 40)), "length 40"),
    (np.r_[np.zeros(5), np.nan, np.zeros(34)], r"alpha\[5\] \(ff_distal_length\) is nan"),
    (np.r_[np.zeros(39), np.inf], r"alpha\[39\] \(elbow_joint_range\) is inf"),
    (np.r_[np.zeros(3), -0.1, np.zeros(36)], r"alpha\[3\] \(ff_proximal_length\) = -0.1 is outside"),
    (np.r_[np.zeros(24), 1.5, np.zeros(15)], r"alpha\[24\] \(th_slide_joint\) = 1.5 is outside"),
])
def test_bad_alpha_says_which_entry_and_why(alpha, message):
    space = herd_core.evolution_space("sawyer")
    with pytest.raises(ValueError, match=message):
        space.validate(alpha)


def test_unknown_names_list_the_valid_ones():
    with pytest.raises(ValueError, match="valid robots: sawyer, jaco"):
        herd_core.evolution_space("panda")
    with pytest.raises(ValueError, match="valid tasks: door, hammer, relocate"):
        herd_core.make_env("pen", "sawyer")
    with pytest.raises(ValueError, match="valid robots"):
        herd_core.compile_model("door", "ur5", None)


def test_scalar_alpha_is_the_diagonal():
    space = herd_core.evolution_space("jaco")
    assert np.array_equal(space.validate(0.25), np.full(42, 0.25))


def test_log_binding_keeps_the_sign():
    from herd_core.evolution import FieldBinding

    b = FieldBinding("actuator", "a", "biasprm", (1,), (-1000.0,), (-10.0,), log=True)
    np.testing.assert_allclose([b.value(0.0), b.value(0.5), b.value(1.0)], [[-1000], [-100], [-10]])
    with pytest.raises(ValueError, match="one sign"):
        FieldBinding("actuator", "a", "forcerange", (0,), (-1.0,), (1.0,), log=True)


def _model_fields(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    out = {}
    for name in dir(model):
        if name.startswith("_"):
            continue
        try:
            value = getattr(model, name)
        except Exception:  # noqa: BLE001 - some attributes are not arrays
            continue
        if isinstance(value, np.ndarray) and value.size:
            out[name] = value
    return out


def _rollout(model: mujoco.MjModel, ctrl: np.ndarray, home: EvolvableModel) -> np.ndarray:
    data = mujoco.MjData(model)
    mujoco.mj_resetData(model, data)
    data.qpos[home._home_adr] = home._home_q
    out = np.empty((len(ctrl), model.nq))
    for t, u in enumerate(ctrl):
        data.ctrl[:] = u
        mujoco.mj_step(model, data, nstep=5)
        out[t] = data.qpos
    return out


@pytest.mark.parametrize("robot", ["sawyer", "jaco"])
def test_in_place_equals_recompiled(robot):
    """set_alpha (field writes + mj_setConst) gives the same model and trajectory as a compile."""
    evolvable = EvolvableModel("door", robot)
    rng = np.random.default_rng(7)
    dim = evolvable.space.dim
    # the target itself too: the one robot whose hand remnants stop colliding
    for alpha in [np.ones(dim)] + [rng.uniform(0.0, 1.0, dim) for _ in range(3)]:
        evolvable.set_alpha(alpha)
        fresh = compile_model("door", robot, alpha)
        a, b = _model_fields(evolvable.model), _model_fields(fresh)
        for name, value in a.items():
            if "bvh" in name:
                continue  # compile-time mid-phase trees; the assembly disables the mid-phase
            assert np.array_equal(value, b[name]), name
        lo, hi = evolvable.model.actuator_ctrlrange.T
        ctrl = rng.uniform(lo, hi, size=(200, evolvable.model.nu))
        assert np.array_equal(_rollout(evolvable.model, ctrl, evolvable),
                              _rollout(fresh, ctrl, evolvable))


def test_export_writes_loadable_mjcf(tmp_path):
    alpha = np.full(40, 0.5)
    path = herd_core.export_mjcf("door", "sawyer", alpha, tmp_path / "door_sawyer_half.xml")
    model = mujoco.MjModel.from_xml_path(str(path))
    reference = compile_model("door", "sawyer", alpha)
    assert model.nbody == reference.nbody and model.njnt == reference.njnt
    assert np.allclose(model.jnt_range, reference.jnt_range)


_HULL_XML = """
<mujoco>
  <asset>
    <mesh name="tet" vertex="0 0 0  0.1 0 0  0 0.1 0  0 0 0.1"/>
    <mesh name="own" vertex="0 0 0  0.1 0 0  0 0.1 0  0 0 0.1"/>
  </asset>
  <worldbody>
    <body name="part">
      <geom name="hull" type="mesh" mesh="own"/>
      <geom name="a" type="mesh" mesh="tet"/>
      <geom name="b" type="mesh" mesh="tet" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
"""


def _hull_space(model: mujoco.MjModel, geom: str):
    from herd_core.evolution import EvolutionParameter, EvolutionSpace, HullBinding

    hull = HullBinding.from_model(model, geom, 1e-3)
    return EvolutionSpace("toy", [EvolutionParameter("grow", "palm", "a hull grows", "scale",
                                                     1e-3, 1.0, bindings=(), hulls=(hull,))])


def test_a_hull_scales_about_its_frame_and_needs_a_mesh_of_its_own():
    from herd_core.evolution import InPlaceEvolver

    model = mujoco.MjModel.from_xml_string(_HULL_XML)
    g = model.geom("hull").id
    mesh = int(model.geom_dataid[g])
    va, vn = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
    full = np.array(model.mesh_vert[va:va + vn], dtype=np.float64)
    rbound, aabb = float(model.geom_rbound[g]), model.geom_aabb[g].copy()
    evolver = InPlaceEvolver(_hull_space(model, "hull"), model)
    for a in (0.0, 0.5, 1.0):
        evolver.apply(np.array([a]))
        s = 1e-3 + a * (1.0 - 1e-3)
        np.testing.assert_allclose(model.mesh_vert[va:va + vn], s * full, rtol=1e-6)
        assert model.geom_rbound[g] == pytest.approx(s * rbound, rel=1e-12)
        np.testing.assert_allclose(model.geom_aabb[g], s * aabb, rtol=1e-12)
    tet = model.mesh("tet").id   # another mesh is left alone
    fresh = mujoco.MjModel.from_xml_string(_HULL_XML)
    ta, tn = model.mesh_vertadr[tet], model.mesh_vertnum[tet]
    assert np.array_equal(model.mesh_vert[ta:ta + tn], fresh.mesh_vert[ta:ta + tn])
    with pytest.raises(ValueError, match="used by this geom alone"):
        InPlaceEvolver(_hull_space(model, "a"), model)   # "tet" is shared with geom b


_REMNANT_XML = """
<mujoco>
  <worldbody>
    <body name="finger">
      <geom name="tip" size="0.01" contype="1" conaffinity="1"/>
      <geom name="nail" size="0.005" pos="0.02 0 0" contype="2" conaffinity="0"/>
      <geom name="skin" size="0.02" contype="0" conaffinity="0"/>
    </body>
    <body name="gripper">
      <geom name="pad" size="0.01" pos="0.1 0 0"/>
    </body>
  </worldbody>
</mujoco>
"""


def test_remnants_stop_colliding_at_the_target_alone():
    """Source-only collision geoms keep their contype/conaffinity (and their body's, which the
    broad phase reads) at every α but α = 1, in place and through a spec alike."""
    from herd_core.evolution import (
        EvolutionParameter,
        EvolutionSpace,
        InPlaceEvolver,
        TargetRemnants,
    )

    space = EvolutionSpace("toy", [EvolutionParameter(n, "palm", "toy", "toy", 0.0, 1.0, ())
                                   for n in ("a", "b")],
                           TargetRemnants(("tip", "nail"), (1, 2), (1, 0)))
    model = mujoco.MjModel.from_xml_string(_REMNANT_XML)
    evolver = InPlaceEvolver(space, model)
    geoms = [model.geom(n).id for n in ("tip", "nail", "skin", "pad")]
    finger, gripper = model.body("finger").id, model.body("gripper").id
    for alpha, contype, conaffinity, body in (((1.0, 1.0), [0, 0, 0, 1], [0, 0, 0, 1], (0, 0)),
                                              ((1.0, 0.999), [1, 2, 0, 1], [1, 0, 0, 1], (3, 1)),
                                              ((0.0, 0.0), [1, 2, 0, 1], [1, 0, 0, 1], (3, 1))):
        alpha = np.array(alpha)
        evolver.apply(alpha)
        assert model.geom_contype[geoms].tolist() == contype, alpha
        assert model.geom_conaffinity[geoms].tolist() == conaffinity, alpha
        assert (model.body_contype[finger], model.body_conaffinity[finger]) == body, alpha
        assert (model.body_contype[gripper], model.body_conaffinity[gripper]) == (1, 1)
        spec = mujoco.MjSpec.from_string(_REMNANT_XML)
        space.apply_to_spec(spec, alpha)
        fresh = spec.compile()
        for name in ("geom_contype", "geom_conaffinity", "body_contype", "body_conaffinity"):
            assert np.array_equal(getattr(model, name), getattr(fresh, name)), (alpha, name)
    with pytest.raises(KeyError, match="no remnant geom"):
        InPlaceEvolver(EvolutionSpace("toy", space.parameters,
                                      TargetRemnants(("thumb",), (1,), (1,))), model)
