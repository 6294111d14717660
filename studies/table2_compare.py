"""Print the paper's Table II next to ndsweep's numbers (a Markdown table).

    .venv/bin/python studies/table2_compare.py [RAMP_RATE_Nm_s]

The ramp rate of the experiments is not given (a staircase of small increments); the
default 1 N m/s is an assumption, and the ramp threshold depends on it only weakly below
~5 N m/s.
"""

import sys

import ndsweep

rate = float(sys.argv[1]) if len(sys.argv) > 1 else 1.0
cart = ndsweep.load_cart("studies/paper_cart.toml")
u = cart.units
paper = {  # h: (static, step exp, step sim, ramp exp, ramp sim)
    0.00842: (3.53, "2.67 ± 0.05", 2.67, "3.23 ± 0.13", 3.19),
    0.016: (4.63, "3.89 ± 0.06", 3.91, "5.07 ± 0.17", 4.44),
}
print(
    "| h (mm) | input | static: paper | static: ndsweep | experiment | paper's simulation "
    "| ndsweep | ndsweep − experiment |"
)
print("|---|---|---|---|---|---|---|---|")
for h, (static, step_exp, step_sim, ramp_exp, ramp_sim) in paper.items():
    p = ndsweep.to_groups(cart, h)
    t_static = u.to_si(float(ndsweep.static_torque(p.h_r, p.b_r, p.cx_b)), "torque")
    step = u.to_si(float(ndsweep.min_climb_torque_jit(p).torque), "torque")
    r = u.to_nd(rate, "torque_rate")
    ramp = u.to_si(float(ndsweep.ramp_threshold_jit(p, r).torque), "torque")
    for kind, exp, sim, ours in [
        ("step", step_exp, step_sim, step),
        (f"ramp {rate:g} N m/s", ramp_exp, ramp_sim, ramp),
    ]:
        diff = ours - float(exp.split()[0])
        first = kind == "step"
        print(
            f"| {1e3 * h:.2f} | {kind} | {static if first else ''} | "
            f"{f'{t_static:.3f}' if first else ''} | {exp} | {sim} | {ours:.3f} | "
            f"{diff:+.3f} |"
        )
