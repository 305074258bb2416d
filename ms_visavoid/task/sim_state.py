"""The task's complete state: ManiSkill's simulation state plus everything a step reads outside the simulator.

``Gen3ReachAvoidEnv.get_state_dict()`` is ManiSkill's ``scene.get_sim_state()`` (``actors``: every obstacle actor and
the hidden target, 13 values each; ``articulations``: the arm, root pose and velocities then joint positions and
velocities) with two more entries, every value a copy, float32 (N, D):

- ``controller``: ``target_pose`` (N, 7), the agent (ManiSkill's key; every end-effector control mode, since the step's
  decoupling reads it); ``target_qpos`` (N, 7), the arm's last valid joint targets (held where the IK fails);
  ``ik_success`` (N, 1), 1 or 0; each where the control mode has it;
- ``task``: ``target_pos`` (N, 3); ``obstacle_pos`` (N, 3K) and ``obstacle_half_extents`` (N, 3K), slot order;
  ``obstacle_shape`` (N, K), an index of ``spec.OBSTACLE_SHAPES``; ``elapsed_steps`` (N, 1); and the per-episode draws of
  the reality-gap arguments, where they are on (``ms_visavoid.task.reality_gap``, State).

``set_state_dict`` restores all of it, so the next observation, reward, info and steps are the recorded episode's
(ManiSkill 3.0.1's own ignores ``controller``). The obstacle sizes an env can show are fixed when its scene is built
(per reconfiguration): a state whose sizes differ from the built ones is refused with a ``ValueError`` that says how to
build them (the same task arguments and reset seed, ``options=dict(reconfigure=True)``) rather than restored into a
scene that would draw other sizes than the collision check reads; with ``obstacle_size_per_episode`` the state's sizes
are built in instead (``scene.resize_obstacles``). ``get_state`` / ``set_state`` are the same,
flattened in the order of ``get_state_dict`` (ManiSkill's ``set_state`` reads only actors and articulations).
"""

from __future__ import annotations

import torch
from mani_skill.utils.structs import Pose

from ms_visavoid.spec.label import OBSTACLE_SHAPES
from ms_visavoid.task import reality_gap, scene

TASK_KEYS = ("target_pos", "obstacle_pos", "obstacle_shape", "obstacle_half_extents", "elapsed_steps")


def controller_state(controller) -> dict[str, torch.Tensor]:
    """Copies of the controller's ``target_pose``, ``target_qpos`` and ``ik_success``, where it has them."""
    state = {}
    if getattr(controller, "_target_pose", None) is not None:
        state["target_pose"] = controller._target_pose.raw_pose.clone()
    if getattr(controller, "_target_qpos", None) is not None:
        state["target_qpos"] = controller._target_qpos.clone()
    if getattr(controller, "ik_success", None) is not None:
        state["ik_success"] = controller.ik_success.float()[:, None]
    return state


def task_state(env) -> dict[str, torch.Tensor]:
    """Copies of the per-episode tensors the step reads (``task`` above)."""
    n = env.num_envs
    state = dict(target_pos=env._target_pos.clone())
    if env.num_obstacles:
        state.update(obstacle_pos=env._obstacle_pos.reshape(n, -1).clone(), obstacle_shape=env._obstacle_shape.float(),
                     obstacle_half_extents=env._obstacle_half_extents.reshape(n, -1).clone())
    state["elapsed_steps"] = env._elapsed_steps.float()[:, None]
    state.update(reality_gap.task_state(env))
    return state


def get_state_dict(env) -> dict:
    state = env.scene.get_sim_state()
    controller = controller_state(env.agent.controller)
    if controller:
        state["controller"] = controller
    state["task"] = task_state(env)
    return state


def _rows(value, env_idx, num_envs: int, device) -> torch.Tensor:
    """``value`` as a float tensor with one row per env of ``env_idx`` (ManiSkill's convention: a partial state has
    len(env_idx) rows; a full one is indexed)."""
    value = torch.as_tensor(value, device=device)
    if value.ndim == 1:
        value = value[None]
    if env_idx is not None and len(value) == num_envs and len(env_idx) != num_envs:
        value = value[env_idx]
    return value


