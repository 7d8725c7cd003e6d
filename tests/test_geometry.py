"""shared/geometry.py: the one rotation-vector <-> quaternion conversion (the executor's UR poses and the policy
loop's axis-angle actions and states both use it)."""

from __future__ import annotations

import math

import numpy as np

from shared.geometry import quat_angle, quat_from_axis_angle, quat_to_rotvec, rotvec_to_quat


def test_rotation_vectors_and_quaternions_round_trip_with_the_short_angle():
    rng = np.random.default_rng(3)
    for _ in range(50):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0.0, math.pi)
        q = quat_from_axis_angle(axis, angle)
        r = quat_to_rotvec(q)
        np.testing.assert_allclose(r, axis * angle, atol=1e-12)
        assert quat_angle(rotvec_to_quat(r), q) < 1e-7
        # -q is the same rotation; a quaternion need not be unit: the same vector either way
        np.testing.assert_allclose(quat_to_rotvec(-3.0 * q), r, atol=1e-12)
    # A turn of more than pi comes back as the shorter turn the other way.
    x = np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(
        quat_to_rotvec(quat_from_axis_angle(x, 1.5 * math.pi)), -0.5 * math.pi * x, atol=1e-12
    )
    np.testing.assert_array_equal(quat_to_rotvec([0.0, 0.0, 0.0, 1.0]), np.zeros(3))
    np.testing.assert_array_equal(rotvec_to_quat(np.zeros(3)), [0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(quat_to_rotvec(rotvec_to_quat([0.0, 1e-9, 0.0])), [0.0, 1e-9, 0.0], atol=1e-20)
