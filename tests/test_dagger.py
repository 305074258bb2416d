"""DAgger: the expert's tracking labels, the labelled dataset, the supervised step, and a short run on the real task."""

import json

import numpy as np
import pytest
import torch

from ms_visavoid.baselines import dagger, td3
from ms_visavoid.baselines import export_policy as export_cli
from ms_visavoid.baselines.replay import LabelledStates
from ms_visavoid.baselines.run_dir import args_from_dict
from ms_visavoid.policies import load_policy
from ms_visavoid.policies.checkpoint import load_checkpoint
from ms_visavoid.policies.expert import ExpertPolicy
from tests.fakes import FakeVecEnv, spaces


def test_tracking_labels_equal_the_experts_on_its_plan_and_steer_an_agent_back_onto_it(scalar_envs):
    plain, tracking = ExpertPolicy(), ExpertPolicy(track_tolerance=0.05)
    obs, _ = scalar_envs.reset(seed=3)
    for _ in range(15):  # on the plan the tracking mode is never used: the same actions
        action = plain(obs)
        assert torch.equal(tracking(obs), action)
        obs, *_ = scalar_envs.step(action)
    assert tracking.stats["tracked_rows"] == 0
    replans = tracking.stats["replans"]
    shifted = obs.clone()
    shifted[:, 6:9] += torch.tensor([0.02, 0.0, -0.01])  # the agent 2.2 cm off the plan
    action = tracking(shifted)
    assert tracking.stats["tracked_rows"] == 2 and tracking.stats["replans"] == replans  # labelled without a replan
    back = torch.tensor([-0.02, 0.0, 0.01])
    assert (action[:, :3] @ back > 0).all()  # towards the plan
    far = obs.clone()
    far[:, 6:9] += torch.tensor([0.0, 0.08, 0.0])  # 8 cm off: beyond the tolerance, replanned
    tracking(far)
    assert tracking.stats["replans"] == replans + 1


@pytest.mark.parametrize("model", ["visual", "scalar"])
def test_labelled_states_sample_what_was_added_and_survive_a_save(model, tmp_path):
    obs_space, act_space = spaces(model)
    data = LabelledStates(10, obs_space, act_space)
    n = 4
    if model == "visual":
        obs = {"image": torch.randint(0, 256, (n, 1, 64, 64), dtype=torch.uint8), "state": torch.randn(n, 23)}
    else:
        obs = torch.randn(n, 26)
    action, obstacle = torch.rand(n, 6) * 2 - 1, torch.randn(n, 3)
    data.add(obs, action, obstacle)
    data.save(tmp_path / "d.npz", step=4)
    restored = LabelledStates(10, obs_space, act_space)
    assert restored.load(tmp_path / "d.npz") == 4 and restored.size == 4
    o, a, p = restored.sample(32, np.random.default_rng(0))
    assert a.shape == (32, 6) and a.dtype == torch.float32 and p.shape == (32, 3)
    state = o["state"] if model == "visual" else o
    assert state.shape == (32, 23 if model == "visual" else 26) and state.dtype == torch.float32
    if model == "visual":
        assert o["image"].dtype == torch.uint8 and o["image"].shape == (32, 1, 64, 64)
    # every sampled row is one of the added rows, its label beside it
    rows = {tuple(np.round(x, 5)) for x in action.numpy()}
    assert all(tuple(np.round(x, 5)) in rows for x in a.numpy())
    with pytest.raises(ValueError, match="cannot restore"):
        LabelledStates(20, obs_space, act_space).load(tmp_path / "d.npz")