def check(env, state: dict, env_idx=None) -> None:
    """Raise ``ValueError`` where ``state`` cannot be restored into ``env`` exactly (before anything is changed)."""
    task = state.get("task")
    needed = [k for k in TASK_KEYS if env.num_obstacles or not k.startswith("obstacle")] + reality_gap.state_keys(env)
    if task is None or any(k not in task for k in needed):
        raise ValueError(
            f"{env.spec.id if env.spec else type(env).__name__}: the state has no complete 'task' entry (it needs "
            f"{needed}, got {sorted(task or {})}): it was not made by this task's get_state_dict (ms_visavoid >= 0.2 "
            "records it). Record the states again, or reset with the episode's seed instead of setting its state."
        )
    if not env.num_obstacles:
        return
    k, device = env.num_obstacles, env.device
    half = _rows(task["obstacle_half_extents"], env_idx, env.num_envs, device).reshape(-1, k, 3)
    global_shape = _rows(task["obstacle_shape"], env_idx, env.num_envs, device).long()
    local_of = torch.full((len(OBSTACLE_SHAPES),), -1, dtype=torch.long, device=device)
    for i, name in enumerate(env.obstacle_shapes):
        local_of[OBSTACLE_SHAPES.index(name)] = i
    local = local_of[global_shape]
    rows = env_idx if env_idx is not None else torch.arange(env.num_envs, device=device)
    built = env._built_half_extents[rows.to(device)]  # (n, K, S, 3)
    if (local < 0).any():
        raise ValueError(f"the state has obstacle shapes {global_shape.tolist()} (indices of {OBSTACLE_SHAPES}); this "
                         f"env builds only {env.obstacle_shapes}: make it with the task arguments the state came from.")
    drawn = torch.gather(built, 2, local[:, :, None, None].expand(-1, k, 1, 3))[:, :, 0]
    if not env.config.sizes_per_episode and not torch.allclose(drawn, half.float(), atol=1e-6):
        raise ValueError(
            f"the state's obstacle sizes {half.tolist()} differ from the sizes this env built {drawn.tolist()}: sizes "
            "are drawn when the scene is built (obstacle_size_range, per reconfiguration). Make the env with the state's "
            "task arguments and reset it with the seed its sizes were drawn from and options=dict(reconfigure=True) "
            "(or the same construction: a fresh env draws from seed 2022) before set_state_dict."
        )


def restore(env, state: dict, env_idx=None) -> None:
    """Set the controller's and the task's part of ``state`` (``check`` it first); the simulation's is ManiSkill's."""
    n, device = env.num_envs, env.device
    rows = slice(None) if env_idx is None else env_idx
    controller = env.agent.controller
    saved = state.get("controller", {})
    if "target_pose" in saved and getattr(controller, "_target_pose", None) is not None:
        raw = controller._target_pose.raw_pose.clone()
        raw[rows] = _rows(saved["target_pose"], env_idx, n, device).to(raw.dtype)
        controller._target_pose = Pose.create(raw)
    if "target_qpos" in saved and getattr(controller, "_target_qpos", None) is not None:
        qpos = controller._target_qpos.clone()
        qpos[rows] = _rows(saved["target_qpos"], env_idx, n, device).to(qpos.dtype)
        controller._target_qpos = qpos
    if "ik_success" in saved and getattr(controller, "ik_success", None) is not None:
        controller.ik_success = controller.ik_success.clone()
        controller.ik_success[rows] = _rows(saved["ik_success"], env_idx, n, device)[:, 0] > 0.5
    task, k = state["task"], env.num_obstacles
    env._target_pos[rows] = _rows(task["target_pos"], env_idx, n, device).float()
    if k:
        env._obstacle_pos[rows] = _rows(task["obstacle_pos"], env_idx, n, device).float().reshape(-1, k, 3)
        env._obstacle_shape[rows] = _rows(task["obstacle_shape"], env_idx, n, device).long()
        env._obstacle_half_extents[rows] = _rows(task["obstacle_half_extents"], env_idx, n, device).float().reshape(
            -1, k, 3)
        if env.config.sizes_per_episode:  # the state's sizes, built in: each slot's drawn shape takes its size
            idx = torch.arange(n) if env_idx is None else torch.as_tensor(env_idx).cpu()
            built = env._built_half_extents[idx.to(device)].clone()
            local = torch.as_tensor([[env.obstacle_shapes.index(OBSTACLE_SHAPES[g]) for g in row]
                                     for row in env._obstacle_shape[idx.to(device)].cpu().tolist()])
            built[torch.arange(len(idx))[:, None], torch.arange(k)[None], local] = env._obstacle_half_extents[
                idx.to(device)]
            scene.resize_obstacles(env, idx, built.cpu().double().numpy())
    env._elapsed_steps[rows] = _rows(task["elapsed_steps"], env_idx, n, device)[:, 0].to(env._elapsed_steps.dtype)
    reality_gap.restore(env, task, env_idx, lambda value: _rows(value, env_idx, n, device))


