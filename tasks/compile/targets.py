"""Action targets of a compiled step: the demonstration's *command* or the pose it *reached*.

A position-controlled arm lags its commanded targets. The compiled step at a kept frame uses the
command ``a_{t'-1}`` that, at the source tempo, takes the arm to the next kept frame ``t'``
(:func:`tasks.compile.rbd.action_frames`); executed faster, the same command leaves the arm further
behind. ``compile.action_target: reached`` replaces the arm dimensions of that command by the joint
position the demonstration actually reached ``k`` source frames after the command's frame,
``state[min(action_frame + k, T - 1)]`` (``k = compile.reached_lag``), so a faster execution aims where
the demonstration went, ``k - 1`` frames ahead of it. Gripper dimensions keep their command (a gripper's
state is its finger opening, not the commanded value). :func:`measured_lag` gives the lag of a
dataset's controller (the frame shift that best aligns state with command), which is how ``k`` is chosen.

    actions = compiled_actions(ep.action, ep.state, cr.action_frames, "reached", lag=3, grippers=(6, 13))
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np

from tasks.errors import InputError

ActionTarget = Literal["command", "reached", "lead"]
TARGETS: tuple[str, ...] = ("command", "reached", "lead")


def compiled_actions(
    action: np.ndarray,
    state: np.ndarray,
    frames: np.ndarray,
    target: str,
    lag: int,
    grippers: Sequence[int],
) -> np.ndarray:
    """The compiled actions for ``frames`` (the source action frame of each compiled step).

    ``command``: ``action[frames]``. ``reached``: the same, with every non-gripper dimension replaced by
    ``state[min(frames + lag, T - 1)]``. ``state`` and ``action`` must have the same width (absolute joint
    positions in both) for ``reached``.
    """
    frames = np.asarray(frames, dtype=np.int64)
    out = np.array(action[frames], copy=True)
    if target == "command":
        return out
    if target not in TARGETS:
        raise InputError(f"compile.action_target {target!r}: expected one of {', '.join(TARGETS)}")
    if state.shape[1] != action.shape[1]:
        raise InputError(
            f"compile.action_target reached needs observation.state and action of the same width "
            f"(joint positions); got {state.shape[1]} and {action.shape[1]}"
        )
    if lag < 0:
        raise InputError(f"compile.reached_lag must be >= 0, got {lag}")
    arm = np.setdiff1d(np.arange(action.shape[1]), np.asarray(list(grippers), dtype=np.int64))
    src = np.minimum(frames + int(lag), state.shape[0] - 1)
    out[:, arm] = (state if target == "reached" else action)[src][:, arm]
    return out


def lag_errors(
    action: np.ndarray, state: np.ndarray, grippers: Sequence[int], max_lag: int = 10
) -> np.ndarray:
    """Mean absolute error ``|state[t + k] - action[t]|`` over arm dimensions, for ``k = 0 .. max_lag``."""
    arm = np.setdiff1d(np.arange(action.shape[1]), np.asarray(list(grippers), dtype=np.int64))
    n = action.shape[0]
    out = np.full(max_lag + 1, np.nan)
    for k in range(min(max_lag, n - 1) + 1):
        out[k] = float(np.abs(state[k:, arm] - action[: n - k, arm]).mean())
    return out


def measured_lag(
    episodes: Sequence[tuple[np.ndarray, np.ndarray]], grippers: Sequence[int], max_lag: int = 10
) -> tuple[int, np.ndarray]:
    """The controller lag in frames: the shift ``k`` minimising the mean ``|state[t + k] - action[t]|``
    over ``episodes`` (pairs ``(action, state)``); returns ``(k, error per k)``."""
    if not episodes:
        raise InputError("measured_lag: no episodes")
    errs = np.nanmean([lag_errors(a, s, grippers, max_lag) for a, s in episodes], axis=0)
    return int(np.nanargmin(errs)), errs
