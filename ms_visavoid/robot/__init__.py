"""The Kinova Gen3: its constants (``constants``: description files, joints, links, start pose, steps, drives), its
kinematic model in numpy (``kinematics``: forward kinematics, Jacobian, the IK step, the capsule envelope), and, in
``agent`` (which imports ManiSkill and SAPIEN), the ManiSkill agent ``KinovaGen3`` with the agent-pose controller.

``constants`` and ``kinematics`` import no simulator; importing this package does not import ``agent``.
"""