def unflatten(template: dict, flat) -> dict:
    """The state dict of the flat ``flat`` (N, D), laid out as ``template`` (a ``get_state_dict`` of the same env)."""
    flat = torch.as_tensor(flat)
    if flat.ndim == 1:
        flat = flat[None]
    width = sum(v.shape[-1] for v in _leaves(template))
    if flat.shape[-1] != width:
        raise ValueError(f"the flat state has {flat.shape[-1]} values per env; this env's get_state() has {width} "
                         "(a state of another task, variant or control mode?)")
    start = 0

    def split(node):
        nonlocal start
        out = {}
        for key, value in node.items():
            if isinstance(value, dict):
                out[key] = split(value)
            else:
                out[key] = flat[:, start:start + value.shape[-1]]
                start += value.shape[-1]
        return out

    return split(template)


def _leaves(node: dict):
    for value in node.values():
        yield from (_leaves(value) if isinstance(value, dict) else [value])


def after_reset_to_states(env, options: dict, obs, info):
    """ManiSkill's ``reset(options=dict(reset_to_env_states=...))`` sets the state, then resets the controller over
    it: set the controller's part again, start the episode count at 0 (a reset starts an episode), and observe."""
    env_idx = options.get("env_idx")
    states = options["reset_to_env_states"]["env_states"]
    if not isinstance(states, dict):
        states = unflatten(env._init_raw_state, states)
    restore(env, dict(controller=states.get("controller", {}), task=states["task"]), env_idx)
    env._elapsed_steps[slice(None) if env_idx is None else env_idx] = 0
    reconfigure = info.get("reconfigure", False)
    info = env.get_info()
    info["reconfigure"] = reconfigure
    if options["reset_to_env_states"].get("obs") is None:
        obs = env.get_obs(info)
        env._last_obs = obs
    return obs, info


def evaluation_state(env) -> dict:
    """What a step's evaluation reads: the tool point, the agent, the target, the obstacles, the arm's capsules and
    the IK's success, as copies (numpy on the numpy path, else torch), batched (N, ...)."""
    ik_success = getattr(env.agent.controller, "ik_success", None)
    if ik_success is None:  # a joint-space control mode: no IK, never decoupled
        ik_success = torch.ones(env.num_envs, dtype=torch.bool, device=env.device)
    if not env.numpy_path:
        return dict(
            tcp_pos=env.agent.tcp_pose.p, agent_pos=env.agent_pose.p.clone(), target_pos=env._target_pos.clone(),
            obstacle_pos=env._obstacle_pos.clone(), obstacle_shape=env._obstacle_shape.clone(),
            obstacle_half_extents=env._obstacle_half_extents.clone(), segments=env.arm.segments(),
            radii=env.arm.radii, ik_success=ik_success.clone(),
        )
    return dict(
        tcp_pos=env.agent.tcp._objs[0].entity_pose.p[None], agent_pos=env.agent_pose.p.numpy().copy(),
        target_pos=env._target_pos.numpy().copy(), obstacle_pos=env._obstacle_pos.numpy().copy(),
        obstacle_shape=env._obstacle_shape.numpy().copy(),
        obstacle_half_extents=env._obstacle_half_extents.numpy().copy(),
        segments=env.arm.segments_numpy(), radii=env.arm.radii.numpy(), ik_success=ik_success.numpy().copy(),
    )
