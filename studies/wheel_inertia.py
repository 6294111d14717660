"""The paper cart's wheel spin inertia J_w: an estimate from Table I's wheel, and how much
the Table II thresholds depend on it.

The wheel: a foam-filled tire, 147.6 mm x 31 mm, on a 100 mm hub.
- Tire: an annulus from r_i = 50 mm to r_o = 73.8 mm, 31 mm wide (2.87e-4 m^3); rubber
  tread over polyurethane foam, 400-700 kg/m^3 on average: 0.11-0.20 kg, and
  J = m (r_o^2 + r_i^2) / 2 = 4.6e-4 - 8.0e-4 kg m^2.
- Hub: 100 mm across, nylon or aluminium, 0.10-0.25 kg, J ~ m r^2 / 2 = 1.3e-4 - 3.1e-4.
- Together J_w = 6e-4 - 1.1e-3 kg m^2, 8e-4 central. (The motor's rotor, seen through the
  gearbox, adds N^2 J_rotor; the paper gives neither, so the table also shows 10x.)

    .venv/bin/python studies/wheel_inertia.py
"""

import numpy as np

import ndsweep

cart = ndsweep.load_cart("studies/paper_cart.toml")
u = cart.units
heights = (0.00842, 0.016)
inertias = (0.0, 6e-4, 8e-4, 1.1e-3, 8e-3)
rate = u.to_nd(1.0, "torque_rate")  # 1 N m/s, as studies/table2.toml assumes
designs = [(h, j) for h in heights for j in inertias]
p = ndsweep.stack([ndsweep.to_groups(cart.replace(wheel_inertia=j), h) for h, j in designs])
step = u.to_si(ndsweep.step_thresholds(p, block=len(designs)).torque, "torque")
ramp = u.to_si(ndsweep.ramp_thresholds(p, rate, block=len(designs)).torque, "torque")
print(f"J_w/(m b^2) at 8e-4 kg m^2: {u.to_nd(8e-4, 'inertia'):.3g} (I/(m b^2) = 0.264)")
print("| h (mm) | J_w (kg m^2) | step threshold (N m) | change | ramp 1 N m/s (N m) | change |")
print("|---|---|---|---|---|---|")
for i, (h, j) in enumerate(designs):
    i0 = designs.index((h, 0.0))
    print(
        f"| {1e3 * h:.2f} | {j:.1e} | {step[i]:.4f} | {step[i] - step[i0]:+.4f} | "
        f"{ramp[i]:.4f} | {ramp[i] - ramp[i0]:+.4f} |"
    )
assert np.all(np.isfinite(step)) and np.all(np.isfinite(ramp))
