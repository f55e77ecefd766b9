#!/usr/bin/env python3
"""Golden values for torqued's dynamics from an independent rigid-body implementation.

Builds the `paper-arm` model (Tables 1-4 of the paper read as docs/paper-notes.md items 7-12
say) in Pinocchio from its modified D-H rows, and writes M(q), c+g (nonlinear effects), g(q),
rnea(q, qd, qdd) and the terminal point for seeded random states to
crates/torqued-core/tests/data/pinocchio_golden.json. Run: pip install pin numpy && python3 tools/golden_pinocchio.py
The Rust test tests/golden.rs compares torqued against this file.
"""
import json
import math
import os

import numpy as np
import pinocchio as pin

DEG = math.pi / 180.0
NANO = 1e-9
MILLI = 1e-3


def tensor(xx, yy, zz, xy, yz, xz):
    return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]]) * NANO


# (alpha_{i-1} deg, a_{i-1} m, d_i m, theta offset deg, mass g, com mm, inertia)
ROWS = [
    (0.0, 0.0, 0.0, 0.0, 728.22, (0.0, 0.0, 11.57),
     tensor(1709909.71, 875916.10, 1375449.61, 24.45, -47.57, 16.53)),
    (90.0, 0.0, 0.0, -90.0, 7016.49, (-0.04, 125.16, 7.71),
     tensor(262456649.98, 20863623.56, 249837989.90, -46664.65, 17384004.90, 185311.42)),
    (90.0, 0.0, -0.313, -90.0, 382.18, (0.0, -7.0, -0.26),
     tensor(625787.92, 544829.79, 270182.90, 13.85, 279.02, -2.14)),
    (90.0, 0.0, 0.0, -180.0, 3341.64, (-0.94, 166.42, 6.97),
     tensor(158795139.03, 2996242.06, 157591605.74, -1391395.68, 707363.35, 107519.45)),
]
TOOL = (90.0, 0.0, -0.441, 0.0)


def rotx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rotz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def mdh_placement(alpha_deg, a, d, offset_deg):
    """RotX(alpha) TransX(a) RotZ(offset) TransZ(d), the joint's own RotZ(q) applied after."""
    rx = rotx(alpha_deg * DEG)
    rot = rx @ rotz(offset_deg * DEG)
    trans = np.array([a, 0.0, 0.0]) + rx @ np.array([0.0, 0.0, d])
    return pin.SE3(rot, trans)


def build():
    model = pin.Model()
    parent = 0
    for k, (alpha, a, d, off, mass_g, com_mm, inertia) in enumerate(ROWS):
        jid = model.addJoint(parent, pin.JointModelRZ(), mdh_placement(alpha, a, d, off), f"j{k}")
        model.appendBodyToJoint(
            jid, pin.Inertia(mass_g * MILLI, np.array(com_mm) * MILLI, inertia), pin.SE3.Identity())
        parent = jid
    model.gravity = pin.Motion(np.array([0.0, 0.0, -9.81]), np.zeros(3))
    return model, parent


def main():
    model, last = build()
    data = model.createData()
    tool = mdh_placement(*TOOL)
    rng = np.random.default_rng(20221111)
    cases = []
    for _ in range(20):
        q = rng.uniform(-math.pi, math.pi, 4)
        qd = rng.uniform(-3.0, 3.0, 4)
        qdd = rng.uniform(-10.0, 10.0, 4)
        m = pin.crba(model, data, q)
        m = np.triu(m) + np.triu(m, 1).T
        nle = pin.nonLinearEffects(model, data, q, qd).copy()
        g = pin.computeGeneralizedGravity(model, data, q).copy()
        tau = pin.rnea(model, data, q, qd, qdd).copy()
        pin.forwardKinematics(model, data, q)
        tip = (data.oMi[last] * tool).translation.copy()
        cases.append({"q": q.tolist(), "qd": qd.tolist(), "qdd": qdd.tolist(),
                      "M": m.tolist(), "nle": nle.tolist(), "g": g.tolist(),
                      "tau": tau.tolist(), "tip_m": tip.tolist()})
    out = {
        "generator": "tools/golden_pinocchio.py",
        "library": f"pinocchio {pin.__version__}",
        "model": "paper-arm",
        "cases": cases,
    }
    path = os.path.join(os.path.dirname(__file__), "..", "crates", "torqued-core", "tests", "data", "pinocchio_golden.json")
    with open(path, "w") as f:
        json.dump(out, f, indent=1)
    print(f"wrote {len(cases)} cases to {os.path.normpath(path)}")


if __name__ == "__main__":
    main()
