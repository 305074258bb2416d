"""The Kinova Gen3: its constants (``constants``: description files, joints, links, start pose, steps, drives), its
kinematic model in numpy (``kinematics``: forward kinematics, Jacobian, the IK step, the capsule envelope), the
agent's update from an action (``agent_pose``: scaling, the step, the workspace and decoupling clamps; numpy or torch),
and, in ``agent`` (which imports ManiSkill and SAPIEN), the ManiSkill agent ``KinovaGen3`` with the agent-pose
controller, which runs ``agent_pose``.

``constants``, ``kinematics`` and ``agent_pose`` import no simulator; importing this package does not import ``agent``.
"""
