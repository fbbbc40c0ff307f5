"""Videos: frames of whole episodes in order (the reset first), the next episode's reset not in the
last one, success per episode, a GIF that reads back with every kept frame; envs that cannot draw
are refused."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from PIL import Image

from arli import video
from arli.config import ConfigError, Timing
from arli import mdp
from conftest import TraceEnv, identity_policy


@dataclasses.dataclass(frozen=True)
class DrawnTraceEnv(TraceEnv):
    """TraceEnv whose frame is a 4x4 image filled with the step count."""

    def frame(self, state):
        return np.full((4, 4, 3), int(state.t), np.uint8)


def test_record_and_write_gif(tmp_path):
    env = DrawnTraceEnv(max_steps=12, success_step=9)
    spec = mdp.RolloutSpec(timing=Timing(H=8, e=4, d=2, d_rl=1))
    frames, successes = video.record(env, spec, identity_policy(1, 2, 8), None, "base", jax.random.PRNGKey(0), 3)
    assert successes == [True, True, True]
    for ep in frames:  # the reset, then every step to the success at step 9
        assert [int(f[0, 0, 0]) for f in ep] == list(range(10))
    path = video.write_gif(frames, tmp_path / "v.gif", every=2)
    im = Image.open(path)
    assert im.n_frames == 3 * 5 and im.size == (4, 4)
    with pytest.raises(ConfigError, match="cannot draw"):
        video.record(TraceEnv(), spec, identity_policy(1, 2, 8), None, "base", jax.random.PRNGKey(0), 1)