def test_the_learning_rate_falls_on_a_cosine_from_lr_to_lr_final():
    obs_space, act_space = spaces("scalar")
    student = dagger.DAgger(obs_space, act_space, lr=1e-3, lr_final=1e-4, total_updates=100)
    rates = []
    for u in (0, 50, 100, 150):
        student.num_updates = u
        rates.append(student.learning_rate())
    assert rates == pytest.approx([1e-3, 5.5e-4, 1e-4, 1e-4])
    assert dagger.DAgger(obs_space, act_space, lr=1e-3).learning_rate() == 1e-3  # constant without lr_final
    student.num_updates = 50  # the step takes the scheduled rate
    obs = torch.zeros(4, obs_space.shape[-1])
    student.update(obs, torch.zeros(4, act_space.shape[-1]), torch.zeros(4, 3))
    assert student.optimizer.param_groups[0]["lr"] == pytest.approx(5.5e-4)


def test_the_supervised_step_fits_the_experts_actions_and_the_obstacle():
    torch.manual_seed(0)
    obs_space, act_space = spaces("visual")
    student = dagger.DAgger(obs_space, act_space, lr=1e-3)
    n = 64
    obstacle = torch.rand(n, 3)
    image = torch.zeros(n, 1, 64, 64, dtype=torch.uint8)
    for i, (x, y) in enumerate((obstacle[:, :2] * 56).long().tolist()):
        image[i, 0, y : y + 8, x : x + 8] = 85
    obs = {"image": image, "state": torch.randn(n, 23)}
    target = torch.tanh(obs["state"][:, :6])
    first = student.update(obs, target, obstacle)
    for _ in range(300):
        last = student.update(obs, target, obstacle)
    assert last["action_loss"] < 0.1 * first["action_loss"]
    assert last["obstacle_loss"] < 0.1 * first["obstacle_loss"]
    assert student.num_updates == 301


@pytest.mark.parametrize("model", ["scalar", pytest.param("visual", marks=pytest.mark.slow)])
def test_a_dagger_run_checkpoints_resumes_and_ships(model, tmp_path):
    run = tmp_path / model
    common = dict(model=model, seed=0, num_envs=2, num_workers=0, expert_steps=32, round_steps=16, updates=5,
                  batch_size=16, eval_episodes=1, buffer_size=1000, run_dir=run, torch_threads=1, reset_scenes=6)
    first = dagger.main(dagger.Args(total_timesteps=48, **common))
    # 6 reset scenes (labelled once, before round 0), then 48 transitions
    assert first["global_step"] == 48 and first["dataset_size"] == 54 and first["num_updates"] == 10
    for name in ("latest.pt", "best.pt", "replay.npz", "log.jsonl"):
        assert (run / name).is_file(), name
    with pytest.raises(ValueError, match="--resume"):
        dagger.main(dagger.Args(total_timesteps=64, **common))
    second = dagger.main(dagger.Args(total_timesteps=64, resume=True, **common))
    assert second["global_step"] == 64 and second["dataset_size"] == 70 and second["num_updates"] == 15
    # the checkpoints name the script that wrote them, and the other script refuses to resume the run
    assert load_checkpoint(run / "latest.pt")["script"] == load_checkpoint(run / "best.pt")["script"] == "baselines/dagger.py"
    with pytest.raises(ValueError, match=r"latest.pt was written by baselines/dagger.py, not baselines/td3.py"):
        td3.main(td3.Args(model=model, run_dir=run, resume=True))
    with pytest.raises(ValueError, match=r"latest.pt was written by baselines/dagger.py, not baselines/td3.py"):
        td3.parse_args(["--run-dir", str(run), "--resume"])
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [(r["kind"], r["round"], r["step"]) for r in log] == [
        ("train", 0, 32), ("eval", 0, 32), ("train", 1, 48), ("eval", 1, 48), ("train", 2, 64), ("eval", 2, 64)]
    assert log[0]["beta"] == 1.0 and log[2]["beta"] == 0.5 and log[2]["action_loss"] > 0
    if model == "visual":
        assert log[2]["obstacle_loss"] > 0 and all(r["obstacle_error"] > 0 for r in log if r["kind"] == "eval")
    out = export_cli.main([str(run / "latest.pt"), str(tmp_path / "student")])
    card = out.with_suffix(".md").read_text()
    assert f"DAgger {model} policy" in card and "python baselines/dagger.py " in card
    assert "--total-timesteps 64" in card and "resume at step 48" in card  # the start and the resume
    assert load_checkpoint(tmp_path / "student.pt")["script"] == "baselines/dagger.py"
    policy = load_policy(tmp_path / "student.pt")
    if model == "visual":
        obs = {"image": torch.zeros(3, 1, 64, 64, dtype=torch.uint8), "state": torch.zeros(3, 23)}
    else:
        obs = torch.zeros(3, 26)
    assert policy.model == model and policy(obs).shape == (3, 6) and policy.predict_obstacle(obs).shape == (3, 3)


