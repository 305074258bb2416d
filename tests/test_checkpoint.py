"""ms_visavoid.policies.checkpoint and the loader: checkpoints round-trip, damaged files fail clearly, policies predict."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ms_visavoid.baselines import dagger, td3
from ms_visavoid.baselines.run_dir import TrainState, checkpoint_payload
from ms_visavoid.baselines.td3 import TD3
from ms_visavoid.policies import load_policy
from ms_visavoid.policies.checkpoint import atomic_save, export_policy, load_checkpoint, written_by
from tests.fakes import make_batch, params, same, spaces, tiny_agent


# ---------------------------------------------------------------------------------------------- checkpoints
def test_checkpoint_roundtrip_and_clear_errors(tmp_path):
    agent = tiny_agent("visual")
    for _ in range(2):
        agent.update(make_batch("visual"))
    rng = np.random.default_rng(0)
    state = TrainState(global_step=123, update_fraction=0.5, best_return=-3.0, eval_history=[{"step": 100}])
    path = tmp_path / "best.pt"
    atomic_save(checkpoint_payload(td3.Args(), agent, state, rng), path)
    assert not list(tmp_path.glob(".*tmp"))

    ckpt = load_checkpoint(path)
    assert ckpt["global_step"] == 123 and ckpt["num_updates"] == 2 and ckpt["eval_history"] == [{"step": 100}]
    clone = TD3(*spaces("visual"), hidden_dim=16, feature_dim=8)
    clone.load_state_dict(ckpt)
    for name, net in agent.networks().items():
        assert same(params(net), params(getattr(clone, name))), name
    exp_avg = lambda opt: [s["exp_avg"] for s in opt.state_dict()["state"].values()]  # noqa: E731
    assert same(exp_avg(clone.critic_optimizer), exp_avg(agent.critic_optimizer))
    assert same(exp_avg(clone.aux_optimizers["qf2"]), exp_avg(agent.aux_optimizers["qf2"]))

    policy = load_policy(path)
    obs = make_batch("visual", n=4).obs
    assert policy.model == "visual"
    torch.testing.assert_close(policy(obs), agent.act(obs, deterministic=True))
    torch.testing.assert_close(policy.predict_obstacle(obs), agent.actor.predict_obstacle(obs).detach())

    garbage, truncated, foreign = tmp_path / "garbage.pt", tmp_path / "truncated.pt", tmp_path / "foreign.pt"
    garbage.write_bytes(b"definitely not a checkpoint")
    truncated.write_bytes(path.read_bytes()[:5000])
    torch.save({"state_dict": {}}, foreign)
    for bad in (garbage, truncated):
        with pytest.raises(ValueError, match=rf"{bad.name} is not a readable checkpoint.*train again"):
            load_policy(bad)
    with pytest.raises(ValueError, match=r"foreign.pt is not a checkpoint of baselines/td3.py or baselines/dagger.py"):
        load_policy(foreign)
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_policy(tmp_path / "missing.pt")


def test_checkpoints_name_the_script_that_wrote_them_and_older_ones_still_say_it(tmp_path):
    agent = tiny_agent("scalar")
    payload = checkpoint_payload(td3.Args(model="scalar"), agent, TrainState(), np.random.default_rng(0))
    assert payload["script"] == written_by(payload) == "baselines/td3.py"
    dagger_payload = checkpoint_payload(dagger.Args(model="scalar"), agent, TrainState(), np.random.default_rng(0))
    assert dagger_payload["script"] == "baselines/dagger.py"
    # files from before the field: the script whose arguments they hold (only dagger.py's have expert_steps)
    old_td3 = {k: v for k, v in payload.items() if k != "script"}
    old_dagger = {k: v for k, v in dagger_payload.items() if k != "script"}
    assert written_by(old_td3) == "baselines/td3.py" and written_by(old_dagger) == "baselines/dagger.py"
    atomic_save(old_dagger, tmp_path / "old.pt")
    assert export_policy(tmp_path / "old.pt", tmp_path / "shipped.pt")["script"] == "baselines/dagger.py"
    load_policy(tmp_path / "shipped.pt")  # an old checkpoint still loads, and exports
    # an actor that cannot be rebuilt: the error names the script that wrote the file
    atomic_save({**old_dagger, "actor": {}}, tmp_path / "broken.pt")
    with pytest.raises(ValueError, match=r"(?s)broken.pt: the actor cannot be rebuilt.*version of baselines/dagger.py"):
        load_policy(tmp_path / "broken.pt")
    atomic_save({**payload, "actor": {}}, tmp_path / "broken_td3.pt")
    with pytest.raises(ValueError, match=r"version of baselines/td3.py"):
        load_policy(tmp_path / "broken_td3.pt")


def test_scalar_policy_predicts_the_obstacle_from_its_input(tmp_path):
    agent = tiny_agent("scalar")
    atomic_save(checkpoint_payload(td3.Args(model="scalar"), agent, TrainState(),
                                                 np.random.default_rng(0)), tmp_path / "s.pt")
    policy = load_policy(tmp_path / "s.pt")
    obs = make_batch("scalar", n=3).obs
    assert policy(obs).shape == (3, 6)
    torch.testing.assert_close(policy.predict_obstacle(obs), obs[:, :3])
