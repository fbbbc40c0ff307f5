"""Demonstrations -> behaviour-cloning chunk datasets (shared by every expert)."""

from __future__ import annotations

import numpy as np


def chunk_dataset(
    obs: np.ndarray, actions: np.ndarray, dones: np.ndarray, H: int, pad: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Time-major rollouts -> (obs [M, O], chunks [M, H, A]) with chunk t = actions t..t+H-1.

    obs [T, N, O], actions [T, N, A], dones [T, N] (done[t] ends the episode after action t).
    Positions past an episode's end are filled with `pad` (e.g. the hold action); with `pad=None`
    windows that cross an episode end are dropped. Windows past the rollout's end are dropped.
    """
    T, N = dones.shape
    assert obs.shape[:2] == (T, N) and actions.shape[:2] == (T, N), (obs.shape, actions.shape, dones.shape)
    A = actions.shape[-1]
    # steps_left[t, n]: steps until (and including) the episode's last step, capped at H
    steps_left = np.full((T, N), H, np.int64)
    nxt = np.full(N, H, np.int64)
    for t in range(T - 1, -1, -1):
        nxt = np.where(dones[t], 1, np.minimum(nxt + 1, H))
        steps_left[t] = nxt
    out_obs, out_chunks = [], []
    for t in range(T - H + 1 if pad is None else T):
        window = actions[t : t + H]  # [<=H, N, A]
        if window.shape[0] < H:
            # the rollout ended before the window: keep only windows that end their episode in time
            ok = steps_left[t] <= window.shape[0]
            fill = np.broadcast_to(pad, (H - window.shape[0], N, A))
            window = np.concatenate([window, fill], axis=0)
        else:
            ok = np.ones(N, bool)
        keep_len = steps_left[t]  # [N]
        if pad is None:
            ok &= keep_len >= H
        chunk = np.swapaxes(window, 0, 1).copy()  # [N, H, A]
        if pad is not None:
            mask = np.arange(H)[None, :] >= keep_len[:, None]
            chunk[mask] = pad
        out_obs.append(obs[t][ok])
        out_chunks.append(chunk[ok])
    return np.concatenate(out_obs).astype(np.float32), np.concatenate(out_chunks).astype(np.float32)