def test_teacher_noise_perturbs_the_executed_actions_but_not_the_stored_labels():
    """--teacher-noise (DART): the environments execute the teacher's action plus noise, the dataset keeps the clean
    label; with beta 1 the student never acts."""
    envs = FakeVecEnv(4, "scalar", seed=0)
    executed = []
    step = envs.step
    envs.step = lambda action: (executed.append(action.clone()), step(action))[1]
    obs, info = envs.reset(seed=0)
    teacher = lambda x: torch.full((len(x), 6), 0.25)  # noqa: E731
    obs_space, act_space = spaces("scalar")
    dataset = LabelledStates(100, obs_space, act_space)
    student = dagger.DAgger(obs_space, act_space)
    generator = torch.Generator().manual_seed(0)
    dagger.collect_round(envs, obs, info["obstacle_label"], student, teacher, dataset, 40, 1.0, 0.1, generator,
                         dagger.Means(), teacher_noise=0.2)
    actions = torch.cat(executed)
    assert dataset.size == 40 and np.allclose(dataset.data["action"][:40], 0.25)  # the clean labels
    assert 0.1 < float((actions - 0.25).std()) < 0.3 and actions.abs().max() <= 1.0  # the noisy executed actions


def test_the_set_aux_loss_scores_the_head_whatever_order_it_lists_the_obstacles_in():
    """--aux-loss set: a clutter student's auxiliary loss is the matched one, so a label given in another order of its
    obstacles costs the same; the plain loss does not."""
    from ms_visavoid.spec import LabelLayout

    layout = LabelLayout.of("Gen3ReachAvoidClutter-v1")
    obs_space, act_space = spaces("visual")
    torch.manual_seed(0)
    obs = {"image": torch.randint(0, 255, (8, 1, 64, 64), dtype=torch.uint8), "state": torch.randn(8, 23)}
    label, action = torch.randn(8, 27), torch.zeros(8, 6)
    shuffled = label.reshape(8, 3, 9)[:, [2, 0, 1]].reshape(8, 27)
    losses = {}
    for name, kw in (("set", dict(label_layout=layout)), ("ordered", {})):
        student = dagger.DAgger(obs_space, act_space, obstacle_dim=27, lr=0.0, **kw)
        losses[name] = [student.update(obs, action, y)["obstacle_loss"] for y in (label, shuffled)]
    assert losses["set"][0] == pytest.approx(losses["set"][1], rel=1e-6)
    assert losses["ordered"][0] != pytest.approx(losses["ordered"][1], rel=1e-3)


