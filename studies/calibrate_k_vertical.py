"""Calibrate the paper cart's vertical tire stiffness k_v to Table II's step rows.

The paper does not give k_v. This script evaluates the minimum step torque at both step
heights (8.42 mm, 16 mm) on a grid of k_v (vmapped), and picks the k_v that minimises the
weighted squared error (chi2) against the experiments (2.67 +- 0.05 and 3.89 +- 0.06 N m).
A grid, not a gradient: the minimum torque is not smooth or monotone in k_v (docs/model.md); the
chosen k_v is the one whose worst chi2 within +-7.5 % is least, so it sits on a plateau
rather than on a lone good grid point.

    .venv/bin/python studies/calibrate_k_vertical.py
"""

import numpy as np

import ndsweep

cart = ndsweep.load_cart("studies/paper_cart.toml")
targets = [(0.00842, 2.67, 0.05), (0.016, 3.89, 0.06)]
k_v = np.round(np.linspace(3.0e4, 1.5e5, 49), -2)
chi2 = np.zeros_like(k_v)
torques = {}
for h, T_exp, sd in targets:
    groups = [ndsweep.to_groups(cart.replace(k_vertical=float(k)), h) for k in k_v]
    th = ndsweep.step_thresholds(ndsweep.stack(groups), block=len(groups))
    T = cart.units.to_si(th.torque, "torque")
    torques[h] = T
    chi2 += ((T - T_exp) / sd) ** 2
# Robust choice: the grid's least chi2 can sit next to a cliff of the (non-monotone) minimum
# torque, so score each k_v by the worst chi2 within +-7.5 % of it and take the best score.
window = np.abs(k_v[None, :] - k_v[:, None]) <= 0.075 * k_v[:, None]
robust = np.where(window, chi2[None, :], -np.inf).max(axis=1)
best = int(np.argmin(robust))
head = ("k_v [N/m]", "T(8.42mm)", "T(16mm)", "chi2", "worst+-7.5%")
print(" ".join(f"{h:>{w}}" for h, w in zip(head, (10, 10, 10, 8, 12), strict=True)))
for i, k in enumerate(k_v):
    mark = "  <- best" if i == best else ""
    lo, hi = torques[0.00842][i], torques[0.016][i]
    print(f"{k:10.0f} {lo:10.4f} {hi:10.4f} {chi2[i]:8.3f} {robust[i]:12.3f}{mark}")
print(f"best k_vertical = {k_v[best]:.0f} N/m")
