"""Quaternion maths: identities, conversions in every Euler order, interpolation and the wire codec."""

import numpy as np
import pytest

from orient2_core.model import quat

RNG = np.random.default_rng(7)


def random_quats(n: int) -> np.ndarray:
    return quat.normalize(RNG.normal(size=(n, 4)))


def test_multiply_matches_matrix_product_and_rotate():
    p, q = random_quats(200), random_quats(200)
    m = quat.to_matrix(quat.multiply(p, q))
    np.testing.assert_allclose(m, quat.to_matrix(p) @ quat.to_matrix(q), atol=1e-12)
    v = RNG.normal(size=(200, 3))
    np.testing.assert_allclose(quat.rotate(p, v), np.einsum("nij,nj->ni", quat.to_matrix(p), v), atol=1e-12)
    # q ⊗ q* is the identity
    np.testing.assert_allclose(quat.multiply(p, quat.conjugate(p)), quat.identity((200,)), atol=1e-12)


def test_leading_shapes_broadcast():
    p = random_quats(12).reshape(3, 4, 4)
    assert quat.multiply(p, quat.identity()).shape == (3, 4, 4)
    assert quat.to_matrix(p).shape == (3, 4, 3, 3)
    assert quat.to_euler(p, "ZXY").shape == (3, 4, 3)