def test_bad_arguments_are_refused_with_what_to_change():
    with pytest.raises(ValueError, match="multiple of --num-envs"):
        dagger.resolve_args(dagger.Args(round_steps=1001, num_envs=8))
    with pytest.raises(ValueError, match="beta"):
        dagger.resolve_args(dagger.Args(beta=1.5))
    with pytest.raises(ValueError, match="--updates"):
        dagger.resolve_args(dagger.Args(updates=0))
    with pytest.raises(ValueError, match="0 < trigger < clearance"):
        dagger.resolve_args(dagger.Args(teacher="detour:trigger=0.3,clearance=0.25"))
    with pytest.raises(ValueError, match="'clearence=0.3' is not NAME=VALUE"):
        dagger.resolve_args(dagger.Args(teacher="detour:clearence=0.3"))
    with pytest.raises(ValueError, match="the teacher reads the true obstacles"):
        dagger.resolve_args(dagger.Args(teacher="naive"))
    with pytest.raises(ValueError, match="0 < --lr-final <= --lr"):
        dagger.resolve_args(dagger.Args(lr_final=0.01))
    with pytest.raises(ValueError, match="0 <= height_weight <= 1"):
        dagger.resolve_args(dagger.Args(teacher="detour:height_weight=-1"))
    with pytest.raises(ValueError, match="not a task of this package: use one of Gen3ReachAvoid-v1"):
        dagger.resolve_args(dagger.Args(env_id="PushCube-v1"))
    with pytest.raises(ValueError, match="--num-obstacles must be >= 1"):
        dagger.resolve_args(dagger.Args(num_obstacles=0))
    with pytest.raises(ValueError, match="0 < --final-lr <= --lr"):
        dagger.resolve_args(dagger.Args(final_updates=100, final_lr=0.01))
    with pytest.raises(ValueError, match="--final-updates >= 0"):
        dagger.resolve_args(dagger.Args(final_updates=-1))
    with pytest.raises(ValueError, match="--same-way .* needs --teacher expert"):
        dagger.resolve_args(dagger.Args(same_way=True))
    with pytest.raises(ValueError, match="teacher_noise"):
        dagger.resolve_args(dagger.Args(teacher_noise=-0.1))


@pytest.mark.slow  # about 11 s of a real run with a final fit
def test_the_final_fit_runs_once_after_the_last_round_and_is_evaluated_like_one(tmp_path, monkeypatch):
    run = tmp_path / "run"
    common = dict(model="scalar", seed=0, num_envs=2, num_workers=0, expert_steps=32, round_steps=16, updates=5,
                  batch_size=16, eval_episodes=1, buffer_size=1000, run_dir=run, torch_threads=1, reset_scenes=0,
                  final_updates=7, final_lr=1e-5)
    rates = []
    update = dagger.DAgger.update

    def recording_update(self, *args, lr=None, **kwargs):
        rates.append(lr)
        return update(self, *args, lr=lr, **kwargs)

    monkeypatch.setattr(dagger.DAgger, "update", recording_update)
    first = dagger.main(dagger.Args(total_timesteps=48, **common))
    assert first["num_updates"] == 2 * 5 + 7
    # the rounds at the constant --lr, the final fit from --lr down the cosine to (one step short of) --final-lr
    assert rates[:10] == [None] * 10 and rates[10] == pytest.approx(1e-3) and rates[-1] == pytest.approx(
        dagger.cosine(1e-3, 1e-5, 6 / 7)) and rates[10:] == sorted(rates[10:], reverse=True)
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [(r["kind"], r["round"], r.get("final_fit", False)) for r in log] == [
        ("train", 0, False), ("eval", 0, False), ("train", 1, False), ("eval", 1, False), ("train", 2, True),
        ("eval", 2, True)]
    assert log[-2]["num_updates"] == 17 and log[-2]["action_loss"] > 0
    # a finished run resumed with the same steps does not fit again; one given more steps fits again after them
    assert dagger.main(dagger.Args(total_timesteps=48, resume=True, **common))["num_updates"] == 17
    again = dagger.main(dagger.Args(total_timesteps=64, resume=True, **common))
    assert again["num_updates"] == 17 + 5 + 7 and again["eval_history"][-1]["final_fit"]
    # the model card tells the final fit's evaluation from the last round's at the same step
    export_cli.main([str(run / "latest.pt"), str(tmp_path / "card")])
    rows = [line for line in (tmp_path / "card.md").read_text().splitlines() if line.startswith("| 64")]
    assert rows[0].startswith("| 64 |") and rows[1].startswith("| 64 (final fit) |") and len(rows) == 2


