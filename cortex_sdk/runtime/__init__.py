"""The deploy runtime: the 30 Hz plan-and-act loop, robot backends, the decision log, remote inference.

    backend = SimBackend(embodiment, task)                      # or URBackend(embodiment, URConfig(...)).dry_run()
    policy  = LocalPolicy.from_checkpoint("runs/pp/cortex", task, k=2)   # or RemotePolicy("ws://127.0.0.1:8765")
    report  = deploy(backend, policy, DeployConfig(seconds=20), log_path="deploy.jsonl")
    summarize("deploy.jsonl")                                   # = `cortex deploy summary deploy.jsonl`

See :mod:`cortex_sdk.runtime.loop` for how time, deadlines and holds are counted, and
:mod:`cortex_sdk.runtime.adapter` for serving a third-party policy (:class:`PeerPolicy`).
"""

from cortex_sdk.runtime.adapter import PeerPolicy, ServedPolicy, relative_chunk
from cortex_sdk.runtime.backends import Backend, SimBackend, Tick
from cortex_sdk.runtime.log import DecisionLog, read_log, summarize
from cortex_sdk.runtime.loop import DeployConfig, Deployment, chunk_problem, deploy, open_viewer
from cortex_sdk.runtime.policy import (LocalPolicy, PlanResult, check_packet, observation_packet, policy_controller,
                                       untrained_action_normalizer)
from cortex_sdk.runtime.ur import DryRunReport, URBackend, URConfig, validate_ur_config

__all__ = [
    "Backend", "DecisionLog", "DeployConfig", "Deployment", "DryRunReport", "LocalPolicy", "PeerPolicy", "PlanResult",
    "ServedPolicy", "SimBackend", "Tick", "URBackend", "URConfig", "check_packet", "chunk_problem", "deploy", "observation_packet", "open_viewer",
    "policy_controller",
    "read_log", "relative_chunk", "summarize", "untrained_action_normalizer", "validate_ur_config",
]
