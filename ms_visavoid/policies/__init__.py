"""Every policy of the project behind one interface, and ``load_policy``: the one way to get one by name or file.

A policy is a callable ``policy(obs) -> action``: ``obs`` is a batch from ``VisAvoidObservation``
(or ``VisAvoidVecEnv``), ``action`` a float32 tensor (N, 6) in [-1, 1] ordered as ManiSkill's
``pd_ee_delta_pose``: (dx, dy, dz, droll, dpitch, dyaw). ``policy.model`` says which observation
it needs ("visual" or "scalar"); ``policy.predict_obstacle(obs)`` (optional) returns its estimate of
the obstacle label, which evaluation and Rerun review show beside the true one; a trained policy's
``check_task(env_id)`` says whether it was trained on that task (and refuses one it cannot see).

Here: ``spec`` (the policy grammar, ``PolicySpec`` and ``load_policy``), ``rules`` (random, naive, the detour rule),
``field`` (the navigation-field rule for several obstacles), ``trained`` (checkpoints and the modular baseline),
``expert`` (the privileged whole-arm planner), ``networks`` and ``checkpoint`` (the dissertation's actor and critic,
their files). May import ``spec``, ``robot`` (constants and kinematics, no simulator) and ``geometry``; never the task
or the tools.
"""

from ms_visavoid.policies.expert import ExpertPolicy
from ms_visavoid.policies.field import FieldPolicy
from ms_visavoid.policies.rules import SPHERE_RADIUS, DetourPolicy, NaivePolicy, RandomPolicy
from ms_visavoid.policies.spec import DETOUR_SETTINGS, FIELD_SETTINGS, POLICY_NAMES, PolicySpec, load_policy
from ms_visavoid.policies.trained import ModularPolicy, TrainedPolicy

__all__ = ["ExpertPolicy", "FieldPolicy", "SPHERE_RADIUS", "DetourPolicy", "NaivePolicy", "RandomPolicy",
           "DETOUR_SETTINGS", "FIELD_SETTINGS", "POLICY_NAMES", "PolicySpec", "load_policy", "ModularPolicy", "TrainedPolicy"]
