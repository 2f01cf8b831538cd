import copy
import math

import numpy as np
import pytest
import torch

from torchhand.model.hand import HandModel, euler_xyz_to_matrix, fk_channels
from torchhand.model.layout import DOF_NAMES, JOINT_NAMES, NUM_SPHERES, SPHERES_PER_PART


def random_poses(model, n, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    lim = model.limits.to(dtype)
    th = lim[:, 0] + torch.rand(n, 26, generator=g, dtype=dtype) * (lim[:, 1] - lim[:, 0])
    th[:, :3] = torch.randn(n, 3, generator=g, dtype=dtype) * 100 + torch.tensor([0, 0, 400.0], dtype=dtype)
    th[:, 3:6] = (torch.rand(n, 3, generator=g, dtype=dtype) * 2 - 1) * math.pi
    return th


def test_layout_counts(model):
    assert len(DOF_NAMES) == 26 and len(JOINT_NAMES) == 21
    assert NUM_SPHERES == 48 and SPHERES_PER_PART["thumb"] == 8 and SPHERES_PER_PART["palm"] == 16
    owners = [n.split("_")[0] for n in model.sphere_names]
    assert {o: owners.count(o) for o in set(owners)} == SPHERES_PER_PART


def test_fast_fk_matches_pytorch_kinematics(model):
    """The vectorised path and pytorch-kinematics' FK agree to 1e-4 mm on 1,000 random poses (float64;
    in float32 rounding of ~400 mm coordinates alone is ~3e-5 mm, so we allow 1e-3 there)."""
    md = copy.deepcopy(model).double()
    th = random_poses(md, 1000)
    c, j = md(th)
    c_ref, j_ref = md.forward_reference(th)
    assert (c - c_ref).abs().max() < 1e-4
    assert (j - j_ref).abs().max() < 1e-4
    c32, j32 = model(th.float())
    assert (c32.double() - c_ref).abs().max() < 1e-3


def test_fast_fk_without_joints_gives_the_same_centres(model):
    """The ICP step's FK (``joints=False``: the 48 centres' constants only) gives the full FK's centres to
    the last bit: the same operations on a subset of the points."""
    th = random_poses(model, 64, dtype=torch.float32).T
    k = model.fk_constants()
    c, j = fk_channels(th, k, model.scale)
    c48, none = fk_channels(th, k, model.scale, joints=False)
    assert none is None and j.shape == (3, 21, 64)
    assert torch.equal(c48, c)


def test_bones_match_msra_subject1(model):
    """At scale 1.1 the model's bone lengths are the dataset's (torchhand/assets/msra14_subject1/README.md's table, mm)."""
    j = model.joints(torch.zeros(1, 26))[0]
    length = lambda a, b: float((j[a] - j[b]).norm())
    assert length(0, 1) == pytest.approx(69.0, abs=0.1)  # wrist -> index mcp
    assert length(1, 2) == pytest.approx(30.8, abs=0.1)
    assert length(5, 6) == pytest.approx(36.3, abs=0.1)  # middle mcp -> pip
    assert length(13, 14) == pytest.approx(23.1, abs=0.1)  # little mcp -> pip
    assert length(18, 19) == pytest.approx(22.0, abs=0.1)  # thumb pip -> dip
    assert length(1, 13) == pytest.approx(65.4, abs=0.1)  # index-little mcp spacing


def test_scale_is_global(model):
    th = random_poses(model, 20, dtype=torch.float32)
    th[:, :3] = 0
    c1, j1 = model(th, scale=1.0)
    c2, j2 = model(th, scale=0.9)
    assert torch.allclose(c2, 0.9 * c1, atol=1e-4) and torch.allclose(j2, 0.9 * j1, atol=1e-4)
    assert torch.allclose(model.with_scale(0.9).radii, 0.9 / 1.1 * model.radii)


def test_clamp_and_rest_pose(model):
    th = torch.full((2, 26), 100.0)
    c = model.clamp(th)
    assert torch.equal(c[0], torch.minimum(th[0], model.limits[:, 1]))
    assert torch.equal(model.clamp(-th)[0], torch.maximum(-th[0], model.limits[:, 0]))
    rest = model.rest_pose()
    _, j = model(rest[None])
    # palm toward the camera, fingers up in the image: tips above (smaller y than) the wrist
    assert torch.all(j[0, [4, 8, 12, 16], 1] < j[0, 0, 1] - 60)
    # right hand seen palm-on: thumb tip to the right of the little tip
    assert j[0, 20, 0] > j[0, 16, 0]


def test_flexion_curls_toward_palm(model):
    """Positive flexion moves the fingertip toward the palm side (away from the back, -z of the palm
    frame; with the palm facing the camera that is toward the camera)."""
    rest = model.rest_pose()[None]
    bent = rest.clone()
    bent[0, 7] = bent[0, 8] = 1.0  # index mcp_flex, pip
    j0, j1 = model.joints(rest)[0], model.joints(bent)[0]
    assert j1[4, 2] < j0[4, 2] - 20


def test_euler_matches_scipy():
    from scipy.spatial.transform import Rotation

    a = torch.tensor([[0.3, -0.7, 1.2]], dtype=torch.float64)
    ref = Rotation.from_euler("XYZ", a[0].numpy()).as_matrix()
    assert np.allclose(euler_xyz_to_matrix(a)[0].numpy(), ref, atol=1e-12)


def test_bad_theta_shape(model):
    with pytest.raises(ValueError, match="shape"):
        model(torch.zeros(26))


def test_fk_constants_computed_inside_jvp_are_not_cached():
    """A first FK inside ``torch.func.jvp`` (as the particles-first Gauss-Newton step on ``Cost`` does)
    must not leave the transform's wrappers in the model's constant cache: the model still deep-copies,
    and the FK afterwards equals a fresh model's, bitwise."""
    m = HandModel(scale=1.1)
    theta = torch.zeros(3, 26)
    theta[:, 2] = 400.0
    theta[:, 6::4] = torch.tensor([0.1, -0.2, 0.3])[:, None]
    _, tangent = torch.func.jvp(lambda t: m.joints(t), (theta,), (torch.ones_like(theta),))
    assert torch.isfinite(tangent).all() and tangent.abs().max() > 0
    copied = copy.deepcopy(m)  # failed with "Cannot access storage of TensorWrapper"
    assert torch.equal(copied.joints(theta), HandModel(scale=1.1).joints(theta))
    assert torch.equal(m.joints(theta), HandModel(scale=1.1).joints(theta))
