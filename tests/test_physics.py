"""Equations of motion: the autodiff derivation against the hand-derived numpy one."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ndsweep
from ndsweep.model.equilibrium import equilibrium, static_forces
from ndsweep.model.geometry import floor_penetration
from ndsweep.model.physics import accelerations, accelerations_lagrange, generalized_forces

from . import reference as ref
from .helpers import H_HIGH, ref_cart

_acc = jax.jit(lambda y, p, torque, contact: accelerations(0.0, y, p, torque, contact))


def to_nd(y, cart):
    b, tu = cart.wheelbase, cart.units.time
    return jnp.asarray([y[0], y[1] / b, y[2] * tu, y[3] * tu / b])


@pytest.mark.parametrize("contact", [True, False])
@pytest.mark.parametrize("clamp", [False, True])
def test_accelerations_match_hand_derivation(cart, contact, clamp):
    rng = np.random.default_rng(1)
    P = ref_cart(cart, clamp)
    p = ndsweep.to_groups(cart, H_HIGH, clamp_floor=clamp)
    for _ in range(20):
        y = np.array(
            [rng.uniform(1.7, 2.3), rng.uniform(-1e-3, 5e-3), rng.normal(0, 1), rng.normal(0, 0.05)]
        )
        torque = rng.uniform(0, 6)
        a_ref = ref.rhs(0.0, y, P, H_HIGH, lambda t, tq=torque: tq, contact)[2:]
        a = np.asarray(_acc(to_nd(y, cart), p, torque / cart.units.torque, contact))
        tu = cart.units.time
        np.testing.assert_allclose(a[0] / tu**2, a_ref[0], rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(a[1] * cart.wheelbase / tu**2, a_ref[1], rtol=1e-10, atol=1e-9)


_acc_lagrange = jax.jit(
    lambda y, p, torque, contact: accelerations_lagrange(0.0, y, p, torque, contact)
)


@pytest.mark.parametrize("clamp", [0.0, 1.0])
def test_closed_form_equals_autodiff_lagrangian(groups, clamp):
    """The closed-form accelerations used for speed equal Lagrange's equations obtained by
    automatic differentiation of the geometry (a separate derivation)."""
    rng = np.random.default_rng(2)
    for p in groups.values():
        p = p.replace(clamp_floor=clamp, D=rng.uniform(0.5, 3.0))
        for _ in range(25):
            y = jnp.asarray(
                [
                    rng.uniform(1.6, 2.4),
                    rng.uniform(-0.002, 0.01),
                    rng.normal(0, 1),
                    rng.normal(0, 0.1),
                ]
            )
            torque, contact = rng.uniform(0, 0.08), bool(rng.integers(2))
            np.testing.assert_allclose(
                np.asarray(_acc(y, p, torque, contact)),
                np.asarray(_acc_lagrange(y, p, torque, contact)),
                rtol=1e-11,
                atol=1e-11,
            )


def test_equilibrium_is_at_rest_in_contact(cart, groups):
    for h, p in groups.items():
        q, res = equilibrium(p, p.preload_mgb)
        assert float(res) < 1e-12
        assert float(floor_penetration(q, p)) > 0  # resting on the floor
        assert 0 < float(q[1])  # the tire is pressed against the corner
        y = jnp.concatenate([q, jnp.zeros(2)])
        acc = accelerations(0.0, y, p, p.preload_mgb, True)
        np.testing.assert_allclose(np.asarray(acc), 0.0, atol=1e-10)
        q_ref = ref.equilibrium(ref_cart(cart), h)
        np.testing.assert_allclose(float(q[0]), q_ref[0], rtol=1e-9)
        np.testing.assert_allclose(float(q[1]) * cart.wheelbase, q_ref[1], rtol=1e-6)


def test_static_forces_closed_form(cart):
    """The closed-form rest forces used by the equilibrium equal the autodiff ones."""

    p = ndsweep.to_groups(cart, H_HIGH).replace(stiffening=20.0)
    rng = np.random.default_rng(4)
    for _ in range(10):
        q = jnp.array([rng.uniform(1.7, 2.4), rng.uniform(-1e-3, 5e-3)])
        y = jnp.concatenate([q, jnp.zeros(2)])
        np.testing.assert_allclose(
            static_forces(q, p, 0.03), generalized_forces(0.0, y, p, 0.03, True), atol=1e-12
        )
