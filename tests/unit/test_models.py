import dataclasses
import math

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ik_service.errors import (
    FrameNotFound,
    InvalidModel,
    InvalidSeed,
    JointNotFound,
    ModelExists,
    ModelNotFound,
    TooLarge,
)
from ik_service.models import PRESETS, Registry, load_preset, model_from_urdf, robots_dir
from ik_service.models.catalogue import shipped_urdfs
from ik_service.models.urdf import UrdfLimits, check_urdf_text
from ik_service.numerics.chain import fk_batch

from . import urdf_hostile
from .urdfs import MIXED, PLANAR, WHEEL


@pytest.fixture(scope="module")
def registry():
    return Registry.with_presets()


def test_catalogue_is_found_inside_the_installed_distribution():
    root = robots_dir()
    assert root.is_dir() and "site-packages" in str(root)
    urdfs = shipped_urdfs()
    assert "panda_description/urdf/panda.urdf" in urdfs
    assert all(p.suffix == ".urdf" for p in urdfs.values())


def test_every_preset_loads_with_its_chain_and_tips(registry):
    assert set(registry.ids()) == set(PRESETS)
    for model in registry:
        preset = PRESETS[model.id]
        assert model.joint_names == list(preset.chain)
        for tip in model.tips:
            assert tip in model.frames
        d = model.describe()
        assert d["model"] == model.id and d["default_tip"] == preset.tips[0]
        assert [j["name"] for j in d["joints"]] == list(preset.chain)
        assert d["nv"] == model.n
        for j in d["joints"]:
            assert j["type"] in ("revolute", "continuous", "prismatic")
            assert j["velocity"] > 0


def test_presets_named_by_the_issue_exist():
    for name in ("panda", "ur3", "ur5", "ur10", "ur10_limited", "xarm7", "z1", "so100", "so101"):
        assert name in PRESETS
    assert len(PRESETS["baxter"].tips) == 2


def test_baxter_tips_move_disjoint_arms(registry):
    baxter = registry.get("baxter")
    left = set(baxter.chain("left_gripper").index.tolist())
    right = set(baxter.chain("right_gripper").index.tolist())
    assert len(left) == len(right) == 7 and not left & right


def test_chain_fk_matches_pinocchio_on_presets(registry):
    rng = np.random.default_rng(3)
    for model in registry:
        for tip in model.tips:
            chain = model.chain(tip)
            configs = np.array([model.random_values(rng) for _ in range(20)])
            P, Rs = fk_batch(
                chain.placement,
                chain.axis,
                chain.kind,
                chain.tip_placement,
                np.ascontiguousarray(configs[:, chain.index]),
            )
            for q, p, R in zip(configs, P, Rs, strict=True):
                pose = model.fk(q, tip)
                assert np.allclose(pose.translation, p, atol=1e-12)
                assert np.allclose(pose.rotation, R, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-2.0, 2.0), min_size=6, max_size=6))
def test_chain_fk_matches_pinocchio_on_mixed_joints(values):
    model = model_from_urdf("mixed", MIXED, "tool")
    x = np.array(values)
    x[2] = np.clip(x[2] * 0.1, -0.2, 0.3)  # prismatic range
    chain = model.chain()
    P, Rs = fk_batch(
        chain.placement, chain.axis, chain.kind, chain.tip_placement, x[chain.index][None, :]
    )
    pose = model.fk(x)
    assert np.allclose(pose.translation, P[0], atol=1e-12)
    assert np.allclose(pose.rotation, Rs[0], atol=1e-12)


def test_continuous_joint_has_nq_2_and_converts():
    model = model_from_urdf("wheel", WHEEL, "rim")
    assert model.nq == 2 and model.nv == 1 and model.n == 1
    assert model.joints[0].type == "continuous"
    assert model.lower[0] == -math.inf and model.upper[0] == math.inf
    assert model.describe()["joints"][0]["lower"] is None
    q = model.to_q(np.array([0.7]))
    assert np.allclose(q, [math.cos(0.7), math.sin(0.7)])
    assert np.allclose(model.to_values(q), [0.7])
    assert np.allclose(model.fk([0.7]).translation, [0.1 * math.cos(0.7), 0.1 * math.sin(0.7), 0])


def test_register_with_lock_and_reduced_model():
    reg = Registry()
    model = reg.register_urdf("mixed-locked", MIXED, "tool", ["j3", "j6"])
    assert model.joint_names == ["j1", "j2", "j4", "j5"]
    assert reg.get("mixed-locked") is model
    with pytest.raises(ModelExists):
        reg.register_urdf("mixed-locked", MIXED, "tool")


@pytest.mark.parametrize(
    ("text", "error", "words"),
    [
        ("<robot", InvalidModel, "well-formed"),
        (
            '<?xml version="1.0"?><!DOCTYPE r [<!ENTITY a "x">]><robot name="r"/>',
            InvalidModel,
            "DOCTYPE",
        ),
        (
            '<robot name="r"><!ENTITY x SYSTEM "file:///etc/passwd"></robot>',
            InvalidModel,
            "entities",
        ),
        ("<root/>", InvalidModel, "<robot>"),
        ('<robot name="r"></robot>', InvalidModel, "no <link>"),
    ],
)
def test_bad_urdf_text_is_rejected(text, error, words):
    with pytest.raises(error, match=words):
        model_from_urdf("bad", text, "tip")


def test_urdf_size_limit():
    with pytest.raises(TooLarge, match="limit 100"):
        model_from_urdf("big", PLANAR, "tip", max_bytes=100)


