"""From an environment's observation to what a policy reads."""

from __future__ import annotations

import numpy as np


def policy_obs(
    env_obs: dict[str, np.ndarray], lang_embedding: np.ndarray | None
) -> dict[str, np.ndarray]:
    """Map scenes' observation dict (`image` (H, W, 3) uint8, `ee_pose` (7,)) and the
    instruction's embedding (L,) to the policy keys `image`, `state`, `lang`."""
    out: dict[str, np.ndarray] = {
        "image": env_obs["image"],
        "state": np.asarray(env_obs["ee_pose"], dtype=np.float32),
    }
    if lang_embedding is not None:
        out["lang"] = np.asarray(lang_embedding, dtype=np.float32)
    return out
