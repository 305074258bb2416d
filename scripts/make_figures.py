"""Write the README's pictures: the scene from the human camera and what the policy camera sees.

    python scripts/make_figures.py        # -> docs/scene.png, docs/policy_camera.png
"""

from pathlib import Path

import gymnasium as gym
import numpy as np
from PIL import Image

import ms_visavoid  # noqa: F401
from ms_visavoid.wrappers import VisAvoidObservation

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


if __name__ == "__main__":
    main()
