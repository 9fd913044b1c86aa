"""deepi2p.geometry.transforms: random poses, SE(3) exp and log, inverses, upright poses."""

import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from deepi2p.geometry import invert, random_se3, random_yaw_pose, se3_exp, se3_log


def test_random_se3_draws_each_angle_about_its_own_axis_and_fills_its_ranges():
    g = lambda: torch.Generator().manual_seed(7)  # noqa: E731
    n = 2000
    # one axis at a time: the rotation about axis i leaves that axis fixed
    for axis, rotation_range in ((0, (1.0, 0.0, 0.0)), (1, (0.0, 1.0, 0.0)), (2, (0.0, 0.0, 1.0))):
        G = random_se3(n, rotation_range, (0.0, 0.0, 0.0), generator=g(), dtype=torch.float64)
        R = G[:, :3, :3]
        assert torch.allclose(R[:, axis, axis], torch.ones(n, dtype=torch.float64)), axis
        angle = torch.acos(((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
        assert angle.max() <= 1.0 + 1e-9 and angle.max() > 0.95, axis  # |angle| uniform in [0, 1]
        assert torch.allclose(G[:, :3, 3], torch.zeros(n, 3, dtype=torch.float64))
    # yaw (y) applied after pitch (x): R = R_y(yaw) @ R_x(pitch) @ R_z(roll)
    G = random_se3(n, (0.5, 1.0, 0.0), (0.0, 0.0, 0.0), generator=g(), dtype=torch.float64)
    R = G[:, :3, :3]
    pitch = torch.asin(-R[:, 1, 2])
    yaw = torch.atan2(R[:, 0, 2], R[:, 2, 2])
    assert torch.allclose(R[:, 1, 0], torch.zeros(n, dtype=torch.float64), atol=1e-12)
    assert pitch.abs().max() <= 0.5 + 1e-9 and yaw.abs().max() <= 1.0 + 1e-9
    assert pitch.min() < -0.45 and pitch.max() > 0.45 and yaw.min() < -0.95 and yaw.max() > 0.95
    # translations uniform in [-r, r] per axis
    G = random_se3(n, (0.0, 0.0, 0.0), (1.0, 0.0, 3.0), generator=g())
    t = G[:, :3, 3]
    assert G.dtype == torch.float32 and torch.equal(t[:, 1], torch.zeros(n))
    for axis, r in ((0, 1.0), (2, 3.0)):
        assert t[:, axis].abs().max() <= r and t[:, axis].min() < -0.95 * r and t[:, axis].max() > 0.95 * r
        assert abs(t[:, axis].mean().item()) < 0.1 * r
    # seeded: the same generator state gives the same poses, another seed others
    assert torch.equal(random_se3(4, generator=g()), random_se3(4, generator=g()))
    assert not torch.equal(random_se3(4, generator=g()), random_se3(4, generator=torch.Generator().manual_seed(8)))
    assert random_se3(3, dtype=torch.float64).dtype == torch.float64


def test_se3_log_keeps_the_batch_shape():
    G = random_se3(6, generator=torch.Generator().manual_seed(1), dtype=torch.float64).reshape(2, 3, 4, 4)
    xi = se3_log(G)
    assert xi.shape == (2, 3, 6)
    assert torch.allclose(xi.reshape(6, 6), se3_log(G.reshape(6, 4, 4)))
    assert se3_log(G[0, 0]).shape == (6,)


vectors = st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6)


@settings(max_examples=50, deadline=None)
@given(vectors)
def test_se3_exp_log_round_trip(xi):
    xi = torch.tensor(xi)
    # keep the rotation angle below pi, where log is unique
    xi[3:] = xi[3:] * (3.0 / max(3.0, float(xi[3:].norm()) + 1e-6))
    G = se3_exp(xi)
    assert torch.allclose(se3_exp(se3_log(G)), G, atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_inverse_composes_to_identity(seed):
    G = random_se3(4, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    assert torch.allclose(invert(G) @ G, torch.eye(4).expand(4, 4, 4), atol=1e-10)


def test_random_yaw_pose_stays_in_range_and_is_seeded():
    G = random_yaw_pose(
        256, yaw_range=math.pi, translation_range=(10.0, 0.0, 10.0), generator=torch.Generator().manual_seed(0)
    )
    assert G[:, :3, 3].abs().max() <= 10.0 and G[:, 1, 3].abs().max() == 0
    assert torch.allclose(G[:, 1, :3], torch.tensor([0.0, 1.0, 0.0]).expand(256, 3).to(G.dtype))
    again = random_yaw_pose(256, generator=torch.Generator().manual_seed(0))
    assert torch.equal(G, again)
    # the yaws and translations spread over their whole ranges
    yaw = torch.atan2(G[:, 0, 2], G[:, 2, 2])
    assert yaw.min() < -0.9 * math.pi and yaw.max() > 0.9 * math.pi and yaw.mean().abs() < 0.4
    for axis in (0, 2):
        assert G[:, axis, 3].min() < -9.0 and G[:, axis, 3].max() > 9.0


def test_upright_pose_keeps_yaw_and_horizontal_centre_and_drops_the_rest():
    from deepi2p.geometry import upright_pose

    g = torch.Generator().manual_seed(0)
    flat = random_yaw_pose(6, math.pi, (5.0, 0.0, 5.0), generator=g)
    assert torch.allclose(upright_pose(flat), flat, atol=1e-5)  # a 2D pose is its own
    tilted = random_se3(6, (0.3, math.pi, 0.3), (5.0, 2.0, 5.0), generator=g).detach()
    up = upright_pose(tilted)
    R, Ru = tilted[:, :3, :3], up[:, :3, :3]
    assert torch.allclose(Ru[:, 1], Ru.new_tensor([0.0, 1.0, 0.0]).expand(6, 3), atol=1e-6)  # level
    # the camera's forward axis seen from above points the same way
    forward, forward_up = R[:, 2, [0, 2]], Ru[:, 2, [0, 2]]
    cosine = (forward * forward_up).sum(-1) / forward.norm(dim=-1)
    assert torch.allclose(cosine, torch.ones_like(cosine), atol=1e-5)
    centre = -(R.transpose(1, 2) @ tilted[:, :3, 3:])[..., 0]
    centre_up = -(Ru.transpose(1, 2) @ up[:, :3, 3:])[..., 0]
    assert torch.allclose(centre_up[:, [0, 2]], centre[:, [0, 2]], atol=1e-5) and centre_up[:, 1].abs().max() < 1e-6