def test_matrix_round_trip_including_half_turns():
    q = np.concatenate([random_quats(500), [[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [1, 0, 0, 0]]])
    back = quat.from_matrix(quat.to_matrix(q))
    assert np.all(quat.angle_between(q, back) < 1e-7)


@pytest.mark.parametrize("order", quat.EULER_ORDERS)
def test_euler_definition_and_round_trip(order):
    angles = RNG.uniform(-180, 180, size=(1000, 3))
    q = quat.from_euler(angles, order)
    # BVH meaning: R = R_a0 @ R_a1 @ R_a2 with each axis as listed
    axes = {"X": 0, "Y": 1, "Z": 2}
    expected = np.eye(3)
    for col, axis in enumerate(order):
        expected = expected @ quat.to_matrix(quat.from_axis_angle(np.eye(3)[axes[axis]], np.radians(angles[:, col])))
    np.testing.assert_allclose(quat.to_matrix(q), expected, atol=1e-12)
    back = quat.to_euler(q, order)
    assert np.all(np.abs(back[:, 1]) <= 90 + 1e-9)
    assert np.all(quat.angle_between(quat.from_euler(back, order), q) < 1e-7)


@pytest.mark.parametrize("order", quat.EULER_ORDERS)
def test_euler_gimbal_lock_still_reproduces_rotation(order):
    angles = np.array([[30.0, 90.0, -20.0], [-75.0, -90.0, 40.0], [10.0, 89.99999999, 5.0]])
    q = quat.from_euler(angles, order)
    back = quat.to_euler(q, order)
    assert np.all(quat.angle_between(quat.from_euler(back, order), q) < 1e-6)


def test_exact_degrees_survive():
    q = quat.from_euler([[90.0, 0.0, 0.0], [0.0, 45.0, 0.0], [0.0, 0.0, -30.0]], "ZXY")
    np.testing.assert_allclose(quat.to_euler(q, "ZXY"), [[90, 0, 0], [0, 45, 0], [0, 0, -30]], atol=1e-10)


def test_bad_order_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown Euler order"):
        quat.from_euler([0, 0, 0], "XXY")


def test_rotvec_round_trip_and_small_angles():
    rv = RNG.normal(size=(300, 3))
    rv *= np.minimum(1.0, 3.0 / np.linalg.norm(rv, axis=-1, keepdims=True))
    np.testing.assert_allclose(quat.to_rotvec(quat.from_rotvec(rv)), rv, atol=1e-10)
    tiny = np.array([[1e-12, 0, 0]])
    np.testing.assert_allclose(quat.to_rotvec(quat.from_rotvec(tiny)), tiny, atol=1e-20)


def test_constant_rotation_integrates():
    # 90°/s about z for 1 s in 256 steps gives 90°.
    step = quat.from_rotvec(np.array([0, 0, np.radians(90.0) / 256]))
    q = quat.identity()
    for _ in range(256):
        q = quat.multiply(q, step)
    assert np.degrees(quat.angle_between(q, quat.from_axis_angle([0, 0, 1], np.pi / 2))) < 1e-9


def test_slerp_and_resample():
    p = quat.identity()
    q = quat.from_axis_angle([0, 1, 0], np.radians(100))
    mid = quat.slerp(p, q, 0.25)
    np.testing.assert_allclose(np.degrees(quat.angle_between(p, mid)), 25.0, atol=1e-9)
    # shorter arc even when the sign is flipped
    np.testing.assert_allclose(np.degrees(quat.angle_between(p, quat.slerp(p, -q, 0.5))), 50.0, atol=1e-9)
    times = np.arange(5) / 4.0
    track = quat.from_axis_angle([0, 0, 1], np.radians(40 * np.arange(5)))
    out = quat.resample(track, times, np.array([-1.0, 0.125, 0.5, 2.0]))
    np.testing.assert_allclose(np.degrees(quat.to_rotvec(out)[:, 2]), [0, 20, 80, 160], atol=1e-9)


def test_make_continuous_flips_signs():
    q = random_quats(50)
    signs = RNG.choice([-1.0, 1.0], size=(50, 1))
    smooth = quat.make_continuous(quat.slerp(q[:1], q[1:2], np.linspace(0, 1, 50)) * signs)
    assert np.all(np.sum(smooth[1:] * smooth[:-1], axis=-1) >= 0)


def test_int16_codec_precision_and_sign():
    q = random_quats(2000)
    raw = quat.encode_int16(q)
    assert raw.dtype == np.int16 and np.all(raw[:, 0] >= 0)
    err = np.degrees(quat.angle_between(q, quat.decode_int16(raw)))
    assert err.max() < 0.01  # 1/32767 per component is about 0.004°
    np.testing.assert_array_equal(quat.encode_int16([1.0, 0, 0, 0]), [32767, 0, 0, 0])


def test_normalize_zero_is_identity():
    np.testing.assert_array_equal(quat.normalize(np.zeros((2, 4))), quat.identity((2,)))


def test_cross_is_numpys_cross_to_the_bit_with_broadcasting():
    for sa, sb in (((1000, 3), (1000, 3)), ((50, 1, 3), (50, 2, 3)), ((7, 3), (3,)), ((3,), (3,)), ((4, 5, 3), (5, 3))):
        a = RNG.normal(size=sa) * 10.0 ** RNG.uniform(-6, 6, size=sa)
        b = RNG.normal(size=sb)
        ours, ref = quat.cross(a, b), np.cross(a, b)
        assert ours.shape == ref.shape
        np.testing.assert_array_equal(ours, ref)
    np.testing.assert_array_equal(quat.cross(np.array([1.0, 0, 0]), np.array([0.0, 1, 0])), [0, 0, 1])


def test_arc_takes_each_direction_onto_the_other_by_the_shortest_rotation() -> None:
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    q = quat.arc(a, b)
    ua, ub = a / np.linalg.norm(a, axis=1, keepdims=True), b / np.linalg.norm(b, axis=1, keepdims=True)
    np.testing.assert_allclose(quat.rotate(q, ua), ub, atol=1e-12)
    # the shortest: its angle is the angle between the directions, about their common perpendicular
    np.testing.assert_allclose(quat.angle_between(q, quat.identity()), np.arccos(np.sum(ua * ub, axis=1)), atol=1e-9)
    np.testing.assert_allclose(np.sum(q[:, 1:] * a, axis=1), 0.0, atol=1e-12)
    # broadcasting, and identity where there is no direction or no shortest rotation
    assert quat.arc(a[:, None], b[None, :5]).shape == (50, 5, 4)
    np.testing.assert_array_equal(quat.arc([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0], [-2.0, 0.0, 0.0]]),
                                  [quat.identity(), quat.identity()])
