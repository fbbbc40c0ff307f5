"""Demonstrations -> behaviour-cloning chunk datasets, time-major (the toy base policy's order)."""

from __future__ import annotations

import numpy as np

from arli.pretrain.demos import chunk_indices, gather_chunks


def chunk_dataset(
    obs: np.ndarray, actions: np.ndarray, dones: np.ndarray, H: int, pad: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Time-major rollouts -> (obs [M, O], chunks [M, H, A]) with chunk t = actions t..t+H-1.

    obs [T, N, O], actions [T, N, A], dones [T, N] (done[t] ends the episode after action t).
    Positions past an episode's end are filled with `pad` (e.g. the hold action); with `pad=None`
    windows that cross an episode end are dropped. Windows past the rollout's end are dropped.
    The rows are those of `arli.pretrain.demos.build_dataset` (every episode kept), ordered by
    time, then environment.
    """
    T, N = dones.shape
    assert obs.shape[:2] == (T, N) and actions.shape[:2] == (T, N), (obs.shape, actions.shape, dones.shape)
    t, n, src, mask, _ = chunk_indices(dones, dones, H, pad=pad is not None, successful_only=False)
    order = np.lexsort((n, t))
    t, n, src, mask = t[order], n[order], src[order], mask[order]
    hold = np.zeros(actions.shape[-1], np.float32) if pad is None else pad  # unused without padding
    return obs[t, n].astype(np.float32), gather_chunks(actions, n, src, mask, hold)