def test_unknown_tip_lock_and_model_id():
    with pytest.raises(FrameNotFound, match="available"):
        model_from_urdf("planar", PLANAR, "nope")
    with pytest.raises(JointNotFound, match="a1"):
        model_from_urdf("planar", PLANAR, "tip", ["zz"])
    with pytest.raises(InvalidModel, match="model id"):
        model_from_urdf("Bad Id", PLANAR, "tip")
    with pytest.raises(ModelNotFound, match="available models"):
        Registry().get("ghost")


def test_floating_joint_must_be_locked():
    text = MIXED.replace('name="j1" type="revolute"', 'name="j1" type="floating"')
    with pytest.raises(InvalidModel, match="lock it"):
        model_from_urdf("floaty", text, "tool")
    assert model_from_urdf("floaty", text, "tool", ["j1"]).n == 5


def test_check_values_names_what_is_wrong():
    panda = load_preset("panda")
    with pytest.raises(InvalidSeed, match="has 3 values"):
        panda.check_values([0, 0, 0])
    with pytest.raises(InvalidSeed, match="not finite"):
        panda.check_values([math.nan] * 7)
    with pytest.raises(InvalidSeed, match="panda_joint4"):
        panda.check_values([0.0] * 7)  # joint 4 upper limit is -0.0698
    named = panda.values_from_named(panda.joint_names[::-1], list(panda.mid_values()[::-1]), "seed")
    assert np.allclose(named, panda.mid_values())
    with pytest.raises(InvalidSeed, match="missing"):
        panda.values_from_named(panda.joint_names[:6], list(panda.mid_values()[:6]), "seed")


def test_so100_body_frame_named_like_locked_joint():
    so100 = load_preset("so100")
    assert "gripper" in so100.tips
    fid = so100.frame_id("gripper")
    assert so100.model.frames[fid].type == pin.FrameType.BODY


# --- hostile URDFs: structure checked before Pinocchio builds anything ----------------------------


@pytest.mark.parametrize(
    ("text", "words"),
    [
        (urdf_hostile.star(4000, "fixed"), "link count is too large: 4001 > limit 1000"),
        (urdf_hostile.chain(4000, "fixed"), "link count is too large: 4001 > limit 1000"),
        (urdf_hostile.star(1000), "link count is too large: 1001 > limit 1000"),
        (urdf_hostile.star(999), "degrees of freedom .* 999 > limit 64"),
        (urdf_hostile.star(65), "degrees of freedom .* 65 > limit 64"),
    ],
)
def test_huge_urdfs_are_refused_before_they_are_built(text, words):
    with pytest.raises(TooLarge, match=words):
        model_from_urdf("hostile", text, "l0", max_bytes=10_000_000)


def test_deep_trees_are_refused_before_they_are_built():
    deep = urdf_hostile.chain(400, "fixed")
    limits = UrdfLimits(max_links=5000, max_joints=5000)
    with pytest.raises(TooLarge, match=r"tree depth .* 257 > limit 256"):
        check_urdf_text(deep, limits)
    check_urdf_text(deep, dataclasses.replace(limits, max_depth=401))


def test_locked_joints_do_not_count_as_degrees_of_freedom():
    text = urdf_hostile.star(70)
    lock = [f"j{i}" for i in range(10)]
    check_urdf_text(text, UrdfLimits(), lock)
    off_chain = [f"j{i}" for i in range(10, 20)]  # the star's other branches: unlocked by name
    model = model_from_urdf(
        "wide", text, "l20", lock + [f"j{i}" for i in range(21, 70)], unlock=off_chain
    )
    assert model.n == 11


@pytest.mark.parametrize(
    ("text", "words"),
    [
        (urdf_hostile.cycle(), "cycle|root"),
        (urdf_hostile.two_roots(), "exactly one root"),
        (urdf_hostile.arm().replace('<child link="tool"/>', '<child link="nowhere"/>'),
         "not declared"),
        (urdf_hostile.arm().replace('<child link="tool"/>', '<child link="l1"/>'),
         "child of two joints"),
    ],
)  # fmt: skip
def test_urdfs_that_are_not_one_tree_are_refused(text, words):
    with pytest.raises(InvalidModel, match=words):
        check_urdf_text(text)


@pytest.mark.parametrize(
    ("override", "words"),
    [
        ({"xyz": "1e308 0 0"}, "more than 1000 m"),
        ({"xyz": "nan 0 0"}, "must be finite"),
        ({"xyz": "0 0"}, "3 numbers"),
        ({"rpy": "0 inf 0"}, "must be finite"),
        ({"axis": "0 0 0"}, "is zero"),
        ({"axis": "1e-9 0 0"}, "is zero"),
        ({"axis": "x y z"}, "not a list of numbers"),
        ({"limit": '<limit lower="1" upper="-1" effort="1" velocity="1"/>'}, "above upper"),
        ({"limit": '<limit lower="-1" upper="1" effort="1" velocity="-3"/>'}, "negative"),
        ({"limit": '<limit lower="-inf" upper="1" effort="1" velocity="1"/>'}, "finite"),
    ],
)
def test_unusable_numbers_are_refused_naming_the_joint(override, words):
    with pytest.raises(InvalidModel, match=words) as err:
        model_from_urdf("bad", urdf_hostile.arm(**override), "tool")
    assert "joint 'j2'" in err.value.message


def test_huge_but_bounded_origins_give_a_model_whose_poses_are_checked():
    ok = model_from_urdf("long", urdf_hostile.arm(xyz="999 0 0"), "tool")
    ok.check_kinematics()
    assert ok.reach() > 999


def test_presets_pass_the_kinematics_check(registry):
    for model in registry:
        model.check_kinematics(samples=4)
