"""Solve the task's start configuration for this project's URDF (prints START_QPOS for ms_visavoid/robot.py).

The dissertation's start pose: tool point at (-0.029, -0.015, 0.473) m in the base frame (z up, x
forward), tool axis pointing along +x, joint 3 (the IK's free parameter) at 0. Among the solutions
from a fixed set of seeded starting guesses we keep the one with joints 5 and 7 nearest 0.
"""

import numpy as np
import pytorch_kinematics as pk
import torch
from scipy.optimize import least_squares

from ms_visavoid.robot.constants import TCP_LINK, URDF_PATH

START_TCP = np.array([-0.029, -0.015, 0.473])


def main():
    chain = pk.build_serial_chain_from_urdf(URDF_PATH.read_bytes(), end_link_name=TCP_LINK).to(dtype=torch.float64)
    low, high = (np.array(v) for v in chain.get_joint_limits())

    def residual(x):
        q = np.array([x[0], x[1], 0.0, x[2], x[3], x[4], x[5]])
        m = chain.forward_kinematics(torch.tensor(q)[None]).get_matrix()[0].numpy()
        return np.concatenate([(m[:3, 3] - START_TCP) * 10, m[:3, 2] - [1, 0, 0], 1e-3 * x[[3, 5]]])

    best = None
    rng = np.random.default_rng(0)
    for _ in range(200):
        x0 = rng.uniform(low[[0, 1, 3, 4, 5, 6]] * 0.5, high[[0, 1, 3, 4, 5, 6]] * 0.5)
        sol = least_squares(residual, x0, bounds=(low[[0, 1, 3, 4, 5, 6]], high[[0, 1, 3, 4, 5, 6]]))
        err = np.linalg.norm(sol.fun[:6])
        if err < 1e-4 and (best is None or sol.cost < best.cost):
            best = sol
    x = best.x
    q = np.array([x[0], x[1], 0.0, x[2], x[3], x[4], x[5]])
    m = chain.forward_kinematics(torch.tensor(q)[None]).get_matrix()[0].numpy()
    print("START_QPOS =", np.array2string(np.round(q, 8) + 0.0, precision=8, separator=", ", suppress_small=True))
    print("tool point", m[:3, 3], "tool axis", m[:3, 2])


if __name__ == "__main__":
    main()
