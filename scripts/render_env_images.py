"""Render the pictures of docs/envs.md: ``python scripts/render_env_images.py``."""

from pathlib import Path

import gymnasium as gym
import numpy as np
from PIL import Image

import qcp_envs  # noqa: F401

OUT = Path(__file__).resolve().parent.parent / "docs" / "img"

GAMES = [("qcp/CoopNav-3-v0", "coop_nav_3"), ("qcp/DoorPassing-v1", "door_passing"),
         *((f"qcp/CoopNav-{n}-v0", f"coop_nav_{n}") for n in (2, 4, 5, 6, 7, 8))]  # the team sizes (docs/envs.md)

for env_id, name in GAMES:
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=3)
    frame = env.render()
    Image.fromarray(np.asarray(frame)).save(OUT / f"{name}.png", optimize=True)
    print(OUT / f"{name}.png", frame.shape)