def test_a_clutter_student_learns_every_obstacles_label_and_its_teacher_reads_them_all(tmp_path):
    # Gen3ReachAvoidClutter-v1: three obstacles of 9 label values each (centre, half extents, shape one-hot)
    args = dagger.Args(model="visual", env_id="Gen3ReachAvoidClutter-v1", num_envs=2, num_workers=0, expert_steps=8,
                       round_steps=8, total_timesteps=16, updates=2, batch_size=4, eval_episodes=1, buffer_size=100,
                       reset_scenes=2, torch_threads=1, run_dir=tmp_path / "clutter")
    assert dagger.label_layout(args).dim == 27 and dagger.make_teacher(args).layout.num_obstacles == 3
    out = dagger.main(args)
    assert out["dataset_size"] == 18 and out["log"][-1]["obstacle_error"] > 0  # scored on all three centres
    data = LabelledStates(100, *spaces("visual"), label_dim=27)
    data.load(tmp_path / "clutter" / "replay.npz")
    label = data.data["obstacle_pos"][:data.size]
    assert label.shape == (18, 27) and np.all(label.reshape(18, 3, 9)[..., 6:].sum(-1) == 1)  # one shape each
    policy = load_policy(tmp_path / "clutter" / "latest.pt")
    obs = {"image": torch.zeros(3, 1, 64, 64, dtype=torch.uint8), "state": torch.zeros(3, 23)}
    assert policy(obs).shape == (3, 6) and policy.predict_obstacle(obs).shape == (3, 27)


def test_the_detour_teachers_margins_come_from_the_arguments():
    teacher = dagger.make_teacher(dagger.resolve_args(dagger.Args(teacher="detour:trigger=0.25,clearance=0.32")))
    assert (teacher.trigger, teacher.clearance) == (0.25, 0.32)
    level = dagger.make_teacher(dagger.resolve_args(dagger.Args(teacher="detour:lift=0.5,height_weight=0,band=0.1")))
    assert (level.lift, level.height_weight, level.band) == (0.5, 0.0, 0.1)
    # a segment 24 cm from the obstacle centre: clear for the default teacher (0.175 + a 5 cm band), a detour for the
    # wider one (0.25)
    obs = torch.zeros(1, 26)
    obs[0, 0:3] = torch.tensor([0.24, 0.0, 0.6])  # obstacle
    obs[0, 3:6] = torch.tensor([0.0, 0.3, 0.6])  # target
    obs[0, 6:9] = torch.tensor([0.0, -0.3, 0.6])  # agent
    obs[0, 9:13] = torch.tensor([0.0, 1.0, 0.0, 0.0])
    default = dagger.make_teacher(dagger.resolve_args(dagger.Args()))
    assert default(obs)[0, 2].abs() < 1e-6 and teacher(obs)[0, 2] > 0.2  # straight on; up over the obstacle


