"""ms_visavoid.policies.networks: the dissertation's sizes, shapes and image scaling."""

from __future__ import annotations

import torch

from ms_visavoid.policies.networks import Actor, Critic, count_parameters, legacy_net_kwargs, net_kwargs
from tests.fakes import make_actor, make_batch, make_critic, spaces


# ---------------------------------------------------------------------------------------------- networks
def test_parameter_counts_match_the_dissertation():
    count = count_parameters
    assert count(make_actor("visual")) == 315_961
    assert count(make_critic("visual")) == 316_212
    assert count(make_actor("scalar")) == 74_246
    assert count(make_critic("scalar")) == 74_497
    actor, critic = make_actor("visual"), make_critic("visual")
    layers = {"conv1": 272, "conv2": 8_224, "fc1": 200_832}
    assert {k: count(getattr(actor.encoder, k)) for k in layers} == layers
    assert count(actor.aux_head) == 387
    assert (count(actor.fc3), count(actor.fc4), count(actor.fc5)) == (151 * 256 + 256, 65_792, 1_542)
    assert (count(critic.fc3), count(critic.fc5)) == (157 * 256 + 256, 257)
    assert make_actor("scalar").aux_parameters() == []


def test_forward_shapes_ranges_and_image_scaling():
    batch = make_batch("visual", n=5)
    actor, critic = make_actor("visual"), make_critic("visual")
    action = actor(batch.obs)
    assert action.shape == (5, 6) and action.abs().max() <= 1
    assert critic(batch.obs, action).shape == (5,)
    assert actor.predict_obstacle(batch.obs).shape == (5, 3)
    # uint8 images are scaled to [0, 1] inside the network: a float copy in [0, 1] gives the same features
    as_float = batch.obs["image"].float() / 255.0
    torch.testing.assert_close(actor.encoder(batch.obs["image"]), actor.encoder(as_float * 255.0))
    x = torch.nn.functional.leaky_relu(actor.encoder.conv1(as_float))
    x = torch.nn.functional.leaky_relu(actor.encoder.conv2(x))
    torch.testing.assert_close(actor.encoder(batch.obs["image"]), actor.encoder.fc1(x.flatten(1)))


def test_networks_are_sized_from_the_spaces_and_old_checkpoints_keep_their_sizes():
    visual = net_kwargs(*spaces("visual"))
    assert visual == dict(state_dim=23, action_dim=6, image_shape=[1, 64, 64], hidden_dim=256, feature_dim=128,
                          obstacle_dim=3)
    assert net_kwargs(*spaces("scalar"))["image_shape"] is None
    # checkpoints written before the sizes were stored name the model instead
    assert legacy_net_kwargs({"model": "visual", "hidden_dim": 256, "feature_dim": 128}) == visual
    assert legacy_net_kwargs({"model": "scalar", "hidden_dim": 256, "feature_dim": 128}) == net_kwargs(*spaces("scalar"))
    # and those written before obstacle_dim was stored have the dissertation's 3
    before = {k: v for k, v in visual.items() if k != "obstacle_dim"}
    assert legacy_net_kwargs(before) == visual
    # two image channels (two camera views) widen Conv1 only
    two_views = make_actor("visual")
    wide = Actor(**{**visual, "image_shape": [2, 64, 64]})
    assert count_parameters(wide) - count_parameters(two_views) == 16 * 4 * 4


def test_conv1_as_a_patch_product_equals_the_convolution_forward_and_backward():
    import torch.nn.functional as F

    from ms_visavoid.policies.networks import ObstacleEncoder

    torch.manual_seed(0)
    encoder = ObstacleEncoder()
    image = torch.randint(0, 256, (5, 1, 64, 64), dtype=torch.uint8)
    x = image.float() / 255.0
    reference = encoder.fc1(F.leaky_relu(encoder.conv2(F.leaky_relu(encoder.conv1(x)))).flatten(1))
    grad_ref = torch.autograd.grad(reference.square().sum(), encoder.conv1.weight)[0]
    out = encoder(image)
    grad = torch.autograd.grad(out.square().sum(), encoder.conv1.weight)[0]
    assert torch.allclose(out, reference, atol=1e-5) and torch.allclose(grad, grad_ref, rtol=1e-4, atol=1e-4)


def test_the_variants_networks_are_sized_from_their_spaces():
    """Two camera views widen Conv1 (the two-camera visual actor: 316,217 parameters); the clutter task's label (three
    obstacles of 9 values) widens the auxiliary head, and is the scalar model's leading 27 values."""
    from ms_visavoid.spec import single_observation_space

    action_space = spaces("visual")[1]
    two_cam = net_kwargs(single_observation_space("visual", num_views=2), action_space)
    assert two_cam["image_shape"] == [2, 64, 64]
    assert count_parameters(Actor(**two_cam)) == 316_217
    assert count_parameters(Critic(**two_cam)) == 316_468
    clutter = net_kwargs(single_observation_space("visual", obstacle_dim=27), action_space, obstacle_dim=27)
    actor = Actor(**clutter)
    assert count_parameters(actor.aux_head) == 128 * 27 + 27
    image = torch.zeros(4, 1, 64, 64, dtype=torch.uint8)
    assert actor.predict_obstacle({"image": image, "state": torch.zeros(4, 23)}).shape == (4, 27)
    scalar = Actor(**net_kwargs(single_observation_space("scalar", obstacle_dim=27), action_space, obstacle_dim=27))
    obs = torch.arange(4 * 50, dtype=torch.float32).reshape(4, 50)
    assert scalar(obs).shape == (4, 6)
    torch.testing.assert_close(scalar.predict_obstacle(obs), obs[:, :27])
