"""Foot alignment (model.foot_align): no knee, ankle or toe under the ground after it, a
consistent pose (joints = FK of the published rotations and root), feet above the ground left
alone, a planted foot held still across windows, the scene's surfaces as ground, clear errors on
bad input; and through the sampler: published frames above the ground, hands still on their
trackers after a root lift, and old configs loading with it on."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
import pytest
import torch

from model.checkpoint import migrate_config
from model.config import RunConfig, tiny, with_overrides
from model.foot_align import (
    CHECKED_JOINTS,
    SUPPORT_RADIUS,
    AlignedFeet,
    FootContact,
    Ground,
    Method,
    Support,
    align_feet,
    ground_heights,
)
from model.metrics import foot_skating_mm
from model.rotations_np import axis_angle_to_matrix
from model.s2fusion import S2Fusion
from model.sampler import StreamingSampler, WindowRequest, publish_window, run_offline
from model.scene import Scene
from model.skeleton import forward_kinematics_np, load_body

OFFSETS = load_body("neutral").offsets
FEET = [7, 8, 10, 11]


class Pose(NamedTuple):
    """align_feet's pose arguments: local, global rotations, joints, root."""

    local: np.ndarray
    glob: np.ndarray
    joints: np.ndarray
    root: np.ndarray

    def frames(self, w: slice) -> Pose:
        return Pose(self.local[w], self.glob[w], self.joints[w], self.root[w])


def _posed(local: np.ndarray, root: np.ndarray) -> Pose:
    glob, joints = forward_kinematics_np(local, root, OFFSETS)
    return Pose(local, glob, joints, root)


def _random_poses(n: int, seed: int) -> Pose:
    """Random bodies (rotations ~0.3 rad per axis) with pelvises 0.6–1.0 m up: many feet sink."""
    rng = np.random.default_rng(seed)
    local = axis_angle_to_matrix(rng.normal(0.0, 0.3, (n, 22, 3)))
    root = np.zeros((n, 3))
    root[:, 1] = rng.uniform(0.6, 1.0, n)
    return _posed(local, root)


def _standing(n: int, toe_height: float, knee_deg: float = 25.0) -> Pose:
    """n frames of an upright body, knees bent (feet kept flat), toes `toe_height` up."""
    local = np.tile(np.eye(3), (n, 22, 1, 1))
    bend = np.deg2rad(knee_deg)
    for knee, ankle in ((4, 7), (5, 8)):
        local[:, knee] = axis_angle_to_matrix(np.array([bend, 0.0, 0.0]))
        local[:, ankle] = axis_angle_to_matrix(np.array([-bend, 0.0, 0.0]))
    _, joints = forward_kinematics_np(local, np.zeros((n, 3)), OFFSETS)
    root = np.zeros((n, 3))
    root[:, 1] = toe_height - joints[0, [10, 11], 1].min()
    return _posed(local, root)


def _fk_error(out: AlignedFeet) -> float:
    glob, joints = forward_kinematics_np(out.local, out.root, OFFSETS)
    return max(float(np.abs(joints - out.joints).max()), float(np.abs(glob - out.global_rot).max()))


@pytest.mark.parametrize("method", ["legs", "root"])
@pytest.mark.parametrize("hold", [True, False])
def test_no_leg_joint_stays_under_the_floor_and_the_pose_stays_consistent(
    method: Method, hold: bool
) -> None:
    pose = _random_poses(300, seed=0)
    floor = 0.05
    assert (pose[2][:, CHECKED_JOINTS, 1] < floor - 0.01).any(axis=1).mean() > 0.2
    out = align_feet(*pose, Ground(floor), method=method, hold=hold)
    assert out.joints[:, CHECKED_JOINTS, 1].min() >= floor - 1e-9
    assert _fk_error(out) < 1e-9  # joints = FK of the returned rotations and root
    eye = out.local @ np.swapaxes(out.local, -1, -2)
    np.testing.assert_allclose(eye, np.broadcast_to(np.eye(3), eye.shape), atol=1e-9)
    upper = [j for j in range(22) if j not in (1, 2, 4, 5, 7, 8, 10, 11)]
    np.testing.assert_array_equal(out.local[:, upper], pose[0][:, upper])  # legs only


