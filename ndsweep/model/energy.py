"""Energies of the elastic-wheel model (docs/model.md, "Energies and forces", "Energy
stop"), over m g b."""

from __future__ import annotations

import jax.numpy as jnp

from ..types import Contact, Coords, Scalar, ScalarArray, State
from .geometry import _rate, centre_of_mass, floor_penetration, platform_angle
from .groups import Groups


def radial_spring_energy(c: Scalar, p: Groups) -> ScalarArray:
    """The integral of `radial_spring` from 0 to c, over m g b."""
    return 0.5 * p.K * c**2 + p.K * p.stiffening * jnp.maximum(c, 0.0) ** 3 / (3.0 * p.r)


def kinetic_energy(y: State, p: Groups) -> ScalarArray:
    """T = (1/2) |dB/dt|^2 + (1/2) I alpha_dot^2 + (1/2) J_w theta_dot^2, over m g b (the
    wheel spins with the line C->F while it pivots on the corner)."""
    q, qd = y[:2], y[2:]
    vb = _rate(centre_of_mass, q, qd, p)
    ad = _rate(platform_angle, q, qd, p)
    return 0.5 * jnp.sum(vb**2) + 0.5 * p.I_mb2 * ad**2 + 0.5 * p.Jw_mb2 * qd[0] ** 2


def spring_energy(y: State, p: Groups, contact: Contact) -> ScalarArray:
    """Radial spring plus (in contact) floor spring energy, over m g b."""
    q = y[:2]
    delta = floor_penetration(q, p)
    return radial_spring_energy(y[1], p) + jnp.where(contact, 0.5 * p.K_v * delta**2, 0.0)


def gravity_energy(y: State, p: Groups) -> ScalarArray:
    """m g y_B over m g b (zero at the corner's height)."""
    return centre_of_mass(y[:2], p)[1]


def potential(q: Coords, p: Groups, torque: Scalar) -> ScalarArray:
    """Potential energy under a constant torque, over m g b: radial spring, floor spring
    (where the undeformed tire would sink into the floor, delta > 0), gravity, and the
    motor's work -T (alpha - theta) (its generalized force is T (dalpha/dq - (1, 0))).

    With the torque constant, kinetic energy + potential never grows: the only other
    forces are the dampers (radial and floor, clamped or not) and the drive's Coulomb
    friction, which only dissipate.
    """
    delta = floor_penetration(q, p)
    y = jnp.concatenate([q, jnp.zeros(2)])
    return (
        radial_spring_energy(q[1], p)
        + 0.5 * p.K_v * jnp.maximum(delta, 0.0) ** 2
        + gravity_energy(y, p)
        + torque * (q[0] - platform_angle(q, p))
    )


def energy(y: State, p: Groups, torque: Scalar, contact: Contact) -> ScalarArray:
    """Kinetic energy + `potential` at state y (the floor spring counts only in contact)."""
    delta = floor_penetration(y[:2], p)
    floor = jnp.where(contact, 0.0, -0.5 * p.K_v * jnp.maximum(delta, 0.0) ** 2)
    return kinetic_energy(y, p) + potential(y[:2], p, torque) + floor