def test_detour_focus_weighs_the_states_where_the_teacher_goes_around():
    agent, target = [0.0, -0.3, 0.6], [0.0, 0.3, 0.6]
    centres = torch.tensor([[0.5, 0.0, 0.6], [0.15, 0.0, 0.6], [0.0, 0.0, 0.6]])  # far, in the band, on the line
    state = torch.zeros(3, 23)
    state[:, 0:3], state[:, 3:6], state[:, 6] = torch.tensor(target), torch.tensor(agent), 1.0
    obs = {"image": torch.zeros(3, 1, 64, 64, dtype=torch.uint8), "state": state}
    teacher = dagger.make_teacher(dagger.resolve_args(dagger.Args(detour_focus=3.0)))
    detour = teacher.detour_weight(dagger.expert_input(obs, centres))[:, 0]
    assert detour[0] == 0.0 and 0.0 < detour[1] < 1.0 and detour[2] == 1.0
    weight = dagger.focus_weights(teacher, obs, centres, 3.0)
    assert weight.shape == (3, 1) and weight.mean().item() == pytest.approx(1.0)
    assert weight[0] < weight[1] < weight[2] and (weight[2] / weight[0]).item() == pytest.approx(4.0)
    assert torch.allclose(dagger.focus_weights(teacher, obs, centres, 0.0), torch.ones(3, 1))
    # weights of 1 give the plain MSE; a weight of 0 removes that state's error (each loss from the same actor)
    torch.manual_seed(0)
    obs_space, act_space = spaces("visual")
    student = dagger.DAgger(obs_space, act_space)
    with torch.no_grad():
        expert = student.actor(obs).clone()
    expert[0] += 0.5  # only the first state's teacher action differs from the actor's

    def loss(weight):
        copy = dagger.DAgger(obs_space, act_space)
        copy.actor.load_state_dict(student.actor.state_dict())
        return copy.update(obs, expert, centres, weight)["action_loss"]

    assert loss(None) == pytest.approx(0.25 / 3, rel=1e-4)  # 0.5^2 on one of three states, averaged
    assert loss(torch.ones(3, 1)) == pytest.approx(loss(None), rel=1e-6)
    assert loss(torch.tensor([[3.0], [0.0], [0.0]])) == pytest.approx(3 * loss(None), rel=1e-5)
    assert loss(torch.tensor([[0.0], [1.5], [1.5]])) == pytest.approx(0.0, abs=1e-10)
    with pytest.raises(ValueError, match="--detour-focus must be >= 0 and needs --teacher detour"):
        dagger.resolve_args(dagger.Args(detour_focus=1.0, teacher="expert"))


def test_a_run_saved_with_the_old_detour_flags_resumes_with_the_same_teacher():
    saved = {"teacher": "detour", "detour_trigger": 0.175, "detour_clearance": 0.35, "detour_lift": 0.5,
             "detour_height_weight": 0.0, "seed": 3}
    args = dagger.resolve_args(args_from_dict(dagger.Args, saved, dagger.upgrade_saved_args))
    teacher = dagger.make_teacher(args)
    assert (args.seed, teacher.trigger, teacher.clearance, teacher.lift, teacher.height_weight) == (3, 0.175, 0.35, 0.5, 0.0)
    expert = args_from_dict(dagger.Args, {"teacher": "expert", "detour_clearance": 0.25}, dagger.upgrade_saved_args)
    assert expert.teacher == "expert"


def test_failed_scenes_are_tracked_for_replay_from_round_1_and_saved(tmp_path):
    """--replay-failed-scenes: round 0 is the teacher's (its failures are not the student's), from round 1 the ended
    episodes that failed go on the list the environments replay from, which the checkpoint keeps."""
    made = []

    def env_fn(args, num_envs, seed):
        made.append(FakeVecEnv(num_envs, args.model, seed, max_steps=6))
        return made[-1]

    args = dagger.Args(model="scalar", seed=0, num_envs=4, num_workers=0, expert_steps=32, round_steps=32, updates=2,
                       batch_size=16, eval_episodes=1, buffer_size=1000, run_dir=tmp_path / "run", torch_threads=1,
                       reset_scenes=0, total_timesteps=96, replay_failed_scenes=0.5)
    dagger.main(args, env_fn=env_fn)
    saved = load_checkpoint(tmp_path / "run" / "latest.pt")["failed_scenes"]
    assert saved and min(saved) >= 4  # round 0 (8 steps a row) ended the first episodes, seeds 0-3: not tracked
    assert made[0].replay_calls[-1] == (saved, 0.5)
    with pytest.raises(ValueError, match="--replay-failed-scenes"):
        dagger.resolve_args(dagger.Args(replay_failed_scenes=-0.1))