def test_the_legs_bend_where_they_reach_and_the_root_lift_moves_the_body() -> None:
    pose = _standing(4, toe_height=-0.05)  # toes 5 cm under the floor, hips high above it
    legs = align_feet(*pose, Ground(0.0), method="legs", hold=False)
    np.testing.assert_array_equal(legs.root, pose[3])  # the root (and head) stays
    np.testing.assert_allclose(legs.joints[:, [10, 11], 1], 0.0, atol=1e-9)  # toes on the floor
    assert not np.allclose(legs.local[:, [4, 5]], pose[0][:, [4, 5]])  # the knees bent
    np.testing.assert_array_equal(legs.joints[:, 15], pose[2][:, 15])
    lift = align_feet(*pose, Ground(0.0), method="root")
    np.testing.assert_allclose(lift.root[:, 1] - pose[3][:, 1], 0.05, atol=1e-9)
    np.testing.assert_array_equal(lift.local, pose[0])  # rotations untouched


def test_feet_above_the_floor_are_untouched() -> None:
    pose = _standing(20, toe_height=0.3)  # well above: neither under the floor nor in contact
    methods: tuple[Method, ...] = ("legs", "root")
    for method in methods:
        out = align_feet(*pose, Ground(0.0), method=method)
        for got, want in zip((out.local, out.global_rot, out.joints, out.root), pose, strict=True):
            np.testing.assert_array_equal(got, want)
    assert not align_feet(*pose, Ground(0.0)).contact.held.any()


def _sliding(n: int, speed: float = 0.1) -> Pose:
    """A standing body whose feet slide along the floor at `speed` m/s (the root moves)."""
    local, _, _, root = _standing(n, toe_height=0.01)
    root = root.copy()
    root[:, 0] += speed * np.arange(n) / 30.0
    return _posed(local, root)


def test_the_contact_hold_plants_a_sliding_foot_across_windows() -> None:
    pose = _sliding(30)  # 0.1 m/s for 1 s: within the hold's reach
    free = align_feet(*pose, Ground(0.0), hold=False)
    held = align_feet(*pose, Ground(0.0))
    assert foot_skating_mm(free.joints) > 1.0
    assert foot_skating_mm(held.joints) < 0.1 * foot_skating_mm(free.joints)
    ankles = held.joints[:, [7, 8]][..., [0, 2]]
    np.testing.assert_allclose(ankles, np.broadcast_to(ankles[:1], ankles.shape), atol=1e-6)
    assert held.contact.held.all()
    assert _fk_error(held) < 1e-9
    # Windows of 4 frames, the state carried from each to the next: the same frames.
    state, parts = None, []
    for s in range(0, 30, 4):
        w = slice(s, s + 4)
        out = align_feet(*pose.frames(w), Ground(0.0), state)
        state = out.contact
        parts.append(out.joints)
    np.testing.assert_allclose(np.concatenate(parts), held.joints, atol=1e-12)


def test_a_lifted_foot_is_let_go_smoothly() -> None:
    pose = _sliding(30)
    local, _, _, root = pose
    root = root.copy()
    root[15:, 1] += np.linspace(0.0, 0.3, 15)  # the body rises: the feet leave the floor
    out = align_feet(*_posed(local, root), Ground(0.0))
    assert not out.contact.held.any() and (out.contact.weight == 0).all()
    step = np.linalg.norm(np.diff(out.joints[:, 7][:, [0, 2]], axis=0), axis=-1)
    assert step.max() < 0.05  # no jump back to where the foot is predicted
    _, free = forward_kinematics_np(local, root, OFFSETS)
    np.testing.assert_allclose(out.joints[-1, 7], free[-1, 7], atol=1e-9)  # caught up


