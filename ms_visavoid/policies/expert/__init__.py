"""A privileged closed-loop expert for Gen3ReachAvoid-v1 and its variants (scalar observation), planning with the
whole arm.

``ExpertPolicy(model="scalar")`` reads only the scalar observation (the obstacle label, then target, agent pose,
joints 1, 2, 4, 5, 6, 7 over pi, tool pose: 26 values for the dissertation's one sphere, 50 for the clutter variant's
three obstacles with their sizes and shapes; ``spec.LabelLayout`` parses the label, ``spec.AgentState`` names the 23
values) and the robot's kinematic model (``ms_visavoid.robot.kinematics.Gen3Model``: the URDF's joint chain and the
task's capsule envelope). It never touches the simulator: its action is computed from the observation (plus a cached
plan for the same scene), so it can act, or label a learner's states, from any state.

The package, in the order of the method: ``controller`` (the model of the task's controller and the arm's drives, and
the rollout record), ``planner`` (candidate paths, orientation modes, whole-body rollouts, their scoring and the
choice: a ``Plan`` per row), ``policy`` (``ExpertPolicy``: state reconstruction, the plan cache, matching, tracking,
replanning).

Method
------
1. *State reconstruction.* Joint 3 (the IK's free parameter) is not in the observation; it is recovered
   in closed form from the tool orientation: R_tool = A(q1, q2) Rz(q3) B(q4..q7), so
   Rz(q3) = A^T R_tool B^T. Forward kinematics of the full configuration then gives every link capsule.
2. *Candidate agent paths.* From the agent's position (and, when the agent is decoupled from the tool,
   also from the tool point: first bring the agent back) to the target: the straight line, and
   polylines through one waypoint at the obstacle centre + r * d, for 8 directions d perpendicular to
   the line and radii r in ``radii`` (with several obstacles: around the one nearest to the line and any
   other within ``block_distance`` of it; r grows by the obstacle's extent along d beyond the task's default
   sphere). Each path is combined with orientation modes: hold the agent's orientation, turn the tool
   axis towards the motion (the current waypoint), towards the target, or away from the robot's
   shoulder (the reach-friendly pose for far, high targets).
3. *Whole-body rollout.* Every candidate is rolled out step by step with a model of the task's
   controller: 1 cm / 2 degree agent steps (XYZ Euler rotation as the controller), the agent clamped to
   the workspace box and to ``max_decoupling`` from the tool point; the joint target is one damped least-squares IK
   step from the current configuration (the minimum-norm joint motion the controller's CLIK converges to
   for small moves), a success only within the joint limits and with the wrist centre within reach of
   the shoulder (else the target is held and the agent decouples, as in the task); and the joints follow
   their target as first-order lags (``TRACKING``: the PD drives cover ~40% of the way per control step,
   which is why the real tool trails the agent by ~1.5 cm and why the model must include it). At each
   step the rollout evaluates the task's capsule collision model (``Gen3Model.clearances``: every link and the agent
   against every obstacle, spheres by the point-segment distance, boxes and capsules by
   ``geometry.segment_obstacle_distance``, the exact shape distance; link pairs three apart for self-collision on
   every other step, floor and walls) and flags joint jumps (a branch switch of the IK, whose swing the model cannot
   predict).
4. *Choice.* A candidate is safe when its clearances stay above margins (``obstacle_margin`` for the
   arm against the obstacle, ``margin`` for the rest) and no joint jump occurs; among safe candidates
   that reach the target (tool within ``success_distance``) the cheapest wins: steps plus a penalty for
   clearance under ``soft_clearance``. Without one, the candidate with the most clearance / progress
   is taken and a replan is forced a few steps later.
5. *Closed-loop tracking.* The chosen rollout is cached per environment row, keyed on (obstacle
   label, target): every obstacle. At every call the observed agent pose, tool point and link origins are matched
   against the rollout; the action is the step from the observed agent pose to the rollout's next agent pose.
   When the state departs from the rollout (the arm branches or lags otherwise than modelled, the agent is
   decoupled unexpectedly, another scene, or the plan ran out) the row is replanned from the
   observation; with ``same_way`` (a DAgger teacher's setting) a row of the same scene is first replanned only along
   its plan's way around (the waypoints not passed yet), from scratch where none of those is safe. The whole
   computation is deterministic (no randomness; numpy float64).

All rows needing a plan in one call are planned in one batched rollout (rows x candidates).
"""

from ms_visavoid.policies.expert.controller import TRACKING, ArmState, ControllerModel, Rollout
from ms_visavoid.policies.expert.planner import Plan, Planner
from ms_visavoid.policies.expert.policy import ExpertPolicy

__all__ = ["TRACKING", "ArmState", "ControllerModel", "Rollout", "Plan", "Planner", "ExpertPolicy"]
