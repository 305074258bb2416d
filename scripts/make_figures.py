"""Write the README's pictures: the scene from the human camera and what the policy camera sees, and each variant.

    python scripts/make_figures.py        # -> docs/scene.png, docs/policy_camera.png, docs/variant_*.png
"""

from pathlib import Path

import gymnasium as gym
import numpy as np
from PIL import Image

import ms_visavoid  # noqa: F401
from ms_visavoid.spec import (
    CAMERA_POSES,
    CAMERAS,
    CLUTTER_DEPTH_TASK_ID,
    CLUTTER_TASK_ID,
    CLUTTER_TWO_CAMERA_TASK_ID,
    TWO_CAMERA_TASK_ID,
    encode_depth,
    task_config,
)
from ms_visavoid.task.wrappers import VisAvoidObservation

OUT = Path(__file__).resolve().parents[1] / "docs"


def main(seed: int = 1):
    OUT.mkdir(exist_ok=True)
    env = gym.make("Gen3ReachAvoid-v1", obs_mode="rgb+segmentation", render_mode="rgb_array")
    obs, info = env.reset(seed=seed)
    scene = env.render()[0].cpu().numpy()
    Image.fromarray(scene).save(OUT / "scene.png")
    grey = VisAvoidObservation._grey_lookup(env.unwrapped)
    seg = grey[obs["sensor_data"]["policy_camera"]["segmentation"][0, ..., 0].long()].numpy()
    rgb = obs["sensor_data"]["policy_camera"]["rgb"][0].numpy()
    big = lambda a: np.array(Image.fromarray(a).resize((256, 256), Image.NEAREST))  # noqa: E731
    side = np.concatenate([big(rgb), np.full((256, 8, 3), 255, np.uint8), np.repeat(big(seg)[..., None], 3, -1)], axis=1)
    Image.fromarray(side).save(OUT / "policy_camera.png")
    print(f"wrote {OUT / 'scene.png'} and {OUT / 'policy_camera.png'} (seed {seed}; target {info['target_pos'][0].tolist()})")
    env.close()
    for env_id, name in ((CLUTTER_TASK_ID, "clutter"), (TWO_CAMERA_TASK_ID, "twocam"),
                         (CLUTTER_TWO_CAMERA_TASK_ID, "clutter_twocam"), (CLUTTER_DEPTH_TASK_ID, "clutter_depth")):
        variant(env_id, OUT / f"variant_{name}.png", seed)


def variant(env_id: str, path: Path, seed: int):
    """The human camera's view of one scene of ``env_id`` beside every policy camera's segmentation (as the policy
    gets it: one grey level per class) and, with ``camera_depth``, its depth (shown as nearness: from the top camera, the
    height above the floor, black at the floor and white at 1 m and above)."""
    config = task_config(env_id)
    env = gym.make(env_id, obs_mode=config.obs_mode("visual"), render_mode="rgb_array")
    obs, _ = env.reset(seed=seed)
    scene = np.array(Image.fromarray(env.render()[0].cpu().numpy()).resize((256, 256), Image.BILINEAR))
    grey = VisAvoidObservation._grey_lookup(env.unwrapped)
    panels = [scene]
    for view in env.unwrapped.camera_views:
        seg = grey[obs["sensor_data"][CAMERAS[view]]["segmentation"][0, ..., 0].long()].numpy()
        big = np.array(Image.fromarray(seg).resize((256, 256), Image.NEAREST))
        panels += [np.full((256, 8, 3), 255, np.uint8), np.repeat(big[..., None], 3, -1)]
        if config.camera_depth:
            cm = encode_depth(obs["sensor_data"][CAMERAS[view]]["depth"][0, ..., 0].numpy()).astype(np.float32)
            far = 100 * CAMERA_POSES[view]["eye"][2] if view == "top" else 255.0  # top: the floor; else the far end
            height = np.clip((far - cm) * 2.55, 0, 255).astype(np.uint8)
            big = np.array(Image.fromarray(height).resize((256, 256), Image.NEAREST))
            panels += [np.full((256, 8, 3), 255, np.uint8), np.repeat(big[..., None], 3, -1)]
    Image.fromarray(np.concatenate(panels, axis=1)).save(path)
    print(f"wrote {path} ({env_id}, seed {seed}; views {list(env.unwrapped.camera_views)})")
    env.close()


if __name__ == "__main__":
    main()