def test_the_ground_is_the_surface_under_the_foot() -> None:
    rng = np.random.default_rng(0)
    top = np.column_stack(
        [rng.uniform(-0.5, 0.5, 2000), np.full(2000, 0.3), rng.uniform(-0.5, 0.5, 2000)]
    )
    ground = Ground(0.0, top)
    query = np.array([[0.0, 0.25, 0.0], [0.0, 0.1, 0.0], [2.0, -0.1, 0.0], [0.0, 0.31, 0.0]])
    # Inside the box top: its height; far under it (overhead): the floor; beside it: the floor.
    np.testing.assert_allclose(ground_heights(ground, query), [0.3, 0.0, 0.0, 0.3])
    local, _, _, root = _standing(2, toe_height=0.25)
    out = align_feet(*_posed(local, root), ground, hold=False)  # toes 5 cm into the box top
    assert out.joints[:, [7, 8, 10, 11], 1].min() >= 0.3 - 1e-9


def test_support_keeps_horizontal_surfaces_above_the_floor_near_the_heads() -> None:
    floor = np.column_stack([np.linspace(-1, 1, 50), np.zeros(50), np.zeros(50)])
    step = np.array([[0.2, 0.2, 0.0], [3.0, 0.2, 0.0]])  # one near the head, one far away
    wall = np.array([[0.3, 0.5, 0.0]])
    points = np.concatenate([floor, step, wall])
    normals = np.zeros_like(points)
    normals[:52, 1] = 1.0
    normals[52:, 0] = 1.0  # the wall faces sideways
    scene = Scene(points=points, floor_height=0.0, normals=normals)
    ground = Support.of(scene).near(np.array([[0.0, 1.6, 0.0]]))
    assert ground.floor == 0.0 and ground.points is not None
    np.testing.assert_allclose(ground.points, [[0.2, 0.2, 0.0]])
    assert Support.of(None).near(np.zeros((1, 3))).points is None


def test_bad_input_is_refused() -> None:
    pose = _standing(3, toe_height=0.0)
    local, glob, joints, root = pose
    with pytest.raises(ValueError, match="local"):
        align_feet(local[:, :21], glob, joints, root, Ground(0.0))
    with pytest.raises(ValueError, match="root"):
        align_feet(local, glob, joints, root[:2], Ground(0.0))
    with pytest.raises(ValueError, match="joints"):
        align_feet(local, glob, joints[..., :2], root, Ground(0.0))
    with pytest.raises(ValueError, match="method"):
        align_feet(*pose, Ground(0.0), method="hips")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="fps"):
        align_feet(*pose, Ground(0.0), fps=0.0)
    with pytest.raises(ValueError, match="points"):
        Ground(0.0, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="finite"):
        Ground(float("nan"))
    with pytest.raises(ValueError, match="anchor"):
        FootContact(np.zeros(2, bool), np.zeros(2), np.zeros(2), np.zeros((2, 3)))


# --- through the sampler -------------------------------------------------------------------------


def _model(align_feet: bool = True) -> S2Fusion:
    """A tiny untrained model: its poses are arbitrary, so legs go anywhere."""
    torch.manual_seed(0)
    run = tiny()
    cfg = dataclasses.replace(run.model, use_scene=False)
    sampling = dataclasses.replace(run.sampler.unguided(), align_feet=align_feet)
    return S2Fusion(cfg, sampling).eval()


def _walking(t: int) -> tuple[np.ndarray, np.ndarray]:
    pos = np.tile(np.array([[0.0, 1.6, 0.0], [0.3, 1.0, 0.1], [-0.3, 1.0, 0.1]]), (t, 1, 1))
    pos[:, :, 2] += (0.5 * np.arange(t) / 30.0)[:, None]
    quat = np.tile(np.array([0.0, 0.0, 0.0, 1.0]), (t, 3, 1))
    return pos.astype(np.float32), quat.astype(np.float32)


FLOOR, STEP = 1.6, 1.7  # at the tracked head: the arbitrary poses' legs reach below it
STEP_X, STEP_Z = (-1.0, 1.0), (0.2, 1.0)  # the step's footprint, under part of the path


def _raised_floor() -> Scene:
    rng = np.random.default_rng(0)
    n, m = 8000, 3000
    floor = np.column_stack([rng.uniform(-2, 2, n), np.full(n, FLOOR), rng.uniform(-2, 2, n)])
    step = np.column_stack([rng.uniform(*STEP_X, m), np.full(m, STEP), rng.uniform(*STEP_Z, m)])
    return Scene(points=np.concatenate([floor, step]).astype(np.float32), floor_height=FLOOR)


