r"""Serving a third-party policy: what an object must implement for :class:`~cortex_sdk.runtime.serve.PolicyServer`.

A served object has two methods (:class:`ServedPolicy`)::

    health() -> dict        # what the policy is; recorded by `cortex eval --remote` with its results
    plan(packet) -> PlanResult

``health()`` returns JSON values and ``"ok": True``. Keys the SDK reads:
``train_seeds`` = ``{"start": a, "stop": b}`` (stop exclusive), the reset
seeds of the episodes the policy was trained on, so that ``cortex eval
--remote`` keeps its seeds disjoint from them (a server that states none is
evaluated, and its results say the check could not be made);
``embodiments`` (a list) refuses an evaluation on any other; ``k`` and
``checkpoint`` go into each run's log.

The packet (one observation, decoded by the server; :func:`~cortex_sdk.runtime.policy.observation_packet`):

    embodiment          str, the embodiment plugin's name (e.g. ``single_ur``)
    instruction         str, the task's language instruction
    state               (S,) float: joint positions, joint velocities, per arm the end-effector
                        position (3, m, world frame) and 6D rotation (6), gripper widths: the
                        dataset's ``observation.state``, entries named by
                        :func:`~cortex_sdk.data.features.state_names`
    force               (6 n_arms,) float or None: wrist force (N) and torque (N m) per arm
    images              {camera: (H, W, 3) uint8}: the embodiment's cameras (``scene``, each arm's wrist)
    environment_state   (9 n_objects,) float or None: per task object position (3) and 6D rotation (6)
                        (the simulation's privileged state, the dataset's ``observation.environment_state``)

The reply's chunk, :attr:`PlanResult.chunk`, is ``(H_act, ACTION_DIM)``
RELATIVE canonical actions anchored at the packet's end-effector poses
:math:`(p_0, R_0)`: row ``i`` is the target of control tick ``i`` from the
observation (30 Hz), per arm ``[d (3), r6 (6), g]`` with target
:math:`p^* = p_0 + d`, :math:`R^* = R_\Delta(r_6) R_0`, gripper ``g`` in
[0, 1] (0 open), slots of absent arms zero
(:mod:`cortex_sdk.control.actions`). The deploy loop validates it, makes it
absolute at the packet's poses, and executes it through the safety layer.

A policy trained on a ``cortex collect`` dataset's ``action`` column predicts
ABSOLUTE targets instead (``[p* (3), r6(R*) (6), g]`` per arm in the world
frame, :mod:`cortex_sdk.data.features`). :class:`PeerPolicy` wraps such a
predictor: it calls ``predict(packet)`` for an absolute chunk and returns the
relative one, anchored at the packet's own poses (:func:`relative_chunk`), so
no peer reimplements the rotations::

    from cortex_sdk.runtime.adapter import PeerPolicy
    from cortex_sdk.runtime.serve import PolicyServer

    server = PolicyServer(PeerPolicy(my_absolute_predictor, {"name": "my policy",
                                                              "train_seeds": {"start": 0, "stop": 200}}))
    server.serve_forever()     # then: cortex eval --remote ws://127.0.0.1:8765 ...
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from cortex_sdk.contract import ACTION_DIM, ARM_ACTION_DIM
from cortex_sdk.control.actions import to_relative
from cortex_sdk.errors import ModelError
from cortex_sdk.runtime.policy import PlanResult, check_packet


class ServedPolicy(Protocol):
    """What :class:`~cortex_sdk.runtime.serve.PolicyServer` serves (module docstring)."""

    def health(self) -> dict[str, Any]: ...
    def plan(self, packet: dict[str, Any]) -> PlanResult: ...


def packet_ee_poses(packet: dict[str, Any], state_names: list[str] | None = None) -> np.ndarray:
    """The end-effector poses ``(n_arms, 4, 4)`` of a packet, read from its state by entry name.

    ``state_names``: the state's entry names, e.g. a dataset's ``features["observation.state"]["names"]``
    (a server without the embodiment plugins installed); default: the packet's embodiment plugin's.
    """
    from cortex_sdk.data.features import ee_poses_from_state

    if state_names is None:
        from cortex_sdk import registry
        from cortex_sdk.data.features import state_names as embodiment_state_names

        state_names = embodiment_state_names(registry.load_embodiment(packet["embodiment"]))
    names = list(state_names)
    state = np.asarray(packet["state"], dtype=np.float64)
    if state.shape != (len(names),):
        raise ModelError(f"packet state has {state.size} values, but {packet['embodiment']!r} has {len(names)} "
                         "state entries; send Observation.state_vector()")
    return ee_poses_from_state(state, names)


def relative_chunk(absolute: Any, packet: dict[str, Any], state_names: list[str] | None = None) -> np.ndarray:
    """ABSOLUTE canonical targets ``(H, 10 n_arms)`` or ``(H, ACTION_DIM)`` -> the RELATIVE chunk
    ``(H, ACTION_DIM)`` anchored at the packet's end-effector poses (module docstring).

    The inverse of what training does to the dataset's ``action`` column
    (``to_relative(actions[t:t + H], ee_poses(state[t]))``), so a policy
    trained on those targets is served with the actions it was taught.
    """
    poses = packet_ee_poses(packet, state_names)
    width = ARM_ACTION_DIM * poses.shape[0]
    arr = np.asarray(absolute, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] not in (width, ACTION_DIM):
        raise ModelError(f"an absolute chunk must be (H, {width}) or (H, {ACTION_DIM}) for "
                         f"{poses.shape[0]} arm(s), got {arr.shape}")
    if not np.all(np.isfinite(arr[:, :width])):
        raise ModelError("the absolute chunk holds NaN or infinity; nothing was sent to execute")
    padded = np.zeros((arr.shape[0], ACTION_DIM))
    padded[:, :width] = arr[:, :width]  # absent arms' slots stay zero, as the dataset pads them
    return to_relative(padded, poses)


class PeerPolicy:
    """A predictor of ABSOLUTE canonical chunks behind the served-policy interface (module docstring).

    Args:
        predict: packet -> absolute chunk ``(H, 10 n_arms)`` or ``(H, ACTION_DIM)`` (rows: ticks from the
            packet's observation at 30 Hz).
        description: JSON values for ``health()`` (name, ``train_seeds``, ``embodiments``, ...).
        state_names: the state's entry names (:func:`packet_ee_poses`); default: the embodiment plugin's.
    """

    def __init__(self, predict: Callable[[dict[str, Any]], Any], description: dict[str, Any] | None = None,
                 state_names: list[str] | None = None) -> None:
        self.predict = predict
        self.description = dict(description or {})
        self.state_names = None if state_names is None else list(state_names)

    def plan(self, packet: dict[str, Any]) -> PlanResult:
        start = time.perf_counter()
        check_packet(packet)
        chunk = relative_chunk(self.predict(packet), packet, self.state_names)
        return PlanResult(chunk=chunk, chosen=None, scores=None, candidates=None, advantage=None, indicator=None,
                          subtask=0, timings_ms={"inference": (time.perf_counter() - start) * 1e3})

    def health(self) -> dict[str, Any]:
        return {"ok": True, **self.description}

    def close(self) -> None:
        pass