def test_published_frames_have_no_foot_under_the_ground_and_are_fk_consistent() -> None:
    pos, quat = _walking(24)
    scene = _raised_floor()
    off = run_offline(_model(align_feet=False), pos, quat, scene, seed=0)
    assert (off.joints[:, FEET, 1] < FLOOR - 0.05).any(axis=1).mean() > 0.3  # the switch matters
    on = run_offline(_model(), pos, quat, scene, seed=0)
    legs = on.joints[:, CHECKED_JOINTS]
    assert legs[..., 1].min() >= FLOOR - 1e-5
    # Well inside the step's footprint (away from its edges, where the support radius blurs it).
    m = SUPPORT_RADIUS + 0.01
    x, z = legs[..., 0], legs[..., 2]
    inside = (x > STEP_X[0] + m) & (x < STEP_X[1] - m) & (z > STEP_Z[0] + m) & (z < STEP_Z[1] - m)
    assert inside.sum() > 5
    assert legs[inside, 1].min() >= STEP - 1e-5
    _, fk = forward_kinematics_np(on.local_rot, on.root, OFFSETS)
    np.testing.assert_allclose(on.joints, fk, atol=1e-4)


def _upright_motion(window: int) -> torch.Tensor:
    """(N, 132): every rotation the identity (an upright rest pose in the window frame)."""
    six = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    return six.repeat(window, 22)


def _switched(request: WindowRequest, *, hands: bool, feet: bool) -> WindowRequest:
    """The request with the sampler's align_hands / align_feet switches set as given (what
    `publish_window` reads)."""
    sampling = dataclasses.replace(request.key.sampling, align_hands=hands, align_feet=feet)
    return dataclasses.replace(request, key=request.key._replace(sampling=sampling))


def test_the_hands_are_aligned_after_the_root_lift() -> None:
    model = _model()
    sampler = StreamingSampler(model, seed=0)
    pos, quat = _walking(8)
    pos[:, 0, 1] = 0.3  # head 0.3 m up: an upright body's hips under the floor, only a lift helps
    for t in range(8):
        sampler.add(pos[t], quat[t])
    request = sampler.prepare()
    assert request is not None
    motion = _upright_motion(model.cfg.window)
    lifted = publish_window(model, _switched(request, hands=False, feet=True), motion)
    unlifted = publish_window(model, _switched(request, hands=False, feet=False), motion)
    assert (lifted.root[:, 1] > unlifted.root[:, 1] + 0.3).all()  # the root did rise
    # Trackers the lifted arms reach: a little towards each shoulder from the lifted wrist.
    wrists, shoulders = lifted.joints[:, [20, 21]], lifted.joints[:, [16, 17]]
    targets = (wrists + 0.2 * (shoulders - wrists)).astype(np.float32)
    request = dataclasses.replace(request, wrists_world=targets)
    both = publish_window(model, _switched(request, hands=True, feet=True), motion)
    np.testing.assert_allclose(both.joints[:, [20, 21]], targets, atol=1e-5)
    assert both.joints[:, CHECKED_JOINTS, 1].min() >= -1e-5
    _, fk = forward_kinematics_np(both.local_rot, both.root, OFFSETS)
    np.testing.assert_allclose(both.joints, fk, atol=1e-4)
    assert both.feet is not None
    assert len(sampler.commit(request, both)) == request.n_new


def test_configs_without_the_field_load_with_it_on_and_it_can_be_switched_off() -> None:
    run = tiny()
    data = run.to_dict()
    del data["sampler"]["align_feet"]
    assert RunConfig.from_dict(data).sampler.align_feet is True
    # A version-1 (flat) config from before the field, as an old checkpoint stores it.
    old = dataclasses.asdict(run.model) | {"stride": 4, "train": dataclasses.asdict(run.train)}
    old["diffusion"] |= {"steps": 3, "t_start": 40}
    assert RunConfig.from_dict(migrate_config(old)).sampler.align_feet is True
    assert with_overrides(run.sampler, ["align_feet=false"]).align_feet is False
    assert with_overrides(run, ["sampler.align_feet=false"]).sampler.align_feet is False
